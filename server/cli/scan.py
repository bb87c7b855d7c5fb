"""`liverscan scan`: one full autonomous scan (S1 + S2) on the simulator, recorded as a session.

Prints one JSON object with `--json` (the keys of `pipelines.scan_runner.ScanReport`), a table
otherwise. Exit status 0 on success, 1 when the scan ran but did not succeed.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from server.cli.common import add_admittance_option, add_method_option
from server.cli.hints import SCAN_SETTING_FLAGS, flag_hints

HELP = "run one autonomous liver scan (S1 initial positioning, S2 enBIP imitation or a baseline)"


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("scan", parents=parents, help=HELP, description=HELP)
    p.add_argument("--model", default="latest", help="enBIP model id or folder (default: latest)")
    p.add_argument(
        "--seg-model",
        default=None,
        help="segmentation model id or folder (default: the one the enBIP model was trained "
        "with, else the newest); `truth` uses the simulator's ground-truth masks (an oracle)",
    )
    p.add_argument(
        "--strategy",
        default="A",
        choices=["A", "B", "C", "D"],
        type=str.upper,
        help="enBIP observation: A all, B pose only, C image only, D area + centroid (Sec. 3.3.2)",
    )
    p.add_argument(
        "--placement", default="A", help="phantom placement: A, B or x_m,y_m,yaw_deg (default A)"
    )
    p.add_argument(
        "--breathing", type=float, default=0.0, metavar="MM", help="respiratory motion amplitude"
    )
    p.add_argument(
        "--breathing-period", type=float, default=4.0, metavar="S", help="respiratory period"
    )
    p.add_argument("--seed", type=int, default=0, help="seeds every noise source of the run")
    add_method_option(p)
    add_admittance_option(p)
    p.add_argument(
        "--s1-fallback",
        type=float,
        default=None,
        metavar="E",
        help="when S1's search path ends without meeting Eq. (1), go back to its best waypoint "
        "if its image-state error was at most E (default 0.08); 0 fails there, as the paper's "
        "Algorithm 1",
    )
    p.add_argument("--recalibrate", action="store_true", help="re-run the hand-eye calibration")
    p.add_argument("--no-record", action="store_true", help="do not record the scan as a session")
    p.add_argument("--json", action="store_true", help="print one JSON object only")
    p.set_defaults(func=_run)


SCAN_FLAGS = {**SCAN_SETTING_FLAGS, "strategy": "--strategy", "S1 fallback": "--s1-fallback"}


def _run(args: argparse.Namespace) -> int:
    from server.cli.common import salvage_sessions
    from server.pipelines.scan_runner import ScanRunConfig, run_scan

    with flag_hints(SCAN_FLAGS):
        config = ScanRunConfig(
            model=args.model,
            strategy=args.strategy,
            placement=args.placement,
            breathing_mm=args.breathing,
            breathing_period_s=args.breathing_period,
            seed=args.seed,
            record=not args.no_record,
            recalibrate=args.recalibrate,
            seg_model=args.seg_model,
            admittance=args.admittance,
            method=args.method,
            e_fallback=args.s1_fallback,
        )
    if config.record:
        salvage_sessions(args.data)
    report = run_scan(args.data, config)
    data = report.to_json()
    if args.json:
        print(json.dumps(data))
    else:
        for key, value in data.items():
            shown = f"{value:.4f}" if isinstance(value, float) else value
            print(f"{key:24s} {shown}")
    return 0 if report.success else 1
