"""`liverscan evaluate scan`: the paper's Table 3 and Figs. 7–11 reproduced in simulation.

For each strategy, J scans differing by seed (start pose, F/T and camera noise, speckle, marker
detection, ensemble draws) are run and recorded. Table 3: repeatability of the final position
``e_p`` (Eq. 21) and orientation ``e_q`` (Eqs. 22–23, about the Riemannian mean) over the
successful runs, inference steps (mean ± std), successes, per-step enBIP time; extra columns: the
plane error against the simulator's standard plane and the steady contact force. Markdown, JSON
and figures go to ``<data>/reports/scan-<UTC time>/``.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from server.errors import InvalidArgument
from server.pipelines.scan_runner import ScanReport, load_scan_model, resolve_enbip, run_scan


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--strategies", default="A,B,C,D", help="comma-separated, e.g. A,B,C,D")
    parser.add_argument("--runs", type=int, default=10, help="scans per strategy (J, default 10)")
    parser.add_argument(
        "--placement", default="A", help="phantom placement: A, B or x_m,y_m,yaw_deg (default A)"
    )
    parser.add_argument("--breathing", type=float, default=0.0, metavar="MM", help="amplitude")
    parser.add_argument("--breathing-period", type=float, default=4.0, metavar="S")
    parser.add_argument("--model", default="latest", help="enBIP model id (default: latest)")
    parser.add_argument(
        "--seg-model",
        default=None,
        help="segmentation model id (default: the enBIP model's); `truth` uses the "
        "simulator's ground-truth masks (an oracle, to evaluate the policy alone)",
    )
    parser.add_argument("--seed", type=int, default=0, help="run j uses seed + j")
    parser.add_argument(
        "--no-fig11", action="store_true", help="skip the extra placement-B scan of Fig. 11"
    )
    parser.add_argument("--out", type=Path, default=None, help="report folder")


def repeatability(positions: np.ndarray, quats: np.ndarray) -> tuple[float, float]:
    """``e_p`` (Eq. 21, m) and ``e_q`` (Eqs. 22–23, rad) of J final poses (J >= 2)."""
    from learner.manifold import angular_distance, riemannian_mean

    J = len(positions)
    if J < 2:
        return math.nan, math.nan
    p = np.asarray(positions, dtype=float)
    e_p = math.sqrt(float(np.sum((p - p.mean(axis=0)) ** 2)) / (J - 1))
    q_bar = riemannian_mean(np.asarray(quats, dtype=float))
    theta = angular_distance(np.asarray(quats, dtype=float), q_bar)
    e_q = math.sqrt(float(np.sum(theta**2)) / (J - 1))
    return e_p, e_q


def _nan_stats(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    return (float(v.mean()), float(v.std())) if v.size else (math.nan, math.nan)


def summarise(reports: Sequence[ScanReport]) -> dict[str, Any]:
    """One Table 3 row from J scans of one strategy."""
    ok = [r for r in reports if r.success]
    e_p, e_q = repeatability(
        np.array([r.final_position_m for r in ok]).reshape(-1, 3),
        np.array([r.final_wxyz for r in ok]).reshape(-1, 4),
    )
    steps = _nan_stats([float(r.inference_steps) for r in ok])
    step_ms = _nan_stats([r.enbip_step_ms_mean for r in reports])
    step_med = [r.enbip_step_ms_median for r in reports if math.isfinite(r.enbip_step_ms_median)]
    plane_mm = _nan_stats([r.plane_error_mm for r in ok])
    plane_deg = _nan_stats([r.plane_error_deg for r in ok])
    force = _nan_stats([r.force_steady_mean_n for r in reports])
    force_std = _nan_stats([r.force_steady_std_n for r in reports])
    outcomes: dict[str, int] = {}
    for r in reports:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    return {
        "runs": len(reports),
        "successes": len(ok),
        "phase_done": sum(1 for r in reports if r.phase_done),
        "plane_reached": sum(1 for r in reports if r.plane_reached),
        # against the true progress along the demos' mean path, over all runs (issue #13)
        "phase_error_mean": _nan_stats([r.phase_error_mean for r in reports])[0],
        "phase_error_final_max": max(
            (r.phase_error_final for r in reports if math.isfinite(r.phase_error_final)),
            default=math.nan,
        ),
        "e_p_m": e_p,
        "e_q_rad": e_q,
        "steps_mean": steps[0],
        "steps_std": steps[1],
        "enbip_step_ms_mean": step_ms[0],
        "enbip_step_ms_median": float(np.median(step_med)) if step_med else math.nan,
        "plane_error_mm_mean": plane_mm[0],
        "plane_error_mm_max": max((r.plane_error_mm for r in ok), default=math.nan),
        "plane_error_deg_mean": plane_deg[0],
        "plane_error_deg_max": max((r.plane_error_deg for r in ok), default=math.nan),
        "force_steady_mean_n": force[0],
        "force_steady_std_n": force_std[0],
        "force_max_n": max((r.force_max_n for r in reports), default=math.nan),
        "realtime_factor_mean": _nan_stats([r.realtime_factor for r in reports])[0],
        "outcomes": outcomes,
        "sessions": [r.session for r in reports],
    }


def _fmt(v: Any, spec: str = ".4f") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def markdown(table: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Autonomous scan evaluation (paper Table 3, in simulation)",
        "",
        f"Model `{meta['model']}`, placement {meta['placement']}, breathing "
        f"{meta['breathing_mm']} mm / {meta['breathing_period_s']} s, J = {meta['runs']} runs "
        f"per strategy (seeds {meta['seed']}…{meta['seed'] + meta['runs'] - 1}).",
        "",
        "| Strategy | e_p (m) | e_q (rad) | inference steps | successes | enBIP step, median (ms) "
        "| plane error (mm / °) | steady force (N) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s, row in table.items():
        lines.append(
            f"| {s} | {_fmt(row['e_p_m'])} | {_fmt(row['e_q_rad'])} | "
            f"{_fmt(row['steps_mean'], '.0f')} ± {_fmt(row['steps_std'], '.0f')} | "
            f"{row['successes']}/{row['runs']} | {_fmt(row['enbip_step_ms_median'], '.3f')} | "
            f"{_fmt(row['plane_error_mm_mean'], '.2f')} / "
            f"{_fmt(row['plane_error_deg_mean'], '.2f')} | "
            f"{_fmt(row['force_steady_mean_n'], '.2f')} ± "
            f"{_fmt(row['force_steady_std_n'], '.2f')} |"
        )
    lines += [
        "",
        "Paper (Table 3): A 0.0024 m / 0.0153 rad / 244 ± 12 / 10 of 10; B 0.0012 / 0.0091 / "
        "303 ± 6 / 10; C 0.0046 / 0.0295 / 170 ± 13 / 10; D 0.0041 / 0.0255 / 175 ± 26 / 8; "
        "force 13.92 ± 0.32 N at 14 N.",
        "",
        "e_p, e_q, steps and plane errors over the successful runs; success = φ ≥ 0.98 without a "
        "stop (phase_done) and the final pose within 3 mm / 3° of the ground-truth standard "
        "plane (plane_reached).",
        "",
    ]
    for s, row in table.items():
        lines.append(
            f"- {s}: outcomes {row['outcomes']}; phase done {row['phase_done']}, plane reached "
            f"{row['plane_reached']} of {row['runs']}"
        )
    figs = meta.get("figures", [])
    if figs:
        lines += ["", "Figures: " + ", ".join(f"[{Path(f).name}]({Path(f).name})" for f in figs)]
    return "\n".join(lines) + "\n"


def evaluate(
    data_root: Path,
    *,
    strategies: Sequence[str] = ("A", "B", "C", "D"),
    runs: int = 10,
    placement: str = "A",
    breathing_mm: float = 0.0,
    breathing_period_s: float = 4.0,
    model: str = "latest",
    seg_model: str | None = None,
    seed: int = 0,
    fig11: bool = True,
    out: Path | None = None,
    segmenter_factory: Callable[[Any], Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the evaluation and write the report; returns the JSON report."""
    if runs < 1:
        raise InvalidArgument(f"--runs must be at least 1, got {runs}")
    strategies = [s.strip().upper() for s in strategies if s.strip()]
    bad = [s for s in strategies if s not in ("A", "B", "C", "D")]
    if bad or not strategies:
        raise InvalidArgument(f"--strategies: use a comma-separated subset of A,B,C,D (got {bad})")
    data_root = Path(data_root)
    model_dir = resolve_enbip(data_root, model)
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    out = out or data_root / "reports" / f"scan-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    all_reports: dict[str, list[ScanReport]] = {}
    for s in strategies:
        all_reports[s] = []
        for j in range(runs):
            rep = run_scan(
                data_root,
                model=str(model_dir),
                strategy=s,
                placement=placement,
                breathing_mm=breathing_mm,
                breathing_period_s=breathing_period_s,
                seed=seed + j,
                seg_model=seg_model,
                segmenter_factory=segmenter_factory,
                keep_trace=True,
            )
            all_reports[s].append(rep)
            if progress:
                progress(
                    f"strategy {s} run {j + 1}/{runs}: {rep.outcome}, steps {rep.inference_steps}"
                    f", plane {rep.plane_error_mm:.1f} mm / {rep.plane_error_deg:.1f}°, "
                    f"{rep.wall_s:.0f} s"
                )
    extra: dict[str, ScanReport] = {}
    if fig11:
        other = "B" if placement.upper() != "B" else "A"
        extra[other] = run_scan(
            data_root,
            model=str(model_dir),
            strategy=strategies[0],
            placement=other,
            breathing_mm=breathing_mm,
            breathing_period_s=breathing_period_s,
            seed=seed,
            seg_model=seg_model,
            segmenter_factory=segmenter_factory,
            keep_trace=True,
        )
        if progress:
            progress(f"placement {other} for Fig. 11: {extra[other].outcome}")
    table = {s: summarise(r) for s, r in all_reports.items()}
    meta: dict[str, Any] = {
        "model": model_dir.name,
        "seg_model": next(
            (r.seg_model for reps in all_reports.values() for r in reps), seg_model or ""
        ),
        "placement": placement,
        "breathing_mm": breathing_mm,
        "breathing_period_s": breathing_period_s,
        "runs": runs,
        "seed": seed,
    }
    scan_model, _ = load_scan_model(model_dir)
    from server.pipelines.figures import write_figures

    meta["figures"] = [
        str(p) for p in write_figures(out, scan_model, all_reports, placement, extra)
    ]
    report = {
        **meta,
        "report_dir": str(out),
        "table3": table,
        "extra_placement": {k: v.to_json() for k, v in extra.items()},
        "runs_detail": {s: [r.to_json() for r in reps] for s, reps in all_reports.items()},
    }
    (out / "report.json").write_text(json.dumps(_clean(report), indent=2))
    (out / "report.md").write_text(markdown(table, meta))
    return report


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def run(args: argparse.Namespace) -> dict[str, Any]:
    from server.errors import ServerError
    from sim.errors import SimError

    progress = None if args.json else (lambda m: print(m, flush=True))
    try:
        report = evaluate(
            args.data,
            strategies=args.strategies.split(","),
            runs=args.runs,
            placement=args.placement,
            breathing_mm=args.breathing,
            breathing_period_s=args.breathing_period,
            model=args.model,
            seg_model=args.seg_model,
            seed=args.seed,
            fig11=not args.no_fig11,
            out=args.out,
            progress=progress,
        )
    except (ServerError, SimError) as exc:
        raise InvalidArgument(str(exc)) from None
    short = {k: v for k, v in report.items() if k not in ("runs_detail", "extra_placement")}
    for row in short["table3"].values():
        row.pop("sessions", None)
    return _clean(short)
