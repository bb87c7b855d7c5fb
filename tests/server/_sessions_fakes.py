"""Synthetic, seeded session data for the session tests (no simulator needed).

A probe path is defined once in the phantom frame and mapped to the base frame of a placement,
so the same demo "recorded" at placements A and B must give the same frame-W trajectory.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from server.sessions import Finished, Recorder, TickSample
from sim.phantom import Phantom

FLANGE_OFFSET_M = 0.12  # flange sits this far behind the probe face along -z_probe


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def ellipse_mask(k: int, n: int, shape: tuple[int, int] = (256, 256)) -> np.ndarray:
    """A liver-like ellipse that drifts right and grows over the demo."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    u = k / max(n - 1, 1)
    cx, cy, a, b = 90 + 60 * u, 130.0, 50 + 20 * u, 30.0
    return ((xx - cx) / a) ** 2 + ((yy - cy) / b) ** 2 <= 1.0


def samples(
    n: int,
    *,
    placement: str = "A",
    seed: int = 0,
    frames: bool = True,
    idle_start: int = 0,
    idle_end: int = 0,
    noise_m: float = 0.0,
    t0_s: float = 0.0,
) -> list[TickSample]:
    """`n` moving ticks (plus idle ticks before and after) over the phantom at `placement`."""
    rng = np.random.default_rng(seed)
    phantom = Phantom(placement)
    total = idle_start + n + idle_end
    out = []
    for k in range(total):
        j = min(max(k - idle_start, 0), n - 1)
        u = j / max(n - 1, 1)
        x_ph, y_ph = 0.05 + 0.10 * u, -0.06 + 0.02 * u
        p_ph = np.array(
            [x_ph, y_ph, float(phantom.skin_height_phantom(np.array(x_ph), np.array(y_ph)))]
        )
        T_ph_probe = np.eye(4)
        # probe z points down into the body, tilted a little along the path
        T_ph_probe[:3, :3] = _rot_y(math.pi + 0.2 * u)
        T_ph_probe[:3, 3] = p_ph + rng.normal(0.0, noise_m, 3)
        T_base_probe = phantom.T_base_phantom @ T_ph_probe
        offset = np.eye(4)
        offset[2, 3] = -FLANGE_OFFSET_M
        T_base_flange = T_base_probe @ offset
        us = mask = None
        if frames:
            mask = ellipse_mask(j, n)
            us = (40 + 120 * mask + rng.integers(0, 30, mask.shape)).astype(np.uint8)
        wrench = np.array([0.1, -0.1, 14.0, 0.0, 0.01, 0.0])
        out.append(
            TickSample(
                t_s=t0_s + k * 0.05,
                T_base_probe=T_base_probe,
                T_base_flange=T_base_flange,
                wrench_raw=wrench + rng.normal(0.0, 0.2, 6),
                wrench_filtered=wrench,
                joint_positions=np.linspace(-1.0, 1.0, 6) + 0.01 * u,
                joint_velocities=np.full(6, 0.01),
                ultrasound=us,
                in_contact=True,
                coupled_fraction=1.0,
                liver_mask=mask,
                pose_command=T_base_probe,
            )
        )
    return out


def record(
    data_root: Path,
    ticks: list[TickSample],
    *,
    placement: str = "A",
    **options: object,
) -> Finished:
    """Record `ticks` through the real Recorder (blocking, so nothing is dropped)."""
    rec = Recorder.start(
        data_root,
        kind=options.pop("kind", "demo"),  # type: ignore[arg-type]
        source=options.pop("source", "scripted"),  # type: ignore[arg-type]
        placement=placement,
        landmarks_base=Phantom(placement).markers_base(),
        drop_when_busy=False,
        durable=False,
        **options,  # type: ignore[arg-type]
    )
    for s in ticks:
        rec.on_tick(s)
    return rec.finish(outcome="good")
