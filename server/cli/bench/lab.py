"""`liverscan bench lab`: servo step, application tick and RGB-D render of the simulated lab.

The probe presses on the phantom under admittance control and slides along the midline while
it is timed, so every servo step runs the F/T sensor, Kalman filter, Eq. (19)–(20), IK and two
physics substeps with skin contact.
"""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from server.cli.bench import timing_summary

if TYPE_CHECKING:  # pybullet loads (and prints its banner) only when the benchmark runs
    from sim.rig import SimRig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ticks", type=int, default=200, help="20 Hz ticks to time (default 200)")
    parser.add_argument("--rgbd", type=int, default=20, help="RGB-D frames to time (default 20)")
    parser.add_argument("--placement", default="A", help="phantom placement: A, B or x,y,yaw")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random source")


def _probe_down(rig: SimRig, x_ph: float, lift_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rig.phantom.T_base_phantom[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = rig.phantom.skin_point_base(x_ph, 0.0) + np.array([0.0, 0.0, lift_m])
    return T


def _time_ticks(rig: SimRig, n_ticks: int) -> tuple[list[float], list[float]]:
    """Press, then slide; returns tick and servo-step durations (s)."""
    rig.command_pose(_probe_down(rig, 0.02, 0.01))
    for _ in range(30):
        rig.tick()
    rig.set_admittance(True)
    for _ in range(60):
        rig.tick()
    servo: list[float] = []
    original = rig.servo_step

    def timed_step() -> None:
        t0 = time.perf_counter()
        original()
        servo.append(time.perf_counter() - t0)

    rig.servo_step = timed_step  # type: ignore[method-assign]
    ticks = []
    for k in range(n_ticks):
        rig.command_pose(_probe_down(rig, 0.02 + 0.1 * (k + 1) / n_ticks, 0.01))
        t0 = time.perf_counter()
        rig.tick()
        ticks.append(time.perf_counter() - t0)
    rig.servo_step = original  # type: ignore[method-assign]
    return ticks, servo


def run(args: argparse.Namespace) -> dict[str, Any]:
    from sim.rig import SimRig

    """Time servo steps, ticks (with and without the B-mode simulator) and RGB-D frames."""
    out: dict[str, Any] = {}
    with SimRig(args.placement, seed=args.seed, ultrasound=True) as rig:
        ticks, servo = _time_ticks(rig, args.ticks)
        out.update(timing_summary(servo, "servo_step"))
        out.update(timing_summary(ticks, "tick"))
        out["ultrasound_in_tick"] = rig.ultrasound_enabled
        frames = []
        for _ in range(args.rgbd):
            t0 = time.perf_counter()
            rig.rgbd()
            frames.append(time.perf_counter() - t0)
        out.update(timing_summary(frames, "rgbd"))
        out["force_n_last"] = float(rig.observe().wrench_filtered[2])
    with SimRig(args.placement, seed=args.seed, ultrasound=False) as rig:
        ticks, _ = _time_ticks(rig, args.ticks)
        out.update(timing_summary(ticks, "tick_no_ultrasound"))
    out.update(ticks=args.ticks, rgbd_frames=args.rgbd, placement=args.placement)
    return out
