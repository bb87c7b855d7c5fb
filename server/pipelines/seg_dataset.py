"""Simulate B-mode frames with ground-truth liver masks for training.

Probe poses are sampled the way the scans visit them (Sec. 2.1, 3.2): along the S1 search path
up the midline from the navel, around the left-lobe standard plane where the demos end, at
several contact depths (forces) including partial coupling, over placements A, B and random
ones, patient scales and breathing phases; plus frames caudal of the liver (no liver) and with
the probe lifted off the skin (no coupling: a black frame). The frames go to
`<data>/datasets/seg/<name>/` (see `learner.seg.data`).
"""

from __future__ import annotations

import math
import sys

import numpy as np
from tqdm import tqdm

from learner.seg.data import SegDatasetWriter
from sim.anatomy import STANDARD_PLANE_TILT_DEG, STANDARD_PLANE_X_M, STANDARD_PLANE_Y_M
from sim.phantom import Phantom
from sim.ultrasound import UltrasoundSim

# Fractions of the frame kinds; what is left over is the S1 search path.
KINDS: dict[str, float] = {"demo_region": 0.40, "no_liver": 0.10, "no_coupling": 0.05}
FRAMES_PER_PHANTOM = 16


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    R = np.eye(3)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _phantom(rng: np.random.Generator) -> tuple[Phantom, str]:
    u = rng.random()
    if u < 0.4:
        placement = "A"
    elif u < 0.7:
        placement = "B"
    else:
        placement = (
            f"{rng.uniform(-0.16, -0.06):.3f},{rng.uniform(0.26, 0.36):.3f},"
            f"{rng.uniform(-15, 15):.1f}"
        )
    ph = Phantom(
        placement,
        scale=float(rng.uniform(0.9, 1.1)),
        breathing_amplitude_mm=float(rng.uniform(0.0, 15.0)),
        breathing_period_s=4.0,
    )
    return ph, placement


def sample_pose(ph: Phantom, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """One probe pose T_base_probe (4, 4) and its kind, drawn like the scans visit poses."""
    u = rng.random()
    s = ph.scale
    yaw, roll = 0.0, 0.0
    if u < KINDS["demo_region"]:
        kind = "demo_region"
        x, y = rng.normal(STANDARD_PLANE_X_M, 0.02), rng.normal(STANDARD_PLANE_Y_M, 0.01)
        tilt = rng.normal(STANDARD_PLANE_TILT_DEG, 5.0)
        yaw, roll = rng.normal(0.0, 8.0), rng.normal(0.0, 5.0)
    elif u < KINDS["demo_region"] + KINDS["no_liver"]:
        kind = "no_liver"
        x, y, tilt = rng.uniform(-0.08, 0.03), rng.uniform(-0.03, 0.05), rng.uniform(0, 10)
    elif u < sum(KINDS.values()):
        kind = "no_coupling"
        x, y, tilt = rng.uniform(0.0, 0.25), rng.uniform(-0.02, 0.04), rng.uniform(0, 20)
    else:
        kind = "search_path"
        x, y, tilt = rng.uniform(0.0, 0.25), rng.uniform(-0.01, 0.04), rng.uniform(0, 20)
        yaw = rng.normal(0.0, 4.0)
    if kind == "no_coupling":
        indentation = rng.uniform(-0.02, 0.0)
    elif rng.random() < 0.2:
        indentation = rng.uniform(0.0, 0.002)  # light touch: partial coupling
    else:
        indentation = rng.uniform(0.003, 0.012)  # working forces, ≈ 5-20 N
    R = ph.longitudinal_orientation_base(float(tilt)) @ _rot(2, float(yaw)) @ _rot(0, float(roll))
    T = ph.probe_on_skin_base(float(x) * s, float(y) * s, R, indentation_m=float(indentation))
    return T, kind


def generate(
    writer: SegDatasetWriter, *, frames: int, seed: int, show_progress: bool = True
) -> dict[str, int]:
    """Simulate `frames` frames into `writer`; returns the count of each frame kind."""
    rng = np.random.default_rng(seed)
    counts: dict[str, int] = {}
    ph: Phantom | None = None
    sim: UltrasoundSim | None = None
    placement = ""
    bar = tqdm(total=frames, desc="seg-dataset", file=sys.stderr, disable=not show_progress)
    for i in range(frames):
        if i % FRAMES_PER_PHANTOM == 0 or sim is None or ph is None:
            ph, placement = _phantom(rng)
            sim = UltrasoundSim(ph, seed=int(rng.integers(2**31)))
        T, kind = sample_pose(ph, rng)
        t_s = float(rng.uniform(0.0, ph.breathing_period_s))
        f = sim.frame(T, t_s=t_s)
        writer.add(
            f.image,
            f.liver_mask,
            group=i // FRAMES_PER_PHANTOM,
            kind=kind,
            placement=placement,
            coupled=float(f.coupled_fraction),
            has_liver=bool(f.liver_mask.any()),
        )
        counts[kind] = counts.get(kind, 0) + 1
        bar.update()
    bar.close()
    return counts
