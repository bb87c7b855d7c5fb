"""`liverscan bench enbip`: one enBIP step at the paper's sizes (D=12, B=15, N=50, latent 182).

Fits N synthetic correlated demos of 250–350 steps, then runs full inference runs on held-out
demos (strategy A, all dimensions observed), timing every ``run.step`` call. The first run is a
warm-up (it includes loading or compiling the step kernel) and is not timed. Also times the plain
vectorised ``"reference"`` step on the same inputs and reports the largest difference between
the two, and the phase error of the estimate against the known true phase.

The random normals of NOISE_BLOCK steps are drawn in one generator call, so one step in
NOISE_BLOCK is slower: the mean includes that cost, the median mostly does not.

With ``--accuracy`` it measures the phase instead of the time
(:mod:`learner.enbip_accuracy`): phase MAE and one-step prediction errors of the paper's filter
and of the robust one on (a) seeded synthetic problems with time-warped demos and (b), with
``--loo``, leave-one-out on the root's recorded demo sessions (image states as recorded).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from learner.enbip import NOISE_BLOCK, PRIOR_MEMBERS, EnBIP
from learner.enbip_accuracy import default_fitter
from learner.scan.policy import ScanConfig
from learner.synthetic import SyntheticTask
from server.cli.bench import timing_summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=10, help="timed inference runs (default 10)")
    parser.add_argument("--demos", type=int, default=50, help="demos N = ensemble size (50)")
    parser.add_argument("--dims", type=int, default=12, help="state dimension D (12)")
    parser.add_argument("--basis", type=int, default=15, help="basis functions B (15)")
    parser.add_argument(
        "--reference-runs", type=int, default=2, help="runs of the reference step (default 2)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--accuracy",
        action="store_true",
        help="measure phase MAE and prediction errors (paper vs robust filters) instead of time",
    )
    parser.add_argument(
        "--problems", type=int, default=3, help="--accuracy: synthetic problems (default 3)"
    )
    parser.add_argument(
        "--filter-seeds", type=int, default=3, help="--accuracy: filter seeds per run (default 3)"
    )
    parser.add_argument(
        "--hold",
        type=float,
        default=0.0,
        help="--accuracy: fraction of each synthetic demo holding its end (default 0)",
    )
    parser.add_argument(
        "--loo",
        action="store_true",
        help=(
            "--accuracy: also leave-one-out on the good demo sessions of --data, with the floor "
            "under it (loo_oracle_*: an oracle that knows each segment's duration as it begins)"
        ),
    )
    parser.add_argument(
        "--loo-noise-scale",
        type=float,
        default=None,
        help="--accuracy --loo: R_obs multiplier (default: the scan's observation_noise_scale)",
    )
    parser.add_argument(
        "--loo-demos",
        type=int,
        default=0,
        help="--accuracy: fit leave-one-out on the first this many demos (default: all)",
    )


def _run(
    model: EnBIP, y: np.ndarray, seed: int, method: str
) -> tuple[list[float], list[float], list[Any]]:
    """Wall-clock and thread-CPU seconds of every step, and the estimates."""
    run = model.start(rng=np.random.default_rng(seed), method=method)  # type: ignore[arg-type]
    wall: list[float] = []
    cpu: list[float] = []
    estimates = []
    clock, cpu_clock = time.perf_counter, time.thread_time
    for obs in y:
        c0 = cpu_clock()
        t0 = clock()
        est = run.step(obs)
        t1 = clock()
        cpu.append(cpu_clock() - c0)
        wall.append(t1 - t0)
        estimates.append(est)
    return wall, cpu, estimates


#: `EnBIP.start(velocity_reversion=...)` of the ablation's mean-reverting phase velocity: the
#: best of 0.005–0.2 on leave-one-out (NOTATION.md).
ABLATION_VELOCITY_REVERSION = 0.01

#: The ablation: the paper's filter, the robust one, the robust one with the paper's perturbed
#: observations instead of the deterministic update, the robust one with the scan's damped weight
#: update (`ScanConfig.weight_gain`), the robust one with prior members, and the robust one with
#: a mean-reverting phase velocity (not adopted).
FILTERS: dict[str, dict[str, Any]] = {
    "paper": {"filter": "paper"},
    "robust": {"filter": "robust"},
    "robust_stochastic": {"filter": "robust", "update": "stochastic"},
    "robust_scan": {"filter": "robust", "weight_gain": ScanConfig().weight_gain},
    "robust_prior": {"filter": "robust", "min_members": PRIOR_MEMBERS},
    "robust_reverting": {"filter": "robust", "velocity_reversion": ABLATION_VELOCITY_REVERSION},
}


def accuracy(args: argparse.Namespace) -> dict[str, Any]:
    """Phase MAE and one-step prediction errors, paper filter vs robust."""
    from learner.enbip_accuracy import leave_one_out_accuracy, synthetic_accuracy

    result: dict[str, Any] = {"synthetic_warp": 0.3, "synthetic_hold": args.hold}
    fitter = default_fitter(n_basis=args.basis)
    for name, start in FILTERS.items():
        t0 = time.perf_counter()
        acc = synthetic_accuracy(
            problems=args.problems,
            filter_seeds=args.filter_seeds,
            n_demos=args.demos,
            n_dims=args.dims,
            hold=args.hold,
            fitter=fitter,
            start_options=start,
            seed=args.seed,
        )
        result.update(acc.as_dict(f"synthetic_{name}_"))
        result[f"synthetic_{name}_s"] = time.perf_counter() - t0
    if args.loo:
        demos, paths = _recorded_demos(Path(args.data))
        if args.loo_demos:
            demos, paths = demos[: args.loo_demos], paths[: args.loo_demos]
        scale = args.loo_noise_scale
        if scale is None:
            # R_obs from the fit residuals of smooth demos is far below the demo-to-demo
            # mismatch; the scan scales it, and so does this (noise scale 1: MAE 0.13–0.2).
            scale = ScanConfig().observation_noise_scale
        result["loo_demos"] = len(demos)
        result["loo_noise_scale"] = scale
        for name, start in FILTERS.items():
            acc = leave_one_out_accuracy(
                demos,
                strategies=("A", "B", "C"),
                filter_seeds=args.filter_seeds,
                fitter=fitter,
                start_options={**start, "noise_scale": scale},
            )
            result.update(acc.as_dict(f"loo_{name}_"))
        result.update(_loo_bound(paths))
    return result


def _loo_bound(paths: list[Path]) -> dict[str, Any]:
    """The floor under the leave-one-out phase error (`phase_bound`): an oracle that knows each
    segment's and pause's duration as it begins, on the scripted demos among `paths`; and the
    oracles that learn a segment's duration only halfway through it (`reveal50`) or once it
    has ended (`reveal100`), a pause's once it has ended."""
    from server.cli.bench.phase_bound import oracle_phase_bound
    from server.pipelines.demos import PERSON_LIKE_OPERATOR
    from server.sessions import SessionSource, read_info

    seeds = []
    for p in paths:
        info = read_info(p)
        scripted = str(info.source) == str(SessionSource.SCRIPTED)
        if scripted and info.operator != PERSON_LIKE_OPERATOR and info.seed is not None:
            seeds.append(int(info.seed))
    bound = oracle_phase_bound(seeds)
    result: dict[str, Any] = {
        "loo_oracle_demos": bound.demos,
        "loo_oracle_phase_mae": bound.mae,
        "loo_oracle_phase_mae_by_decile": list(bound.mae_by_decile),
    }
    for name, reveal in (("reveal50", 0.5), ("reveal100", 1.0)):
        later = oracle_phase_bound(seeds, reveal=reveal)
        result[f"loo_oracle_{name}_phase_mae"] = later.mae
        result[f"loo_oracle_{name}_phase_mae_by_decile"] = list(later.mae_by_decile)
    return result


