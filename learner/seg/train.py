"""Training of the segmentation networks: BCE + Dice loss, AdamW, cosine schedule, early stop.

Follows the training recipe of UltraLight VM-UNet [16] (BceDiceLoss, AdamW lr 1e-3, weight
decay 1e-2, cosine annealing), which the paper says it uses (Sec. 3.1), with early stopping on
validation Dice. Every random choice (weight init, shuffling, augmentation) derives from
`TrainConfig.seed` and the epoch number, so a run resumed from its state file, or repeated with
the same seed, gives the same weights.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from learner.errors import LearnerError
from learner.seg.data import AugmentConfig, SegData, augment
from learner.seg.infer import Arch, build_model, channels_last
from learner.seg.metrics import Confusion, SegMetrics, confusion, metrics_from_confusion

GRAD_CLIP = 5.0

__all__ = ["EpochLog", "TrainConfig", "TrainResult", "evaluate", "fit", "predict_masks"]


@dataclass(frozen=True)
class TrainConfig:
    """Options of one training run.

    Attributes:
        arch: Network (`uvmunet` or `unet`).
        options: Architecture options (e.g. `{"base": 16}` for the UNet).
        epochs: Most epochs.
        batch_size: Frames per step.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        patience: Stop after this many epochs without a better validation Dice.
        seed: Seed of initialisation, shuffling and augmentation.
        augment: Augmentation, or None for none.
        threads: torch intra-op threads.
        init: Name of the model whose weights the run starts from (fine-tuning), or None for
            the seeded initialisation; `fit` takes the weights themselves as `init_state`.
    """

    arch: Arch = "uvmunet"
    options: Mapping[str, Any] = field(default_factory=dict)
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-2
    patience: int = 5
    seed: int = 0
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    threads: int = 2
    init: str | None = None

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["options"] = dict(self.options)
        return d


@dataclass(frozen=True)
class EpochLog:
    """One epoch: mean training loss, validation loss and Dice, wall time, skipped steps."""

    epoch: int
    train_loss: float
    val_loss: float
    val_dice: float
    seconds: float
    skipped_steps: int = 0


@dataclass(frozen=True)
class TrainResult:
    """The best network (by validation Dice), its metrics and the epoch history."""

    model: nn.Module
    val_metrics: SegMetrics
    best_epoch: int
    history: tuple[EpochLog, ...]
    stopped_early: bool


def has_echo(images: np.ndarray) -> np.ndarray:
    """(N,) bool: which uint8 frames (N, H, W) show any echo (not all black)."""
    return np.asarray(images.reshape(len(images), -1).max(axis=1) > 0)


def trainable(data: SegData) -> np.ndarray:
    """(N,) bool: the frames `fit` learns from. Those with any echo and, where the dataset
    records it (`extra["coupled"]`, the fraction of coupled beam lines, as `liverscan
    seg-dataset` writes it), at least one coupled line: with the simulator's receiver noise an
    uncoupled frame is not black but faint noise at depth on a black fan, nearly constant,
    and the scan never segments one (it blanks frames taken off the skin)."""
    keep = has_echo(data.images)
    coupled = data.extra.get("coupled")
    if coupled is not None:
        keep &= np.asarray(coupled, dtype=float) > 0
    return keep


def _to_tensor(images: np.ndarray) -> torch.Tensor:
    # channels-last: several times faster for these thin convolutions and max-pools on a CPU
    x = torch.from_numpy(np.ascontiguousarray(images)).to(torch.float32).div_(255.0)[:, None]
    return x.contiguous(memory_format=torch.channels_last)


def bce_dice_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BCE + (1 − soft Dice), as the BceDiceLoss of [16]."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum()
    dice = (2 * inter + 1.0) / (p.sum() + target.sum() + 1.0)
    return bce + (1.0 - dice)


def predict_masks(model: nn.Module, images: np.ndarray, *, batch_size: int = 8) -> np.ndarray:
    """Boolean masks (N, H, W) of uint8 frames (N, H, W) (logit > 0, i.e. p > 0.5)."""
    model.eval()
    out = np.zeros(images.shape, bool)
    live = np.flatnonzero(has_echo(images))  # no echo at all: no liver, as `Segmenter` does
    with torch.inference_mode():
        for s in range(0, len(live), batch_size):
            idx = live[s : s + batch_size]
            out[idx] = (model(_to_tensor(images[idx])) > 0)[:, 0].numpy()
    return out


def evaluate(model: nn.Module, data: SegData, *, batch_size: int = 8) -> SegMetrics:
    """Table 2's metrics of a network on a dataset (one pooled confusion matrix)."""
    total = Confusion(0, 0, 0, 0)
    for s in range(0, len(data), 64):
        pred = predict_masks(model, data.images[s : s + 64], batch_size=batch_size)
        total = total + confusion(pred, data.masks[s : s + 64])
    return metrics_from_confusion(total)


