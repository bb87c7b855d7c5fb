"""The `liverscan` command line.

Each subcommand lives in its own `server/cmd_*.py` module exposing
`register(subparsers, parents)`; this file only assembles them.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

# Modules that each add one subcommand (or a group of them).
COMMAND_MODULES: tuple[str, ...] = (
    "server.cmd_serve",
    "server.cmd_bench",
    "server.cmd_us_snapshot",
    "server.cmd_train",
    "server.cmd_evaluate",
    "server.cmd_seg_dataset",
    "server.cmd_demos",
    "server.cmd_scan",
    "server.cmd_bootstrap",
)

DEFAULT_DATA = Path("recordings")


class CliError(Exception):
    """A user-facing command-line error: printed without a traceback, exit code 2."""


def common_parser() -> argparse.ArgumentParser:
    """Options every subcommand takes."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--data",
        type=Path,
        # SUPPRESS: a level that does not see --data must not overwrite the value another
        # level parsed (`liverscan demos --data X list` and `... list --data X` both work).
        default=argparse.SUPPRESS,
        metavar="DIR",
        help="data root holding sessions/, models/, scans/, reports/ (default: recordings/)",
    )
    return parent


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="liverscan",
        description=(
            "LiverScan Studio: record ultrasound scanning demonstrations on a simulated UR3, "
            "train enBIP models and run autonomous liver scans (Ma et al., 2026)."
        ),
    )
    parser.set_defaults(data=DEFAULT_DATA)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    parents = [common_parser()]
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub, parents)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except CliError as exc:
        print(f"liverscan {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
