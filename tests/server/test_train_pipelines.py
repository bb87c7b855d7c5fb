"""The training and bootstrap pipelines as functions: configs checked once, progress, cancel, and
no half-written model after a cancelled run."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import pytest

from server.cli import main
from server.dataroot import DataRoot
from server.errors import BadArgument, Cancelled, Conflict
from server.pipelines import bootstrap as bootstrap_pipeline
from server.pipelines.bootstrap import BootstrapConfig, bootstrap
from server.pipelines.progress import CancelToken
from server.pipelines.train_enbip import TrainEnbipConfig
from server.pipelines.train_seg import TrainSegConfig, train_seg

TINY = {"arch": "unet", "unet_base": 4, "threads": 1, "batch_size": 8}


pytestmark = pytest.mark.usefixtures("torch_threads")  # tests/conftest.py


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> DataRoot:
    path = tmp_path_factory.mktemp("rec")
    assert main(["seg-dataset", "--data", str(path), "--frames", "24", "--quiet"]) == 0
    return DataRoot(path)


def _leftovers(root: DataRoot) -> list[str]:
    """Everything under models/ (hidden files included)."""
    return sorted(p.name for p in root.models.iterdir()) if root.models.is_dir() else []


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"epochs": 0}, "epochs must be at least 1, got 0"),
        ({"batch_size": 0}, "batch size must be at least 1"),
        ({"patience": 0}, "patience must be at least 1"),
        ({"threads": 0}, "threads must be at least 1"),
        ({"unet_base": 0}, "UNet base channels must be at least 1"),
        ({"frames": 3}, "frames must be at least 4, got 3"),
        ({"lr": 0.0}, r"learning rate must lie in \(0, 1\)"),
        ({"lr": math.nan}, r"learning rate must lie in \(0, 1\)"),
        ({"arch": "vit"}, "unknown network 'vit': choose uvmunet or unet"),
        ({"name": "../models-elsewhere"}, "plain folder name"),
        ({"name": ".hidden"}, "plain folder name"),
        ({"dataset": ""}, "name the segmentation dataset"),
    ],
)
def test_seg_config_rejects_bad_values_in_plain_words(options: dict[str, Any], message: str):
    with pytest.raises(BadArgument, match=message):
        TrainSegConfig(**options)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"n_basis": 1}, "basis functions must be a whole number from 2 to 60.*got 1"),
        ({"n_basis": 61}, "from 2 to 60"),
        ({"n_basis": 2.5}, "whole number"),
        ({"sessions": ()}, "at least one session id"),
        ({"sessions": "best"}, "good, all or a list of session ids"),
    ],
)
def test_enbip_config_rejects_bad_values_in_plain_words(options: dict[str, Any], message: str):
    with pytest.raises(BadArgument, match=message) as err:
        TrainEnbipConfig(**options)
    assert "--" not in str(err.value)  # a browser user reads it too


def test_enbip_config_normalises_its_choices():
    assert TrainEnbipConfig(seg_model="recorded").seg_model is None
    config = TrainEnbipConfig(sessions=[" a ", "b", ""])  # type: ignore[arg-type]
    assert config.sessions == ("a", "b") and config.include_bad
    assert not TrainEnbipConfig().include_bad and TrainEnbipConfig(n_basis=2).n_basis == 2


def test_train_seg_cancelled_after_the_first_epoch_leaves_no_model(root: DataRoot):
    token = CancelToken()
    seen: list[tuple[float, str]] = []
    before = _leftovers(root)

    def progress(fraction: float, message: str) -> None:
        seen.append((fraction, message))
        if "val Dice" in message:
            token.cancel()

    with pytest.raises(Cancelled, match="cancelled"):
        train_seg(root, TrainSegConfig(epochs=5, **TINY), progress=progress, cancel=token)
    epoch_ends = [m for _, m in seen if "val Dice" in m]
    assert len(epoch_ends) == 1 and epoch_ends[0].startswith("epoch 1/5: val Dice 0.")
    batches = [m for _, m in seen if ": batch " in m]
    assert batches and re.fullmatch(r"epoch 1/5: batch (\d+)/\1", batches[-1])
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and 0.0 <= fractions[0] < fractions[-1] < 0.5
    assert _leftovers(root) == before  # no model, no half-written folder, no resume state


def test_train_seg_writes_the_model_aside_then_renames_it(root: DataRoot):
    out = train_seg(root, TrainSegConfig(epochs=1, name="seg-unet-aside", **TINY))
    assert Path(out["model"]) == root.models / "seg-unet-aside"
    assert out["epochs_run"] == 1 and 0.0 <= out["val_dice"] <= 1.0
    assert _leftovers(root) == ["seg-unet-aside"]
    assert json.loads((root.models / "seg-unet-aside" / "model.json").read_text())["arch"] == "unet"
    with pytest.raises(Conflict, match="a model named seg-unet-aside exists"):
        train_seg(root, TrainSegConfig(epochs=1, name="seg-unet-aside", **TINY))


def test_bootstrap_skips_every_part_that_is_there(tmp_path: Path, monkeypatch, capsys):
    root = DataRoot(tmp_path)
    (root.models / "seg-uvmunet-1").mkdir(parents=True)
    (root.models / "seg-uvmunet-1" / "model.json").write_text("{}")
    (root.models / "enbip-1").mkdir()
    (root.models / "enbip-1" / "model.npz").write_bytes(b"")
    root.calibration.parent.mkdir()
    root.calibration.write_text("{}")
    monkeypatch.setattr(bootstrap_pipeline, "scripted_demo_count", lambda _: 50)
    assert bootstrap_pipeline.missing_parts(root, BootstrapConfig()) == []
    seen: list[tuple[float, str]] = []
    done = bootstrap(root, BootstrapConfig(), progress=lambda f, m: seen.append((f, m)))
    assert list(done) == ["parts", "wall_s"] and done["parts"] == {}
    assert seen == [(1.0, "library complete")]
    # the command: one line per part, then the JSON of what was built
    assert main(["bootstrap", "--data", str(tmp_path), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[:-1] == ["[bootstrap] library complete"]
    assert list(json.loads(lines[-1])) == ["parts", "wall_s"]


def test_bootstrap_lists_what_is_missing_in_build_order(tmp_path: Path, monkeypatch):
    root = DataRoot(tmp_path)
    monkeypatch.setattr(bootstrap_pipeline, "scripted_demo_count", lambda _: 3)
    config = BootstrapConfig(demos=4)
    assert bootstrap_pipeline.missing_parts(root, config) == list(bootstrap_pipeline.PARTS)
    (root.models / "enbip-1").mkdir(parents=True)
    (root.models / "enbip-1" / "model.npz").write_bytes(b"")
    assert bootstrap_pipeline.missing_parts(root, config) == [
        "demos",
        "dataset",
        "seg",
        "calibration",
    ]
    monkeypatch.setattr(bootstrap_pipeline, "scripted_demo_count", lambda _: 4)
    assert bootstrap_pipeline.missing_parts(root, config) == ["dataset", "seg", "calibration"]


def test_bootstrap_config_rejects_counts_below_one():
    with pytest.raises(BadArgument, match="demos must be at least 1, got 0"):
        BootstrapConfig(demos=0)
    with pytest.raises(BadArgument, match="segmentation frames must be at least 1"):
        BootstrapConfig(seg_frames=0)


def test_library_options_name_their_flag(tmp_path: Path, capsys):
    assert main(["bootstrap", "--data", str(tmp_path), "--demos", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "liverscan bootstrap: error: demos must be at least 1, got 0 (option --demos)"
    assert main(["serve", "--data", str(tmp_path), "--bootstrap-seg-frames", "0"]) == 2
    assert capsys.readouterr().err.strip().endswith("(option --bootstrap-seg-frames)")
