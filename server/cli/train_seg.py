"""`liverscan train seg`: train UltraLight VM-UNet or UNet on simulated frames
(`server.pipelines.train_seg`); a progress bar per batch and one line per epoch on stderr."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from learner.seg.train import EpochLog
from server.cli.common import TqdmProgress
from server.cli.seg_options import add_training_arguments, training_options
from server.dataroot import DataRoot
from server.errors import BadArgument
from server.pipelines.train_seg import (
    InitMismatch,
    TrainSegConfig,
    dataset_folder,
    train_seg,
)

HELP = "train a liver segmentation network on simulated frames"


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


def config_from_args(args: argparse.Namespace) -> TrainSegConfig:
    """The pipeline's config from the parsed options."""
    return TrainSegConfig(
        arch=args.arch,
        **training_options(args),
        name=args.name,
        init=args.init,
        resume=args.resume,
    )


def print_line(line: str) -> None:
    """A line on stderr above the progress bar."""
    from tqdm import tqdm

    tqdm.write(line, file=sys.stderr)


def print_epoch(log: EpochLog) -> None:
    skipped = f", {log.skipped_steps} non-finite steps skipped" if log.skipped_steps else ""
    print_line(
        f"epoch {log.epoch + 1:3d}  loss {log.train_loss:.4f}  val loss {log.val_loss:.4f}  "
        f"val Dice {log.val_dice:.4f}  ({log.seconds:.1f} s{skipped})"
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    config = config_from_args(args)
    root = DataRoot(args.data)
    dataset_folder(root, config.dataset)  # no dataset: the message alone, before any bar
    with TqdmProgress("train seg") as bar:

        def progress(fraction: float, message: str) -> None:
            bar(fraction, message)
            if message.startswith("training "):  # the split, once
                print_line(message)

        try:
            return train_seg(root, config, progress=progress, on_epoch=print_epoch)
        except InitMismatch as exc:
            raise BadArgument(f"--init: {exc}; pick --arch (and --unet-base) to match") from None
