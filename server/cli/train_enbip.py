"""`liverscan train enbip`: fit an enBIP model from demo sessions
(`server.pipelines.train_enbip`); one line per step unless `--json`."""

from __future__ import annotations

import argparse
from typing import Any

from server.dataroot import DataRoot
from server.errors import BadArgument
from server.pipelines.train_enbip import ALL, GOOD, TrainEnbipConfig, train_enbip

HELP = "fit an enBIP model from demo sessions"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--sessions",
        default="good",
        metavar="good|all|ID,...",
        help="demo sessions to train on: 'good' (labelled good, default), 'all' (every demo, "
        "bad ones included) or comma-separated session ids",
    )
    parser.add_argument(
        "--seg-model",
        default="latest",
        metavar="ID|latest|recorded",
        help="segmentation model for the demos' image states (default: the newest); "
        "'recorded' uses the image states stored with the sessions",
    )
    parser.add_argument(
        "--n-basis", type=int, default=15, help="Gaussian basis functions per dimension (15)"
    )


def config_from_args(args: argparse.Namespace) -> TrainEnbipConfig:
    """The pipeline's config from the parsed options."""
    which = args.sessions.strip()
    sessions: str | tuple[str, ...] = (
        which if which in (GOOD, ALL) else tuple(s.strip() for s in which.split(","))
    )
    if not any(sessions):
        raise BadArgument("--sessions: give good, all or a comma-separated list of session ids")
    return TrainEnbipConfig(sessions=sessions, seg_model=args.seg_model, n_basis=args.n_basis)


def run(args: argparse.Namespace) -> dict[str, Any]:
    config = config_from_args(args)
    last = [""]

    def progress(fraction: float, message: str) -> None:
        if message != last[0]:
            last[0] = message
            print(message, flush=True)

    record = train_enbip(DataRoot(args.data), config, progress=None if args.json else progress)
    out = dict(record)
    out["sessions"] = len(record.get("sessions", []))
    out["skipped"] = len(record.get("skipped", []))
    return out
