"""The command line: every subcommand has --help and takes --data."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tomllib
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
        assert parser.description, f"liverscan {' '.join(path)} has no description"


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
    """Every import-linter contract of pyproject.toml is kept: sim and learner never import
    each other or server, and server's layers import downwards only."""
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"][
        "contracts"
    ]
    assert any(c["type"] == "layers" for c in contracts)
    exe = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(exe)], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    for contract in contracts:
        assert f"{contract['name']} KEPT" in out.stdout, contract["name"]
    assert f"Contracts: {len(contracts)} kept, 0 broken" in out.stdout


def test_server_is_packages_not_prefixed_modules() -> None:
    """server/ holds its parts as subpackages; no cmd_/bench_/train_/evaluate_ modules on top."""
    top = sorted(p.name for p in (ROOT / "server").glob("*.py"))
    prefixed = [n for n in top if n.startswith(("cmd_", "bench_", "train_", "evaluate_"))]
    assert prefixed == []
    for pkg in ("cli", "sessions", "pipelines", "studio"):
        assert (ROOT / "server" / pkg / "__init__.py").is_file(), pkg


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


@pytest.mark.slow
def test_json_output_is_one_object_even_when_a_library_prints(tmp_path: Path) -> None:
    # the studio's viser server prints a banner to stdout as it starts and stops
    argv = ["bench", "studio", "--rig", "fake", "--no-scan", "--headless-clients"]
    argv += ["--clients", "0", "--seconds", "2", "--data", str(tmp_path), "--json"]
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", *argv],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parents[1],
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)  # the whole of stdout
    assert result["mode"] == "headless" and result["ticks"] > 0
    assert "viser" in done.stderr  # the banner went to stderr instead
