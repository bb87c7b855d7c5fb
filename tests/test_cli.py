"""The command line: every subcommand has --help and takes --data."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from server.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def _leaf_parsers(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not actions:
        yield prefix, parser
        return
    for name, child in actions[0].choices.items():
        yield from _leaf_parsers(child, (*prefix, name))


def test_every_subcommand_takes_data_and_help() -> None:
    leaves = list(_leaf_parsers(build_parser()))
    assert len(leaves) >= 3
    for path, parser in leaves:
        options = {s for a in parser._actions for s in a.option_strings}
        assert "--data" in options, f"liverscan {' '.join(path)} lacks --data"
        assert "--help" in options, f"liverscan {' '.join(path)} lacks --help"
        assert parser.description or parser.format_help(), path


def test_help_runs_as_a_console_script() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    assert "liverscan" in out.stdout
    assert "bench" in out.stdout


def test_unknown_subcommand_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["no-such-command"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_import_contracts_hold() -> None:
    """sim and learner never import each other or server (pyproject [tool.importlinter])."""
    exe = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(exe)], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Contracts: 2 kept, 0 broken" in out.stdout


@pytest.mark.parametrize(
    "argv",
    [
        ["bench", "--data", "/tmp/x", "lab"],
        ["bench", "lab", "--data", "/tmp/x"],
    ],
)
def test_data_is_kept_at_any_level(argv: list[str]) -> None:
    args = build_parser().parse_args(argv)
    assert args.data == Path("/tmp/x")


def test_data_defaults_to_recordings() -> None:
    assert build_parser().parse_args(["bench", "lab"]).data == Path("recordings")


def test_readme_commands_parse() -> None:
    """Every `liverscan …` line in the README is a valid command line (it cannot rot)."""
    lines = [
        line.split("#")[0].split()
        for line in (ROOT / "README.md").read_text().splitlines()
        if line.startswith(".venv/bin/liverscan ")
    ]
    assert len(lines) >= 10
    parser = build_parser()
    for argv in lines:
        args = parser.parse_args(argv[1:])
        assert callable(args.func), argv
