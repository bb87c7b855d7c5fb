"""`liverscan seg-dataset`, `train seg`, `evaluate seg`, `bench seg` end to end on tiny data."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from learner.seg.data import load_dataset
from learner.seg.infer import Segmenter, build_model, latest_model, load_model
from learner.seg.train import evaluate, split_indices
from server.cli import main

METRICS = ("miou", "dice", "acc", "spe", "sen")


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    assert (
        main(["seg-dataset", "--data", str(root), "--frames", "24", "--seed", "1", "--quiet"]) == 0
    )
    return root


def test_seg_dataset_writes_simulated_frames(data_root):
    data = load_dataset(data_root / "datasets" / "seg" / "default")
    assert len(data) == 24 and data.images.shape[1:] == (256, 256)
    assert data.images.dtype == np.uint8 and data.masks.dtype == bool
    assert data.meta["source"] == "sim.ultrasound"
    assert set(data.extra) >= {"kind", "placement", "coupled", "has_liver", "group"}
    assert data.extra["has_liver"].any()
    # ground truth agrees with the flag the simulator set
    assert np.array_equal(data.masks.any(axis=(1, 2)), data.extra["has_liver"])


def test_seg_dataset_without_receiver_noise_leaves_uncoupled_frames_black(tmp_path):
    argv = ["seg-dataset", "--frames", "24", "--seed", "1", "--quiet"]
    assert main([*argv, "--data", str(tmp_path / "quiet"), "--no-receiver-noise"]) == 0
    assert main([*argv, "--data", str(tmp_path / "noisy")]) == 0
    quiet = load_dataset(tmp_path / "quiet" / "datasets" / "seg" / "default")
    noisy = load_dataset(tmp_path / "noisy" / "datasets" / "seg" / "default")
    assert quiet.meta["receiver_noise"] is False and noisy.meta["receiver_noise"] is True
    uncoupled = quiet.extra["coupled"] == 0
    assert uncoupled.any() and (~uncoupled).any()
    assert not quiet.images[uncoupled].any()  # black without the noise...
    assert all(im.any() for im in noisy.images[uncoupled])  # ...its faint speckle with it
    # the same poses and masks either way; coupled frames differ by a fraction of a grey level
    assert np.array_equal(quiet.masks, noisy.masks)
    diff = np.abs(quiet.images.astype(int) - noisy.images.astype(int))[~uncoupled]
    assert 0 < diff.mean() < 1.0


def test_seg_dataset_refuses_to_overwrite(data_root, capsys):
    assert main(["seg-dataset", "--data", str(data_root), "--frames", "2", "--quiet"]) == 2
    assert "already holds a dataset" in capsys.readouterr().err


@pytest.mark.slow
def test_train_then_segment_with_the_model(data_root, capsys):
    assert (
        main(
            [
                "train",
                "seg",
                "--data",
                str(data_root),
                "--arch",
                "unet",
                "--unet-base",
                "4",
                "--epochs",
                "1",
                "--json",
                "--name",
                "seg-unet-test",
            ]
        )
        == 0
    )
    out = _json(capsys)
    assert out["arch"] == "unet" and 0.0 <= out["val_dice"] <= 1.0
    folder = latest_model(data_root / "models", arch="unet")
    assert folder.name == "seg-unet-test"
    meta = json.loads((folder / "model.json").read_text())
    assert meta["dataset"]["frames"] == 24 and meta["train"]["epochs"] == 1
    frame = load_dataset(data_root / "datasets" / "seg" / "default").images[0]
    assert Segmenter.load(folder, threads=2).predict(frame).shape == (256, 256)


@pytest.mark.slow
def test_train_seg_init_starts_from_the_given_model(data_root, capsys):
    def train(*extra: str) -> int:
        base = ["train", "seg", "--data", str(data_root), "--arch", "unet", "--unet-base", "4"]
        return main([*base, "--epochs", "1", "--json", *extra])

    assert train("--name", "seg-unet-first") == 0
    capsys.readouterr()
    # a learning rate of 1e-9: the fine-tuned weights are the first model's, not a fresh init
    assert (
        train("--init", "seg-unet-first", "--lr", "1e-9", "--seed", "5", "--name", "seg-unet-ft")
        == 0
    )
    first, _ = load_model(data_root / "models" / "seg-unet-first")
    tuned, meta = load_model(data_root / "models" / "seg-unet-ft")
    fresh = build_model("unet", seed=5, options={"base": 4})
    a, b, c = first.state_dict(), tuned.state_dict(), fresh.state_dict()
    weights = [k for k, v in a.items() if v.is_floating_point() and v.numel() > 16]
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in weights)
    assert not all(torch.allclose(c[k], b[k], atol=1e-3) for k in weights)
    assert meta["train"]["init"] == "seg-unet-first"
    capsys.readouterr()
    # the wrong architecture or a missing model: a message saying what to do, exit 2
    assert main(["train", "seg", "--data", str(data_root), "--init", "seg-unet-first"]) == 2
    assert "pick --arch" in capsys.readouterr().err
    assert train("--init", "seg-none") == 2
    assert "no segmentation model" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_seg_json_keys(data_root, capsys):
    assert (
        main(
            ["bench", "seg", "--data", str(data_root), "--runs", "3", "--unet-base", "4", "--json"]
        )
        == 0
    )
    out = _json(capsys)
    assert set(out) == {"uvmunet", "unet"}
    for arch in out:
        assert {"latency_ms_median", "latency_ms_p95", "params"} <= set(out[arch])
        assert out[arch]["latency_ms_p95"] >= out[arch]["latency_ms_median"] > 0
    assert 45_000 <= out["uvmunet"]["params"] <= 55_000


@pytest.mark.slow
def test_evaluate_seg_writes_table_and_figure(data_root, capsys):
    assert (
        main(
            [
                "evaluate",
                "seg",
                "--data",
                str(data_root),
                "--folds",
                "2",
                "--frames",
                "12",
                "--epochs",
                "1",
                "--unet-base",
                "4",
                "--latency-runs",
                "3",
                "--json",
            ]
        )
        == 0
    )
    out = _json(capsys)
    for arch in ("uvmunet", "unet"):
        for m in METRICS:
            assert set(out[arch][m]) == {"mean", "std"}
            assert 0.0 <= out[arch][m]["mean"] <= 1.0
        assert out[arch]["latency_ms_median"] > 0
    report = data_root / "reports"
    folder = next(report.glob("seg-table2-*"))
    assert {"table2.md", "table2.json", "fig5.png"} <= {p.name for p in folder.iterdir()}
    assert "| uvmunet |" in (folder / "table2.md").read_text()


@pytest.mark.slow
def test_evaluate_seg_models_tests_trained_models_without_training(data_root, capsys):
    base = ["--data", str(data_root), "--epochs", "1", "--json"]
    assert (
        main(["train", "seg", *base, "--arch", "unet", "--unet-base", "4", "--name", "seg-unet-ev"])
        == 0
    )
    capsys.readouterr()
    models = sorted(p.name for p in (data_root / "models").iterdir())
    args = ["evaluate", "seg", "--data", str(data_root), "--folds", "3", "--latency-runs", "3"]
    assert main([*args, "--models", "seg-unet-ev", "--json"]) == 0
    out = _json(capsys)
    assert set(out) >= {"unet", "report"} and "uvmunet" not in out
    assert sorted(p.name for p in (data_root / "models").iterdir()) == models  # nothing trained
    table = json.loads((Path(out["report"]) / "table2.json").read_text())
    assert table["meta"]["models"] == ["seg-unet-ev"]
    # each fold's figures are the model's metrics on that fold's frames, through `evaluate`
    model, _ = load_model(data_root / "models" / "seg-unet-ev")
    data = load_dataset(data_root / "datasets" / "seg" / "default")
    for idx, fold in zip(
        split_indices(len(data), folds=3, seed=0), table["unet"]["folds"], strict=True
    ):
        assert fold["dice"] == pytest.approx(evaluate(model, data.subset(idx)).dice, abs=1e-9)
    dice = [f["dice"] for f in table["unet"]["folds"]]
    assert out["unet"]["dice"]["mean"] == pytest.approx(np.mean(dice))
    assert "not retrained" in (Path(out["report"]) / "table2.md").read_text()
    assert (Path(out["report"]) / "fig5.png").is_file()
    assert main([*args, "--models", "seg-unet-ev,seg-unet-ev"]) == 2
    assert "one per network" in capsys.readouterr().err
    assert main([*args, "--models", "seg-missing"]) == 2
    assert "no segmentation model" in capsys.readouterr().err


USER_ERRORS = [
    (["train", "seg"], "liverscan seg-dataset"),
    (["seg-dataset", "--frames", "0"], "--frames"),
    (["evaluate", "seg", "--archs", "vit"], "unknown network"),
    (["bench", "seg", "--runs", "0"], "--runs"),
    (["train", "seg", "--epochs", "0"], "epochs must be at least 1, got 0"),
    (["train", "seg", "--batch-size", "0"], "batch size must be at least 1"),
    (["train", "seg", "--frames", "2"], "frames must be at least 4"),
    (["train", "seg", "--lr", "0"], r"learning rate must lie in \(0, 1\)"),
    (["train", "seg", "--name", "../elsewhere"], "plain folder name"),
    (["train", "enbip", "--n-basis", "1"], "basis functions must be a whole number from 2 to 60"),
    (["train", "enbip", "--n-basis", "61"], "from 2 to 60"),
    (["train", "enbip", "--sessions", ","], "--sessions: give good, all"),
    (["train", "enbip", "--sessions", "nope"], "no session .nope."),
]


@pytest.mark.parametrize(
    ("argv", "message"), USER_ERRORS, ids=[" ".join(a) for a, _ in USER_ERRORS]
)
def test_user_errors_exit_2_with_a_message(tmp_path, capsys, argv, message):
    assert main([*argv, "--data", str(tmp_path)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"liverscan {argv[0]}: error: ")
    assert re.search(message, line)


@pytest.mark.parametrize(
    "argv", [["train", "enbip", "--n-basis", "1"], ["train", "seg", "--epochs", "0"]]
)
def test_bad_options_end_without_a_traceback(tmp_path, argv):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", *argv, "--data", str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and done.stdout == ""
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and errors[0].startswith("liverscan train: error: ")
