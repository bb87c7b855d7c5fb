"""The segmentation-training options that `train seg` and `evaluate seg` share.

Kept apart from both verbs so that building the parser loads neither torch nor a pipeline.
"""

from __future__ import annotations

import argparse
from typing import Any


def add_training_arguments(p: argparse.ArgumentParser) -> None:
    """Training options shared by `train seg` and `evaluate seg` (same flags, defaults, help)."""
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


def training_options(args: argparse.Namespace) -> dict[str, Any]:
    """The parsed shared options as the keyword arguments both verbs' configs take."""
    return {
        "dataset": args.dataset,
        "frames": args.frames,
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "patience": args.patience,
        "unet_base": args.unet_base,
        "augment": not args.no_augment,
        "seed": args.seed,
        "threads": args.threads,
    }
