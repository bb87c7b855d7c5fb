"""Subcommand groups (`bench NAME`, `train NAME`, `evaluate NAME`) assembled from modules.

Each entry of a group lives in `server/<prefix>_<name>.py` exposing `add_arguments(parser)`
and `run(args) -> dict | int | None`. A dict is printed as a table, or as one JSON object with
`--json`; an int is the exit code.
"""

from __future__ import annotations

import argparse
import importlib
import json
from typing import Any


def register_group(
    sub: Any,
    parents: list[argparse.ArgumentParser],
    *,
    name: str,
    prefix: str,
    help_text: str,
    entries: dict[str, str],
) -> None:
    """Add `liverscan NAME ENTRY` for every entry whose module exists."""
    group = sub.add_parser(name, parents=parents, help=help_text, description=help_text)
    names = group.add_subparsers(dest=name, metavar="WHAT", required=True)
    for entry, text in entries.items():
        module_name = f"server.{prefix}_{entry}"
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        p = names.add_parser(entry, parents=parents, help=text, description=text)
        p.add_argument("--json", action="store_true", help="print one JSON object only")
        module.add_arguments(p)
        p.set_defaults(func=_runner(module))


def _runner(module: Any) -> Any:
    def run(args: argparse.Namespace) -> int:
        result = module.run(args)
        if isinstance(result, dict):
            if args.json:
                print(json.dumps(result))
            else:
                _print_table(result)
            return 0
        return int(result or 0)

    return run


def _print_table(result: dict[str, Any], indent: str = "") -> None:
    for key, value in result.items():
        if isinstance(value, dict):
            print(f"{indent}{key}:")
            _print_table(value, indent + "  ")
        else:
            shown = f"{value:.4f}" if isinstance(value, float) else value
            print(f"{indent}{key:32s} {shown}")