def _recorded_demos(data_root: Path) -> tuple[list[np.ndarray], list[Path]]:
    """The good demo sessions' system states ``(T_i, 12)`` with their recorded image states,
    and the sessions' paths."""
    from server.dataroot import DataRoot
    from server.errors import InvalidArgument
    from server.pipelines.demos import demo_set
    from server.pipelines.train_enbip import GOOD, select_sessions

    paths = select_sessions(DataRoot(data_root), GOOD)
    if len(paths) < 3:
        raise InvalidArgument(
            f"--data {data_root}: leave-one-out needs at least 3 good demo sessions, found "
            f"{len(paths)}; run `liverscan demos generate --data {data_root}`"
        )
    ds = demo_set(paths, segmenter=None)
    return [np.asarray(s, dtype=float) for s in ds.states], list(paths)


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.accuracy:
        return accuracy(args)
    rng = np.random.default_rng(args.seed)
    task = SyntheticTask.create(rng, n_dims=args.dims)
    demos = task.demos(rng, args.demos, 250, 350)
    t0 = time.perf_counter()
    model = EnBIP.fit(demos, n_basis=args.basis)
    fit_s = time.perf_counter() - t0

    tests = [task.demo(rng, int(rng.integers(250, 351))) for _ in range(args.runs + 1)]
    t0 = time.perf_counter()
    _run(model, tests[0][0], args.seed, "fast")  # warm-up: loads or compiles the kernel
    warmup_s = time.perf_counter() - t0

    samples: list[float] = []
    cpu_samples: list[float] = []
    errors: list[float] = []
    for k, (y, phase) in enumerate(tests[1:]):
        times, cpu, ests = _run(model, y, args.seed + k, "fast")
        samples += times
        cpu_samples += cpu
        errors += [abs(e.phase - p) for e, p in zip(ests, phase, strict=True)]

    ref_samples: list[float] = []
    max_diff = 0.0
    for k, (y, _) in enumerate(tests[1 : 1 + args.reference_runs]):
        times, _, ref = _run(model, y, args.seed + k, "reference")
        _, _, fast = _run(model, y, args.seed + k, "fast")
        ref_samples += times
        for a, b in zip(fast, ref, strict=True):
            max_diff = max(max_diff, float(np.abs(a.prediction - b.prediction).max()))

    result: dict[str, Any] = {
        **timing_summary(samples, "step"),
        # Thread CPU time: what the step costs when other processes compete for the cores.
        "step_cpu_ms_median": float(np.median(cpu_samples)) * 1e3,
        "steps_timed": len(samples),
        "fit_s": fit_s,
        "warmup_run_s": warmup_s,
        "phase_mae": float(np.mean(errors)),
        "state_dim": model.state_dim,
        "ensemble": model.n_demos,
        "dims": model.n_dims,
        "n_basis": model.n_basis,
        # One step in this many also draws the next block of random normals (in the mean and
        # the tail, rarely in the median).
        "noise_block_steps": NOISE_BLOCK,
    }
    if ref_samples:
        result.update(timing_summary(ref_samples, "reference_step"))
        result["fast_vs_reference_max_abs_diff"] = max_diff
    return result
