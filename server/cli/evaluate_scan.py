"""`liverscan evaluate scan`: strategies A–D, force and placements on the simulator (Table 3,
Figs. 7–11; see `server.pipelines.evaluate_scan`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from server.cli.common import add_admittance_option
from server.cli.hints import SCAN_SETTING_FLAGS, flag_hints

FLAGS = {
    **SCAN_SETTING_FLAGS,
    "runs": "--runs",
    "strategies": "--strategies",
    "strategy": "--strategies",
}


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
    add_admittance_option(parser)
    parser.add_argument("--out", type=Path, default=None, help="report folder")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from server.cli.common import salvage_sessions
    from server.pipelines.evaluate_scan import EvaluateScanConfig, evaluate_scans, short_report

    with flag_hints(FLAGS):
        config = EvaluateScanConfig(
            strategies=tuple(args.strategies.split(",")),
            runs=args.runs,
            placement=args.placement,
            breathing_mm=args.breathing,
            breathing_period_s=args.breathing_period,
            model=args.model,
            seg_model=args.seg_model,
            seed=args.seed,
            fig11=not args.no_fig11,
            out=args.out,
            admittance=args.admittance,
        )

    def show(fraction: float, message: str) -> None:
        print(message, flush=True)

    salvage_sessions(args.data)  # once, before the scans record
    report = evaluate_scans(args.data, config, progress=None if args.json else show)
    return short_report(report)
