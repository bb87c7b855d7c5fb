"""`liverscan bench loop`: the closed-loop scan tick, timed part by part.

One S2 tick of the autonomous scan on the simulated lab: the rig tick (125 Hz servo with IK and
admittance, physics, the B-mode frame), segmentation of the frame, the image state ξ, one enBIP
step and the next pose command. The probe is first brought into contact on the skin by running
the policy until S2 starts; then S2 ticks are timed. `tick_ms_*` is the whole tick; the parts are
reported too. Timings are medians/p95 over the measured ticks, never asserted by tests.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from server.cli.bench import timing_summary
from server.errors import InvalidArgument


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ticks", type=int, default=200, help="S2 ticks to time (default 200)")
    parser.add_argument("--model", default="latest", help="enBIP model (default: latest)")
    parser.add_argument("--seg-model", default=None, help="segmentation model (default: latest)")
    parser.add_argument(
        "--strategy",
        default="A",
        choices=["A", "B", "C", "D"],
        type=str.upper,
        help="observation strategy (default A)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--seg-threads",
        type=int,
        default=1,
        help="torch threads of the segmentation network (default 1, as scans use)",
    )
    parser.add_argument(
        "--e-c",
        type=float,
        default=0.04,
        help="S1 switching threshold of Eq. (1) (default 0.04, as `liverscan scan`); a large "
        "value starts S2 at the first waypoint, to time S2 with a segmentation model that never "
        "meets Eq. (1)",
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    from learner.scan import ScanConfig, ScanPolicy, Stage, Strategy
    from server.dataroot import DataRoot
    from server.pipelines.scan_runner import (
        CLEAR_VIEW_M,
        load_or_calibrate,
        load_scan_model,
        load_segmenter,
    )
    from sim.rig import SimRig

    if args.ticks < 10:
        raise InvalidArgument(f"--ticks must be at least 10, got {args.ticks}")
    if args.seg_threads < 1:
        raise InvalidArgument(f"--seg-threads must be at least 1, got {args.seg_threads}")
    root = DataRoot(args.data)
    folder = root.enbip_model(args.model)
    model, meta = load_scan_model(folder)
    segment, seg_id = load_segmenter(
        root, args.seg_model or meta.get("seg_model"), threads=args.seg_threads
    )
    timings: dict[str, list[float]] = {k: [] for k in ("tick", "rig", "seg", "policy")}

    def timed_segment(frame: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        mask = segment(frame)
        timings["seg"].append(time.perf_counter() - t0)
        return mask

    # Slow S2 down so that it lasts for the measured ticks (the guard still moves it on).
    cfg = ScanConfig(
        strategy=Strategy(args.strategy),
        clear_view_position_m=CLEAR_VIEW_M,
        s2_max_ticks=args.ticks + 50,
        e_c=args.e_c,
    )
    model.enbip.start(rng=0).step(np.zeros(model.enbip.n_dims))  # compile the step kernel
    with SimRig("A", seed=args.seed) as rig:
        cal, _ = load_or_calibrate(root, rig)
        policy = ScanPolicy(
            rig, model, timed_segment, cal.T_base_camera, config=cfg,
            rng=np.random.default_rng(args.seed),
        )  # fmt: skip
        obs = rig.observe()
        measured = 0
        while not policy.done and measured < args.ticks:
            t0 = time.perf_counter()
            n_seg = len(timings["seg"])
            report = policy.step(obs)
            t1 = time.perf_counter()
            obs = rig.tick()
            t2 = time.perf_counter()
            if report.stage is Stage.S2 and report.prediction is not None:
                seg_s = timings["seg"][-1] if len(timings["seg"]) > n_seg else 0.0
                timings["tick"].append(t2 - t0)
                timings["rig"].append(t2 - t1)
                timings["policy"].append(t1 - t0 - seg_s)
                measured += 1
        steps = list(policy.imitation.step_s) if policy.imitation is not None else []
        why = policy.result.message if policy.result is not None else "still running"
    if measured < 10:
        raise InvalidArgument(f"only {measured} S2 ticks to time ({why})")
    out: dict[str, Any] = {"ticks": measured, "model": folder.name, "seg_model": seg_id}
    out.update(timing_summary(timings["tick"], "tick"))
    out.update(timing_summary(timings["rig"], "rig_tick"))
    out.update(timing_summary(timings["seg"][-measured:], "segmentation"))
    out.update(timing_summary(timings["policy"], "policy"))
    out.update(timing_summary(steps[-measured:], "enbip_step"))
    out["realtime_factor_median"] = 50.0 / out["tick_ms_median"]
    return out