def _val_loss(model: nn.Module, data: SegData, batch_size: int) -> float:
    model.eval()
    losses = []
    with torch.inference_mode():
        for s in range(0, len(data), batch_size):
            x = _to_tensor(data.images[s : s + batch_size])
            y = torch.from_numpy(data.masks[s : s + batch_size]).to(torch.float32)[:, None]
            losses.append(float(bce_dice_loss(model(x), y)) * len(x))
    return sum(losses) / max(1, len(data))


def fit(
    train: SegData,
    val: SegData,
    *,
    config: TrainConfig,
    progress: Callable[[EpochLog], None] | None = None,
    on_batch: Callable[[int, int, int], None] | None = None,
    state_path: Path | None = None,
    init_state: Mapping[str, torch.Tensor] | None = None,
) -> TrainResult:
    """Train a network, keeping the weights of the best validation Dice.

    Args:
        train: Training frames.
        val: Validation frames for early stopping (not trained on).
        config: Options.
        progress: Called after every epoch.
        on_batch: Called after every training step with `(epoch, batch, n_batches)` (0-based
            epoch and batch). An exception it raises ends training and propagates: the way a
            caller stops a run (and reports finer progress than per epoch).
        state_path: If given, the full training state is saved there after every epoch and a
            run finding a state file of the same config resumes from it.
        init_state: Weights to start from instead of the seeded initialisation (a model of
            the same architecture and options, named by `config.init`).

    Raises:
        LearnerError: for empty data, bad sizes or a state file of another config.
    """
    if len(train) == 0 or len(val) == 0:
        raise LearnerError("training needs at least one training and one validation frame")
    if train.images.shape[1] % 32 or train.images.shape[2] % 32:
        raise LearnerError(f"frame size {train.images.shape[1:]} must be a multiple of 32")
    if config.epochs < 1 or config.batch_size < 1:
        raise LearnerError("epochs and batch_size must be >= 1")
    if (init_state is None) != (config.init is None):
        raise LearnerError("config.init names the model init_state holds: give both or neither")
    torch.set_num_threads(config.threads)
    model = build_model(config.arch, seed=config.seed, options=config.options)
    if init_state is not None:
        try:
            model.load_state_dict(init_state, strict=True)
        except RuntimeError as exc:
            raise LearnerError(
                f"the weights of {config.init} do not fit {config.arch} {dict(config.options)}"
            ) from exc
    model = channels_last(model)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs, eta_min=1e-5)
    start, best_dice, best_epoch, bad = 0, -1.0, -1, 0
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    history: list[EpochLog] = []
    if state_path is not None and Path(state_path).is_file():
        saved = torch.load(state_path, map_location="cpu", weights_only=True)
        if saved.get("config") != _identity(config):
            raise LearnerError(
                f"{state_path} belongs to another training config; delete it or "
                "train with the same options"
            )
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        sched.load_state_dict(saved["sched"])
        start, best_dice, best_epoch, bad = (
            int(saved["epoch"]) + 1,
            float(saved["best_dice"]),
            int(saved["best_epoch"]),
            int(saved["bad"]),
        )
        best_state = saved["best_state"]
        history = [EpochLog(**h) for h in saved["history"]]
    # Frames without any echo (probe off the skin) are all-constant inputs: every GroupNorm and
    # LayerNorm then has zero variance and multiplies the gradient by 1/sqrt(eps) ≈ 316, which
    # overflows float32 after a dozen layers. They carry nothing to learn; inference answers
    # them with an empty mask without running the network (`has_echo`). Uncoupled frames that
    # show only the receiver's noise are nearly as constant (UltraLight VM-UNet's gradient on
    # them at initialisation: 10-30x a tissue frame's, as on a constant frame) and are left
    # out too (`trainable`).
    train = train.subset(np.flatnonzero(trainable(train)))
    if len(train) == 0:
        raise LearnerError(
            "no training frame shows an echo (no acoustic coupling); nothing to learn"
        )
    y_all = train.masks
    for epoch in range(start, config.epochs):
        if bad >= config.patience:
            break
        t0 = time.perf_counter()
        rng = np.random.default_rng([config.seed, epoch])
        order = rng.permutation(len(train))
        model.train()
        total, seen, skipped = 0.0, 0, 0
        n_batches = -(-len(order) // config.batch_size)
        for s in range(0, len(order), config.batch_size):
            idx = order[s : s + config.batch_size]
            imgs, msks = train.images[idx], y_all[idx]
            if config.augment is not None:
                pairs = [
                    augment(i, m, rng, config.augment) for i, m in zip(imgs, msks, strict=True)
                ]
                imgs = np.stack([p[0] for p in pairs])
                msks = np.stack([p[1] for p in pairs])
            x = _to_tensor(imgs)
            y = torch.from_numpy(msks).to(torch.float32)[:, None]
            loss = bce_dice_loss(model(x), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            # clipping as a guard: one bad batch must not turn the weights into NaN
            norm = nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP)
            if torch.isfinite(loss) and torch.isfinite(norm):
                opt.step()
                total += loss.item() * len(idx)
                seen += len(idx)
            else:
                skipped += 1
            if on_batch is not None:
                on_batch(epoch, s // config.batch_size, n_batches)
        sched.step()
        metrics = evaluate(model, val, batch_size=config.batch_size)
        log = EpochLog(
            epoch,
            total / max(1, seen),
            _val_loss(model, val, config.batch_size),
            metrics.dice,
            time.perf_counter() - t0,
            skipped,
        )
        history.append(log)
        if metrics.dice > best_dice + 1e-4:
            best_dice, best_epoch, bad = metrics.dice, epoch, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            bad += 1
        if state_path is not None:
            torch.save(
                {
                    "config": _identity(config),
                    "model": model.state_dict(),
                    "opt": opt.state_dict(),
                    "sched": sched.state_dict(),
                    "epoch": epoch,
                    "best_dice": best_dice,
                    "best_epoch": best_epoch,
                    "bad": bad,
                    "best_state": best_state,
                    "history": [asdict(h) for h in history],
                },
                state_path,
            )
        if progress is not None:
            progress(log)
    model.load_state_dict(best_state)
    return TrainResult(
        model.eval(),
        evaluate(model, val),
        best_epoch,
        tuple(history),
        stopped_early=bad >= config.patience and len(history) < config.epochs,
    )


def _identity(config: TrainConfig) -> str:
    # what a resumed run must share with the interrupted one (threads do not change results)
    d = config.as_dict()
    d.pop("threads")
    return repr(d)


def split_indices(n: int, *, folds: int, seed: int) -> list[np.ndarray]:
    """`folds` disjoint index sets covering range(n), shuffled with `seed` (k-fold CV)."""
    if folds < 2 or folds > n:
        raise LearnerError(f"folds must be in [2, {n}] for {n} frames, got {folds}")
    order = np.random.default_rng(seed).permutation(n)
    return [np.sort(part) for part in np.array_split(order, folds)]
