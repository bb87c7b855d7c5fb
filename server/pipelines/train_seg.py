"""`liverscan train seg`: train UltraLight VM-UNet or UNet on simulated frames (Sec. 2.1, 3.2).

Reads `<data>/datasets/seg/<dataset>/` (made by `liverscan seg-dataset`), holds out a seeded
validation split for early stopping, and writes `<data>/models/seg-<arch>-<version>/`
(`model.pt` + `model.json` with architecture, data, config and validation metrics). With
`--resume` an interrupted run continues from its per-epoch state file.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from learner.errors import LearnerError
from learner.seg.data import AugmentConfig, SegData, load_dataset
from learner.seg.infer import load_model, save_model
from learner.seg.train import EpochLog, TrainConfig, fit
from server.errors import InvalidArgument


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--arch",
        choices=("uvmunet", "unet"),
        default="uvmunet",
        help="network: UltraLight VM-UNet (default) or the UNet baseline",
    )
    add_training_arguments(p)
    p.add_argument(
        "--name", default=None, help="model folder name (default seg-<arch>-<UTC timestamp>)"
    )
    p.add_argument(
        "--init",
        metavar="MODEL",
        default=None,
        help="start from the weights of this model (a name under <data>/models/ or a folder) "
        "instead of a fresh initialisation: fine-tune it on the dataset, e.g. after the "
        "dataset changed; it must be of the same --arch (and --unet-base)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run with the same options from its state file",
    )


def add_training_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by `train seg` and `evaluate seg`."""
    p.add_argument(
        "--dataset",
        default="default",
        help="dataset name under <data>/datasets/seg/ or a folder (default: default)",
    )
    p.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--epochs", type=int, default=15, help="most epochs (default 15)")
    p.add_argument("--batch-size", type=int, default=8, help="frames per step (default 8)")
    p.add_argument(
        "--lr",
        type=float,
        default=2e-3,
        help="AdamW learning rate (default 2e-3: twice [16]'s, for a budget of tens of epochs)",
    )
    p.add_argument(
        "--patience",
        type=int,
        default=4,
        help="early stop after this many epochs without a better val Dice (default 4)",
    )
    p.add_argument(
        "--unet-base", type=int, default=16, help="UNet channels of the first level (default 16)"
    )
    p.add_argument("--no-augment", action="store_true", help="train without augmentation")
    p.add_argument("--seed", type=int, default=0, help="seed of init, split, shuffling")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def dataset_path(args: argparse.Namespace) -> Path:
    given = Path(args.dataset)
    return given if given.is_dir() else args.data / "datasets" / "seg" / args.dataset


def load_frames(args: argparse.Namespace) -> SegData:
    try:
        data = load_dataset(dataset_path(args))
    except LearnerError as exc:
        raise InvalidArgument(str(exc)) from exc
    if args.frames is not None:
        if args.frames < 4:
            raise InvalidArgument(f"--frames must be >= 4, got {args.frames}")
        data = data.subset(np.arange(min(args.frames, len(data))))
    return data


def config_from_args(args: argparse.Namespace, arch: str) -> TrainConfig:
    for name in ("epochs", "batch_size", "threads"):
        if getattr(args, name) < 1:
            raise InvalidArgument(f"--{name.replace('_', '-')} must be >= 1")
    return TrainConfig(
        arch="unet" if arch == "unet" else "uvmunet",
        options={"base": args.unet_base} if arch == "unet" else {},
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        patience=args.patience,
        seed=args.seed,
        augment=None if args.no_augment else AugmentConfig(),
        threads=args.threads,
    )


def print_epoch(log: EpochLog) -> None:
    skipped = f", {log.skipped_steps} non-finite steps skipped" if log.skipped_steps else ""
    print(
        f"epoch {log.epoch + 1:3d}  loss {log.train_loss:.4f}  val loss {log.val_loss:.4f}  "
        f"val Dice {log.val_dice:.4f}  ({log.seconds:.1f} s{skipped})",
        file=sys.stderr,
        flush=True,
    )


def load_named_model(
    data_root: Path, ident: str, option: str
) -> tuple[Path, nn.Module, dict[str, Any]]:
    """`(folder, network, metadata)` of a model named under `<data>/models/` or by its folder.

    Raises:
        InvalidArgument: missing, corrupt or mismatched checkpoint (message starts with `option`).
    """
    given = Path(ident)
    path = given if given.exists() else data_root / "models" / ident
    try:
        model, meta = load_model(path)
    except LearnerError as exc:
        raise InvalidArgument(f"{option}: {exc}") from exc
    return path, model, meta


def load_init(args: argparse.Namespace, config: TrainConfig) -> dict[str, Any] | None:
    """The weights named by `--init`, checked against the architecture being trained."""
    if args.init is None:
        return None
    path, model, meta = load_named_model(args.data, args.init, "--init")
    if meta.get("arch") != config.arch or dict(meta.get("options") or {}) != dict(config.options):
        raise InvalidArgument(
            f"--init: {path.name} is {meta.get('arch')} {meta.get('options') or {}}, not "
            f"{config.arch} {dict(config.options)}; pick --arch (and --unet-base) to match"
        )
    return dict(model.state_dict())


def run(args: argparse.Namespace) -> dict[str, Any]:
    data = load_frames(args)
    config = config_from_args(args, args.arch)
    if args.init is not None:
        config = replace(config, init=Path(args.init).name)
    init_state = load_init(args, config)
    order = np.random.default_rng([args.seed, 7]).permutation(len(data))
    n_val = max(1, len(data) // 10)
    val, train = data.subset(np.sort(order[:n_val])), data.subset(np.sort(order[n_val:]))
    models = args.data / "models"
    models.mkdir(parents=True, exist_ok=True)
    state = models / f".partial-seg-{args.arch}-seed{args.seed}.pt"
    if state.exists() and not args.resume:
        state.unlink()
    print(f"training {args.arch} on {len(train)} frames, validating on {len(val)}", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        result = fit(
            train, val, config=config, progress=print_epoch, state_path=state, init_state=init_state
        )
    except LearnerError as exc:
        raise InvalidArgument(str(exc)) from exc
    minutes = (time.perf_counter() - t0) / 60.0
    version = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    folder = models / (args.name or f"seg-{args.arch}-{version}")
    meta = {
        "version": version,
        "dataset": {
            "path": str(dataset_path(args)),
            "frames": len(data),
            "train": len(train),
            "val": len(val),
            "meta": {k: v for k, v in data.meta.items() if k != "shards"},
        },
        "train": {
            **config.as_dict(),
            "minutes": minutes,
            "best_epoch": result.best_epoch,
            "epochs_run": len(result.history),
            "stopped_early": result.stopped_early,
        },
        "val_metrics": result.val_metrics.as_dict(),
    }
    save_model(result.model, folder, arch=args.arch, options=config.options, extra=meta)
    state.unlink(missing_ok=True)
    return {
        "model": str(folder),
        "arch": args.arch,
        "minutes": round(minutes, 2),
        "epochs_run": len(result.history),
        **{f"val_{k}": v for k, v in result.val_metrics.as_dict().items()},
    }
