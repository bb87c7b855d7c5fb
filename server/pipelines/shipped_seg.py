"""The pretrained segmentation network shipped with the package, and its installation.

`server/assets/seg-uvmunet/` holds an UltraLight VM-UNet trained by `liverscan train seg` on
simulated frames: `model.pt` + `model.json` (the usual model folder, `learner.seg.infer`),
`model.sha256` (the checksum of `model.pt`, `sha256sum` format) and `MODEL_CARD.md` (the exact
commands, data seeds, training time and its metrics on an independent simulated set). The
bootstrap installs it into `<data>/models/` instead of training a network on the user's
machine; `verify_shipped` checks the file against its checksum and its architecture before, so a
damaged or missing file is a clear `ShippedModelError` and the bootstrap trains instead.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

from learner.errors import LearnerError
from learner.seg.infer import MODEL_JSON, MODEL_PT, load_model, param_count
from server.dataroot import DataRoot
from server.errors import Unavailable

ASSET = Path(__file__).resolve().parent.parent / "assets" / "seg-uvmunet"
CHECKSUM = "model.sha256"
CARD = "MODEL_CARD.md"
SHIPPED_NAME = "seg-uvmunet-shipped"
SHIPPED_ARCH = "uvmunet"


class ShippedModelError(Unavailable):
    """The shipped network is missing, damaged or not the architecture it claims to be."""


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            digest.update(block)
    return digest.hexdigest()


def expected_sha256(folder: Path) -> str:
    """The checksum `model.sha256` records for `model.pt`.

    Raises:
        ShippedModelError: no checksum file, or one that does not name model.pt.
    """
    path = folder / CHECKSUM
    try:
        fields = path.read_text().split()
    except OSError as exc:
        raise ShippedModelError(f"{path}: the checksum file cannot be read ({exc})") from None
    if len(fields) != 2 or fields[1].lstrip("*") != MODEL_PT or len(fields[0]) != 64:
        raise ShippedModelError(f"{path}: expected one line '<sha256>  {MODEL_PT}'")
    return fields[0].lower()


def verify_shipped(folder: Path | None = None) -> dict[str, Any]:
    """Check a shipped model folder: its files, the checksum of its weights, its architecture.

    Returns:
        The model's metadata (model.json) with `sha256` added.

    Raises:
        ShippedModelError: what is wrong, and that a network will be trained instead.
    """
    folder = Path(folder) if folder is not None else ASSET
    fallback = "the library will train a segmentation network instead"
    for name in (MODEL_PT, MODEL_JSON, CHECKSUM):
        if not (folder / name).is_file():
            raise ShippedModelError(
                f"the shipped network is incomplete: no {folder / name}; {fallback}"
            )
    want = expected_sha256(folder)
    have = sha256_of(folder / MODEL_PT)
    if have != want:
        raise ShippedModelError(
            f"the shipped network {folder / MODEL_PT} is damaged (sha256 {have[:12]}…, "
            f"expected {want[:12]}…); {fallback}"
        )
    try:
        model, meta = load_model(folder)
    except LearnerError as exc:
        raise ShippedModelError(f"the shipped network does not load: {exc}; {fallback}") from None
    if meta.get("arch") != SHIPPED_ARCH or meta.get("params") != param_count(model):
        raise ShippedModelError(
            f"{folder}: the shipped network is {meta.get('arch')} with {param_count(model)} "
            f"parameters, not {SHIPPED_ARCH} with {meta.get('params')}; {fallback}"
        )
    return {**meta, "sha256": have}


def install_shipped(
    root: DataRoot, *, source: Path | None = None, name: str = SHIPPED_NAME
) -> Path:
    """Copy the verified shipped network into `<data>/models/<name>/` (aside, then renamed).

    Returns:
        The installed model folder.

    Raises:
        ShippedModelError: the shipped files failed `verify_shipped`.
    """
    source = source if source is not None else ASSET
    meta = verify_shipped(source)
    dest = root.models / name
    part = root.models / f".{name}.part"
    shutil.rmtree(part, ignore_errors=True)
    part.mkdir(parents=True)
    for file in (MODEL_PT, CHECKSUM, CARD):
        if (source / file).is_file():
            shutil.copyfile(source / file, part / file)
    meta = {**meta, "shipped": True, "source": "package data (server/assets/seg-uvmunet)"}
    (part / MODEL_JSON).write_text(json.dumps(meta, indent=2))
    if sha256_of(part / MODEL_PT) != meta["sha256"]:
        shutil.rmtree(part, ignore_errors=True)
        raise ShippedModelError(f"copying the shipped network to {dest} damaged it: disk full?")
    if dest.exists():
        shutil.rmtree(dest)
    part.rename(dest)
    return dest


def record_local_check(folder: Path, check: dict[str, Any]) -> None:
    """Add the network's figures on the user's own frames to its model.json."""
    path = folder / MODEL_JSON
    meta = json.loads(path.read_text())
    meta.update(check)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    tmp.replace(path)


# The reproducibility check of the card: the recipe's first epochs on a small seeded dataset.
CHECK_FRAMES = 32
CHECK_SEED = 0
CHECK_EPOCHS = 3


def recipe_losses(train: dict[str, Any], data: Any, *, epochs: int = CHECK_EPOCHS) -> list[float]:
    """Mean training loss per epoch of the card's recipe (`model.json["train"]`: network,
    learning rate, batch size, weight decay, seed, augmentation) from a fresh initialisation on
    `data` (a `SegData`; its first eighth validates), `epochs` epochs on one thread."""
    import numpy as np

    from learner.seg.data import AugmentConfig
    from learner.seg.train import TrainConfig, fit

    augment = train.get("augment")
    config = TrainConfig(
        arch=str(train["arch"]),  # type: ignore[arg-type]
        options=dict(train.get("options") or {}),
        epochs=epochs,
        batch_size=int(train["batch_size"]),
        lr=float(train["lr"]),
        weight_decay=float(train["weight_decay"]),
        patience=epochs,
        seed=int(train["seed"]),
        augment=AugmentConfig(**augment) if isinstance(augment, dict) else None,
        threads=1,
    )
    n_val = max(1, len(data) // 8)
    val, fit_on = data.subset(np.arange(n_val)), data.subset(np.arange(n_val, len(data)))
    result = fit(fit_on, val, config=config)
    return [round(float(e.train_loss), 5) for e in result.history]


def pack_shipped(
    model_folder: Path,
    check_data: Any,
    *,
    dest: Path = ASSET,
    recipe: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a trained model folder as the shipped network: weights, model.json with the
    recipe check's losses (`recipe_check`), and the checksum. The model card is written by hand
    (the figures it quotes come from `liverscan evaluate seg`).

    Args:
        model_folder: A `liverscan train seg` model folder.
        check_data: The `SegData` of `liverscan seg-dataset --frames 32 --seed 0` (the
            command goes into `recipe_check["dataset"]`; the shipped network's says
            `--no-receiver-noise`, since its data were made before the simulator had it).
        dest: The asset folder.
        recipe: The training options the check uses (default: the model's own, `train`; for a
            fine-tuned model, those of its first, from-scratch stage).
    """
    _, meta = load_model(model_folder)
    recipe = dict(recipe if recipe is not None else meta["train"])
    losses = recipe_losses(recipe, check_data)
    meta["recipe_check"] = {
        "dataset": f"liverscan seg-dataset --frames {CHECK_FRAMES} --seed {CHECK_SEED}",
        "epochs": CHECK_EPOCHS,
        "train": recipe,
        "train_loss": losses,
    }
    meta["name"] = SHIPPED_NAME
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(model_folder) / MODEL_PT, dest / MODEL_PT)
    (dest / MODEL_JSON).write_text(json.dumps(meta, indent=2) + "\n")
    (dest / CHECKSUM).write_text(f"{sha256_of(dest / MODEL_PT)}  {MODEL_PT}\n")
    return meta
