"""`liverscan bench us`: one simulated 256x256 B-mode frame.

Times `UltrasoundSim.frame` end to end (wall clock, and the CPU time of the process): slicing
the label volume at the probe pose, tissue-fixed speckle, transmission, PSF blur, log
compression, the ground-truth mask and scan conversion, at poses along a scripted demonstration
(so the slices vary as they would in a scan).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from server.cli.bench import timing_summary
from server.errors import InvalidArgument
from sim.phantom import Phantom
from sim.sonographer import scripted_demo
from sim.ultrasound import UltrasoundSim


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--frames", type=int, default=400, help="frames to time (>= 200; default 400)"
    )
    parser.add_argument("--placement", default="A", help="phantom placement (default A)")
    parser.add_argument(
        "--breathing-mm", type=float, default=0.0, help="respiratory amplitude (default 0)"
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.frames < 200:
        raise InvalidArgument(
            f"--frames {args.frames}: use at least 200 frames for a stable median"
        )
    t0 = time.perf_counter()
    phantom = Phantom(args.placement, breathing_amplitude_mm=args.breathing_mm)
    _ = phantom.anatomy
    load_s = time.perf_counter() - t0
    us = UltrasoundSim(phantom, seed=0)
    demo = scripted_demo(phantom, seed=0, us=us)
    poses = demo.T_base_probe
    for T in poses[:20]:  # warm-up
        us.frame(T)
    samples, cpu = [], []
    for i in range(args.frames):
        T = poses[i % len(poses)]
        c, t = time.process_time(), time.perf_counter()
        us.frame(T, t_s=i / 20.0)
        samples.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    wall = timing_summary(samples, "frame")
    return {
        **wall,
        "frame_ms_min": float(min(samples) * 1e3),
        # CPU time of this process per frame (all threads): robust when other work shares the
        # machine's cores, where wall-clock figures include waiting for a core
        "frame_cpu_ms_median": float(sorted(cpu)[len(cpu) // 2] * 1e3),
        "frames": args.frames,
        "n_lines": us.config.n_lines,
        "n_samples": us.config.n_samples,
        "anatomy_load_s": load_s,
    }
