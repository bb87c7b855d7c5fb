"""Pipeline configs validate themselves in plain words, and `liverscan` shows their errors as
one line with exit status 2 (never a traceback), naming the option to change."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from server.cli import main
from server.errors import BadArgument, Cancelled, Conflict, Unavailable
from server.pipelines.evaluate_scan import EvaluateScanConfig
from server.pipelines.evaluate_seg import EvaluateSegConfig
from server.pipelines.scan_runner import ScanInterrupted, ScanRunConfig, ScanSetupError
from server.pipelines.seg_dataset import SegDatasetConfig

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"strategy": "E"}, r"strategy must be one of A, B, C or D, got 'E'"),
        ({"placement": "nowhere"}, r"unknown phantom placement 'nowhere'"),
        ({"placement": "0.1,0.3"}, r"unknown phantom placement"),
        ({"breathing_mm": -1.0}, r"breathing amplitude must lie in \[0, 40\] mm"),
        ({"breathing_mm": math.nan}, r"breathing amplitude must lie in"),
        ({"breathing_period_s": 0.5}, r"breathing period must be at least 1 s, got 0.5"),
        ({"seed": -1}, r"seed must lie in"),
        ({"seg_threads": 0}, r"segmentation threads must be at least 1"),
        ({"e_fallback": -0.1}, r"S1 fallback must lie in \[0, 1\], got -0.1"),
        ({"e_fallback": math.inf}, r"S1 fallback must lie in"),
    ],
)
def test_scan_config_names_its_bad_setting(options: dict[str, Any], match: str) -> None:
    with pytest.raises(BadArgument, match=match) as caught:
        ScanRunConfig(**options)
    assert "--" not in str(caught.value)  # a browser user reads this too


def test_scan_config_normalises_the_strategy() -> None:
    config = ScanRunConfig(strategy="c")
    assert config.strategy == "C" and config.scan_config().strategy.value == "C"


def test_scan_config_sets_s1s_fallback_or_keeps_the_policys() -> None:
    from learner.scan import ScanConfig

    assert ScanRunConfig().scan_config().e_fallback == ScanConfig().e_fallback > 0
    paper = ScanRunConfig(strategy="B", e_fallback=0.0).scan_config()
    assert paper.e_fallback == 0.0 and paper.strategy.value == "B"
    own = ScanRunConfig(policy=ScanConfig(e_c=0.002), e_fallback=0.05).scan_config()
    assert (own.e_fallback, own.e_c) == (0.05, 0.002)  # the rest of a given policy is kept


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"runs": 0}, r"runs must be at least 1, got 0"),
        ({"strategies": ("A", "E")}, r"strategies must be a subset of A, B, C and D"),
        ({"strategies": (" ",)}, r"strategies must be a subset"),
        ({"placement": "nowhere"}, r"unknown phantom placement"),
        ({"breathing_mm": 41.0}, r"breathing amplitude"),
    ],
)
def test_evaluate_scan_config_names_its_bad_setting(options: dict[str, Any], match: str) -> None:
    with pytest.raises(BadArgument, match=match) as caught:
        EvaluateScanConfig(**options)
    assert "--" not in str(caught.value)


def test_evaluate_scan_config_gives_each_run_its_seed() -> None:
    config = EvaluateScanConfig(strategies=("b", "A"), runs=3, seed=10, seg_model="truth")
    assert config.strategies == ("B", "A")
    run = config.scan("B", 2, placement="A")
    assert (run.strategy, run.seed, run.placement, run.keep_trace) == ("B", 12, "A", True)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"archs": ("vit",)}, r"unknown network\(s\) \['vit'\]"),
        ({"folds": 1}, r"folds must be at least 2"),
        ({"frames": 3}, r"frames must be at least 4"),
        ({"epochs": 0}, r"epochs must be at least 1"),
        ({"latency_runs": 0}, r"latency runs must be at least 1"),
        ({"lr": 0.0}, r"learning rate must be positive"),
        ({"models": (" ",)}, r"name at least one trained model"),
    ],
)
def test_evaluate_seg_config_names_its_bad_setting(options: dict[str, Any], match: str) -> None:
    with pytest.raises(BadArgument, match=match):
        EvaluateSegConfig(**options)


def test_seg_dataset_config_names_its_bad_setting() -> None:
    with pytest.raises(BadArgument, match=r"frames must be at least 1, got 0"):
        SegDatasetConfig(frames=0)


def test_scan_errors_are_members_of_the_error_tree() -> None:
    assert issubclass(ScanSetupError, Unavailable)
    stop = ScanInterrupted("emergency_stop", "stopped where it was")
    assert isinstance(stop, Cancelled) and stop.outcome == "emergency_stop"


@pytest.mark.parametrize(
    ("argv", "words", "flag"),
    [
        (["scan", "--placement=nowhere"], "unknown phantom placement 'nowhere'", "--placement"),
        (["evaluate", "scan", "--placement", "1,2"], "unknown phantom placement", "--placement"),
        (["scan", "--breathing", "-2"], "breathing amplitude", "--breathing"),
        (["scan", "--s1-fallback", "2"], "S1 fallback must lie in [0, 1]", "--s1-fallback"),
        (["evaluate", "scan", "--runs", "0"], "runs must be at least 1, got 0", "--runs"),
        (["evaluate", "scan", "--strategies", "A,X"], "strategies must be", "--strategies"),
        (["evaluate", "seg", "--folds", "1"], "folds must be at least 2", "--folds"),
        (["seg-dataset", "--frames", "0"], "frames must be at least 1", "--frames"),
        (["demos", "generate", "--count", "0"], "count must be at least 1", "--count"),
    ],
)
def test_bad_options_exit_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], words: str, flag: str
) -> None:
    assert main([*argv, "--data", str(tmp_path)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1, err
    assert words in err and "Traceback" not in err
    assert err.endswith(f"(option {flag})")
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_scan_without_a_model_exits_2_naming_the_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", "scan", "--data", str(tmp_path), "--runs", "1"]) == 2
    err = capsys.readouterr().err
    assert "no enBIP model" in err and len(err.strip().splitlines()) == 1


def test_the_command_shows_no_traceback(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for argv in (["scan", "--placement=nowhere"], ["evaluate", "scan", "--runs", "0"]):
        done = subprocess.run(
            [sys.executable, "-m", "server.cli", *argv, "--data", str(tmp_path)],
            capture_output=True,
            text=True,
            env=env,
            cwd=ROOT,
            timeout=120,
        )
        assert done.returncode == 2, done.stderr
        assert "Traceback" not in done.stderr
        # one line: not even pybullet's banner (the physics engine loads only when a rig starts)
        lines = done.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"liverscan {argv[0]}: error: "), lines


def test_seg_dataset_reports_progress_and_is_written_whole(tmp_path: Path) -> None:
    from learner.seg.data import load_dataset
    from server.pipelines.seg_dataset import build_seg_dataset

    seen: list[float] = []
    report = build_seg_dataset(
        tmp_path, SegDatasetConfig(frames=3, seed=2), progress=lambda f, m: seen.append(f)
    )
    assert seen == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert report.path == tmp_path / "datasets" / "seg" / "default"
    assert len(load_dataset(report.path)) == 3 and sum(report.counts.values()) == 3
    assert sorted(p.name for p in report.path.parent.iterdir()) == ["default"]  # no .part left
    with pytest.raises(Conflict, match="already holds a dataset"):
        build_seg_dataset(tmp_path, SegDatasetConfig(frames=2))


def test_a_cancelled_seg_dataset_leaves_the_old_one(tmp_path: Path) -> None:
    from learner.seg.data import load_dataset
    from server.pipelines.progress import CancelToken
    from server.pipelines.seg_dataset import build_seg_dataset

    first = build_seg_dataset(tmp_path, SegDatasetConfig(frames=2, seed=1)).path
    token = CancelToken()

    def stop_after_one(fraction: float, message: str) -> None:
        token.cancel()

    with pytest.raises(Cancelled):
        build_seg_dataset(
            tmp_path,
            SegDatasetConfig(frames=4, overwrite=True),
            progress=stop_after_one,
            cancel=token,
        )
    assert len(load_dataset(first)) == 2  # the previous dataset, untouched
    assert sorted(p.name for p in first.parent.iterdir()) == ["default"]
    replaced = build_seg_dataset(tmp_path, SegDatasetConfig(frames=3, overwrite=True)).path
    assert len(load_dataset(replaced)) == 3


@pytest.mark.slow
def test_evaluate_seg_reports_each_epoch_and_stops_when_cancelled(tmp_path: Path) -> None:
    from server.pipelines.evaluate_seg import evaluate_segmentation
    from server.pipelines.progress import CancelToken
    from server.pipelines.seg_dataset import build_seg_dataset

    build_seg_dataset(tmp_path, SegDatasetConfig(frames=8, seed=3))
    token = CancelToken()
    seen: list[tuple[float, str]] = []

    def progress(fraction: float, message: str) -> None:
        seen.append((fraction, message))
        token.cancel()  # Cancel pressed during the first epoch

    config = EvaluateSegConfig(folds=2, archs=("unet",), epochs=3, unet_base=4, threads=1)
    with pytest.raises(Cancelled):
        evaluate_segmentation(tmp_path, config, progress=progress, cancel=token)
    assert len(seen) == 1 and seen[0][0] == pytest.approx(1 / 3 / 2)
    assert seen[0][1].startswith("fold 1/2 unet: epoch 1, val Dice ")
    assert not (tmp_path / "reports").exists()  # no half-written report
