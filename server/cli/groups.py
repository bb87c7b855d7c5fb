"""Subcommand groups (`bench NAME`, `train NAME`, `evaluate NAME`).

Each entry is a module exposing `add_arguments(parser)` and `run(args) -> dict | int | None`.
A dict is printed as a table, or as one JSON object with `--json`; an int is the exit code.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from types import ModuleType
from typing import Any

from server.cli.common import print_result


def register_group(
    sub: Any,
    parents: list[argparse.ArgumentParser],
    *,
    name: str,
    help_text: str,
    entries: dict[str, tuple[ModuleType, str]],
) -> None:
    """Add `liverscan NAME ENTRY` for every entry."""
    group = sub.add_parser(name, parents=parents, help=help_text, description=help_text)
    names = group.add_subparsers(dest=name, metavar="WHAT", required=True)
    for entry, (module, text) in entries.items():
        p = names.add_parser(entry, parents=parents, help=text, description=text)
        p.add_argument("--json", action="store_true", help="print one JSON object only")
        module.add_arguments(p)
        p.set_defaults(func=_runner(module))


def _runner(module: ModuleType) -> Any:
    def run(args: argparse.Namespace) -> int:
        if args.json:
            # one JSON object on stdout: what libraries print meanwhile (viser's banner, Ray's
            # notices) goes to stderr
            with contextlib.redirect_stdout(sys.stderr):
                result = module.run(args)
        else:
            result = module.run(args)
        if isinstance(result, dict):
            print_result(result, as_json=args.json)
            return 0
        return int(result or 0)

    return run
