"""The shipped segmentation network: its checksum and architecture are checked on loading, a
damaged or missing file is a clear error and the bootstrap trains a network instead, and its
recipe reproduces the training losses its model card quotes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from server.cli import main
from server.dataroot import DataRoot
from server.pipelines import shipped_seg
from server.pipelines.bootstrap import BootstrapConfig, build_part
from server.pipelines.shipped_seg import (
    ASSET,
    CARD,
    CHECKSUM,
    ShippedModelError,
    install_shipped,
    recipe_losses,
    sha256_of,
    verify_shipped,
)
from server.pipelines.train_seg import dataset_frames

pytestmark = pytest.mark.usefixtures("torch_threads")  # tests/conftest.py


@pytest.fixture(scope="module")
def check_root(tmp_path_factory: pytest.TempPathFactory) -> DataRoot:
    """The card's check dataset, made by the command its model.json names."""
    path = tmp_path_factory.mktemp("check")
    command = json.loads((ASSET / "model.json").read_text())["recipe_check"]["dataset"]
    args = command.split()[1:]  # without "liverscan"
    assert args[0] == "seg-dataset"
    assert main([*args, "--data", str(path), "--quiet"]) == 0
    return DataRoot(path)


@pytest.fixture
def copy(tmp_path: Path) -> Path:
    """A copy of the shipped network to damage."""
    dest = tmp_path / "asset"
    shutil.copytree(ASSET, dest)
    return dest


def test_the_shipped_network_is_an_ultralight_vm_unet_with_its_checksum_and_card():
    meta = verify_shipped()
    assert meta["arch"] == "uvmunet" and 40_000 < meta["params"] < 60_000
    assert meta["sha256"] == (ASSET / CHECKSUM).read_text().split()[0]
    size_kb = (ASSET / "model.pt").stat().st_size / 1024
    assert 100 < size_kb < 400  # package data of about 200 KB
    card = (ASSET / CARD).read_text()
    for needed in ("liverscan seg-dataset", "liverscan train seg", "liverscan evaluate seg"):
        assert needed in card
    assert meta["sha256"] in card  # the card names the weights it describes


def test_a_damaged_file_is_refused_with_a_clear_message(copy: Path):
    data = bytearray((copy / "model.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / "model.pt").write_bytes(bytes(data))
    with pytest.raises(ShippedModelError, match=r"is damaged \(sha256 .* expected .*train"):
        verify_shipped(copy)


def test_a_missing_file_or_checksum_is_refused(copy: Path):
    (copy / CHECKSUM).write_text("not a checksum\n")
    with pytest.raises(ShippedModelError, match=r"expected one line '<sha256>  model\.pt'"):
        verify_shipped(copy)
    (copy / "model.pt").unlink()
    with pytest.raises(
        ShippedModelError, match=r"incomplete: no .*model\.pt; the library will train"
    ):
        verify_shipped(copy)


def test_weights_of_another_architecture_are_refused(copy: Path):
    meta = json.loads((copy / "model.json").read_text())
    (copy / "model.json").write_text(json.dumps({**meta, "arch": "unet", "options": {}}))
    with pytest.raises(ShippedModelError, match=r"does not load: .*do not match architecture"):
        verify_shipped(copy)


def test_install_copies_the_verified_network_into_the_data_root(tmp_path: Path):
    root = DataRoot(tmp_path)
    folder = install_shipped(root)
    assert root.seg_model() == folder and folder.name == "seg-uvmunet-shipped"
    meta = json.loads((folder / "model.json").read_text())
    assert meta["shipped"] is True and meta["sha256"] == sha256_of(folder / "model.pt")
    assert sorted(p.name for p in root.models.iterdir()) == ["seg-uvmunet-shipped"]


def test_the_bootstrap_checks_it_on_the_users_frames(check_root: DataRoot, tmp_path: Path):
    root = DataRoot(tmp_path)
    shutil.copytree(check_root.seg_dataset("default"), root.seg_dataset("default"))
    out = build_part(root, BootstrapConfig(seg_frames=32), "seg")
    assert out["shipped"] is True and out["seg_model"] == "seg-uvmunet-shipped"
    meta = json.loads((root.seg_model() / "model.json").read_text())
    assert meta["local_dice"] == out["local_dice"] >= 0.9 and meta["local_frames"] == 32


def test_a_damaged_shipped_network_falls_back_to_training(
    check_root: DataRoot, copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    (copy / "model.pt").write_bytes(b"torn")
    monkeypatch.setattr(shipped_seg, "ASSET", copy)
    root = DataRoot(tmp_path / "root")
    shutil.copytree(check_root.seg_dataset("default"), root.seg_dataset("default"))
    seen: list[str] = []
    out = build_part(
        root,
        BootstrapConfig(seg_frames=32, seg_epochs=1),
        "seg",
        progress=lambda f, m: seen.append(m),
    )
    assert out["shipped"] is False and out["seg_model"].startswith(
        str(root.models / "seg-uvmunet-")
    )
    assert any("is damaged" in m and "train a segmentation network instead" in m for m in seen)
    assert not (root.models / "seg-uvmunet-shipped").exists()


@pytest.mark.slow
def test_the_cards_recipe_reproduces_its_training_losses(check_root: DataRoot):
    """The shipped weights came from `liverscan train seg` with the recipe the card gives (its
    first, from-scratch stage in `recipe_check["train"]`): its first epochs on the card's small
    seeded dataset give the losses the card quotes, falling."""
    meta = json.loads((ASSET / "model.json").read_text())
    check = meta["recipe_check"]
    # the shipped network was trained on frames without the receiver's noise (before 2026-12-22)
    assert check["dataset"] == "liverscan seg-dataset --frames 32 --seed 0 --no-receiver-noise"
    losses = recipe_losses(
        check["train"], dataset_frames(check_root, "default"), epochs=check["epochs"]
    )
    assert losses == pytest.approx(check["train_loss"], rel=0.02)
    assert losses[-1] < losses[0]
