"""Training of a liver segmentation network on simulated frames (Sec. 2.1, 3.2).

`train_seg(root, TrainSegConfig(...))` reads the dataset `<data>/datasets/seg/<dataset>/`
(made by `liverscan seg-dataset`), holds out a seeded validation split for early stopping and
writes `<data>/models/seg-<arch>-<version>/` (`model.pt` + `model.json` with architecture, data,
config and validation metrics). The model is written aside (`.<folder>.part`) and renamed when
complete, so a cancelled or failed run leaves no model behind. With `resume` an interrupted run
continues from its per-epoch state file.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
from torch import nn

from learner.errors import LearnerError
from learner.seg.data import AugmentConfig, SegData, load_dataset
from learner.seg.infer import load_model, save_model
from learner.seg.train import EpochLog, TrainConfig, fit
from server.dataroot import SEG_PREFIX, DataRoot
from server.errors import BadArgument, Cancelled, Conflict, NotFound, Unavailable
from server.pipelines.progress import CancelToken, Progress, check

Arch = Literal["uvmunet", "unet"]
ARCHS: tuple[Arch, ...] = ("uvmunet", "unet")
MIN_FRAMES = 4


class InitMismatch(BadArgument):
    """The model to start from is of another network or options than the one being trained."""


@dataclass(frozen=True)
class TrainSegConfig:
    """Options of one segmentation training run (checked once, on construction).

    Attributes:
        arch: Network: UltraLight VM-UNet (`uvmunet`, the paper's) or the UNet baseline.
        dataset: Dataset name under the data root's datasets/seg/, or a folder.
        frames: Use only the first N frames (None: all).
        epochs: Most epochs.
        batch_size: Frames per step.
        lr: AdamW learning rate (2e-3: twice [16]'s, for a budget of tens of epochs).
        patience: Early stop after this many epochs without a better validation Dice.
        unet_base: UNet channels of the first level (UNet only).
        augment: Train with augmentation.
        seed: Seed of initialisation, split and shuffling.
        threads: torch intra-op threads (a process-wide setting).
        name: Model folder name (None: `seg-<arch>-<UTC timestamp>`).
        init: Start from the weights of this model (an id or a folder) instead of a fresh
            initialisation; it must be of the same network and options.
        resume: Continue an interrupted run with the same options from its state file.

    Raises:
        BadArgument: a value out of range, with what is allowed.
    """

    arch: Arch = "uvmunet"
    dataset: str = "default"
    frames: int | None = None
    epochs: int = 15
    batch_size: int = 8
    lr: float = 2e-3
    patience: int = 4
    unet_base: int = 16
    augment: bool = True
    seed: int = 0
    threads: int = 2
    name: str | None = None
    init: str | None = None
    resume: bool = False

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise BadArgument(f"unknown network {self.arch!r}: choose uvmunet or unet")
        if not self.dataset:
            raise BadArgument("name the segmentation dataset to train on")
        for label, value in (
            ("epochs", self.epochs),
            ("batch size", self.batch_size),
            ("patience", self.patience),
            ("threads", self.threads),
            ("UNet base channels", self.unet_base),
        ):
            if int(value) != value or value < 1:
                raise BadArgument(f"{label} must be at least 1, got {value}")
        if self.frames is not None and self.frames < MIN_FRAMES:
            raise BadArgument(f"frames must be at least {MIN_FRAMES}, got {self.frames}")
        if not (np.isfinite(self.lr) and 0.0 < self.lr < 1.0):
            raise BadArgument(f"the learning rate must lie in (0, 1), got {self.lr}")
        if self.name is not None and (
            not self.name
            or self.name.startswith(".")
            or self.name.endswith(".part")
            or any(c in self.name for c in "/\\")
        ):
            raise BadArgument(
                f"model name {self.name!r} must be a plain folder name (no slash, not hidden)"
            )

    @property
    def options(self) -> dict[str, Any]:
        """The architecture options stored with the model."""
        return {"base": self.unet_base} if self.arch == "unet" else {}

    def fit_config(self) -> TrainConfig:
        """The learner's training options."""
        return TrainConfig(
            arch=self.arch,
            options=self.options,
            epochs=self.epochs,
            batch_size=self.batch_size,
            lr=self.lr,
            patience=self.patience,
            seed=self.seed,
            augment=AugmentConfig() if self.augment else None,
            threads=self.threads,
            init=None if self.init is None else Path(self.init).name,
        )


def dataset_folder(root: DataRoot, dataset: str) -> Path:
    """The folder of segmentation dataset `dataset` (a name or a folder).

    Raises:
        Unavailable: no dataset there.
    """
    folder = root.seg_dataset(dataset)
    if not folder.is_dir():
        raise Unavailable(
            f"no segmentation dataset at {folder}: make one with `liverscan seg-dataset` "
            "(or `liverscan bootstrap`)"
        )
    return folder


def dataset_frames(root: DataRoot, dataset: str, *, frames: int | None = None) -> SegData:
    """The frames of a dataset (the first `frames` of them if given).

    Raises:
        Unavailable: no dataset.  BadArgument: an unreadable dataset or too few frames.
    """
    try:
        data = load_dataset(dataset_folder(root, dataset))
    except LearnerError as exc:
        raise BadArgument(str(exc)) from exc
    if frames is not None:
        if frames < MIN_FRAMES:
            raise BadArgument(f"frames must be at least {MIN_FRAMES}, got {frames}")
        data = data.subset(np.arange(min(frames, len(data))))
    return data


def load_named_model(
    data_root: Path | DataRoot, ident: str, option: str
) -> tuple[Path, nn.Module, dict[str, Any]]:
    """`(folder, network, metadata)` of a model named by its id, its folder or `latest`.

    Raises:
        BadArgument: missing, corrupt or mismatched checkpoint (message starts with `option`).
    """
    root = data_root if isinstance(data_root, DataRoot) else DataRoot(data_root)
    try:
        path = root.seg_model(ident)
        model, meta = load_model(path)
    except (NotFound, LearnerError) as exc:
        raise BadArgument(f"{option}: {exc}") from exc
    return path, model, meta


def _init_state(root: DataRoot, config: TrainSegConfig) -> dict[str, Any] | None:
    """The weights of `config.init`, checked against the network being trained."""
    if config.init is None:
        return None
    path, model, meta = load_named_model(root, config.init, "the model to start from")
    if meta.get("arch") != config.arch or dict(meta.get("options") or {}) != config.options:
        raise InitMismatch(
            f"{path.name} is {meta.get('arch')} {meta.get('options') or {}}, not "
            f"{config.arch} {config.options}: start from a model of the same network and options"
        )
    return dict(model.state_dict())


def _reporter(
    config: TrainSegConfig,
    progress: Progress | None,
    cancel: CancelToken | None,
    on_epoch: Callable[[EpochLog], None] | None,
) -> tuple[Callable[[int, int, int], None], Callable[[EpochLog], None]]:
    """The learner's per-batch and per-epoch hooks: progress in [0.02, 0.98], cancel checks."""

    def fraction(epochs_done: float) -> float:
        return 0.02 + 0.96 * epochs_done / config.epochs

    def on_batch(epoch: int, batch: int, n_batches: int) -> None:
        check(cancel)
        if progress is not None:
            progress(
                fraction(epoch + (batch + 1) / n_batches),
                f"epoch {epoch + 1}/{config.epochs}: batch {batch + 1}/{n_batches}",
            )

    def epoch_done(log: EpochLog) -> None:
        if on_epoch is not None:
            on_epoch(log)
        if progress is not None:
            progress(
                fraction(log.epoch + 1),
                f"epoch {log.epoch + 1}/{config.epochs}: val Dice {log.val_dice:.3f} "
                f"(loss {log.train_loss:.4f}, {log.seconds:.1f} s)",
            )
        check(cancel)

    return on_batch, epoch_done


def train_seg(
    root: DataRoot,
    config: TrainSegConfig,
    *,
    progress: Progress | None = None,
    cancel: CancelToken | None = None,
    on_epoch: Callable[[EpochLog], None] | None = None,
) -> dict[str, Any]:
    """Train and store a segmentation network; returns what was stored.

    Progress is reported after every batch ("epoch 3/20: batch 4/12") and every epoch
    ("epoch 3/20: val Dice 0.912 ..."); cancellation is checked after every batch.
    `on_epoch` receives each epoch's full log (losses, Dice, seconds).

    Returns:
        `model` (folder), `arch`, `minutes`, `epochs_run` and `val_<metric>` for Table 2's metrics.

    Raises:
        Unavailable: no dataset.  BadArgument: an unusable dataset or starting model.
        Conflict: a model of that name exists.  Cancelled: `cancel` was set.
    """
    root = root if isinstance(root, DataRoot) else DataRoot(root)
    report = progress or (lambda fraction, message: None)
    report(0.0, f"loading dataset {config.dataset}")
    check(cancel)
    data = dataset_frames(root, config.dataset, frames=config.frames)
    dataset = dataset_folder(root, config.dataset)
    if config.name is not None and (root.models / config.name).exists():
        raise Conflict(f"a model named {config.name} exists: choose another name or delete it")
    init_state = _init_state(root, config)
    order = np.random.default_rng([config.seed, 7]).permutation(len(data))
    n_val = max(1, len(data) // 10)
    val, train = data.subset(np.sort(order[:n_val])), data.subset(np.sort(order[n_val:]))
    root.models.mkdir(parents=True, exist_ok=True)
    state = root.models / f".partial-seg-{config.arch}-seed{config.seed}.pt"
    if state.exists() and not config.resume:
        state.unlink()
    report(0.02, f"training {config.arch} on {len(train)} frames, validating on {len(val)}")
    on_batch, epoch_done = _reporter(config, progress, cancel, on_epoch)
    fit_config = config.fit_config()
    t0 = time.perf_counter()
    try:
        result = fit(
            train,
            val,
            config=fit_config,
            progress=epoch_done,
            on_batch=on_batch,
            state_path=state,
            init_state=init_state,
        )
    except Cancelled:
        state.unlink(missing_ok=True)  # the user stopped it: nothing to resume
        raise
    except LearnerError as exc:
        raise BadArgument(str(exc)) from exc
    check(cancel)
    minutes = (time.perf_counter() - t0) / 60.0
    version = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    folder = (
        root.models / config.name
        if config.name is not None
        else root.new_model_dir(f"{SEG_PREFIX}{config.arch}-")
    )
    meta = {
        "version": version,
        "dataset": {
            "path": str(dataset),
            "frames": len(data),
            "train": len(train),
            "val": len(val),
            "meta": {k: v for k, v in data.meta.items() if k != "shards"},
        },
        "train": {
            **fit_config.as_dict(),
            "minutes": minutes,
            "best_epoch": result.best_epoch,
            "epochs_run": len(result.history),
            "stopped_early": result.stopped_early,
        },
        "val_metrics": result.val_metrics.as_dict(),
    }
    report(0.99, f"saving {folder.name}")
    _save_aside(
        folder,
        lambda part: save_model(
            result.model, part, arch=config.arch, options=config.options, extra=meta
        ),
    )
    state.unlink(missing_ok=True)
    report(1.0, f"trained {folder.name}: val Dice {result.val_metrics.dice:.3f}")
    return {
        "model": str(folder),
        "arch": config.arch,
        "minutes": round(minutes, 2),
        "epochs_run": len(result.history),
        **{f"val_{k}": v for k, v in result.val_metrics.as_dict().items()},
    }


def aside(folder: Path) -> Path:
    """Where a model is written before it is renamed to `folder`: `.<name>.part` beside it,
    hidden, so that no listing of models (`seg-*`, `enbip-*`) sees it half-written."""
    return folder.with_name(f".{folder.name}.part")


def _save_aside(folder: Path, write: Callable[[Path], Any]) -> None:
    """`write(part)` into `aside(folder)`, then rename it to `folder`; no leftovers on failure.

    Raises:
        Conflict: `folder` appeared meanwhile.
    """
    part = aside(folder)
    shutil.rmtree(part, ignore_errors=True)
    try:
        write(part)
        if folder.exists():
            raise Conflict(f"a model named {folder.name} exists: choose another name or delete it")
        part.rename(folder)
    finally:
        shutil.rmtree(part, ignore_errors=True)
