"""`liverscan seg-dataset`: simulate B-mode frames with ground-truth liver masks for training
(see `server.pipelines.seg_dataset`)."""

from __future__ import annotations

import argparse
from typing import Any

from server.cli.common import TqdmProgress
from server.cli.hints import flag_hints
from server.pipelines import seg_dataset as pipeline
from server.pipelines.seg_dataset import SegDatasetConfig, build_seg_dataset

FLAGS = {"frames": "--frames", "dataset name": "--name"}


def run(args: argparse.Namespace) -> int:
    with flag_hints(FLAGS):
        config = SegDatasetConfig(
            frames=args.frames,
            seed=args.seed,
            name=args.name,
            overwrite=args.overwrite,
            receiver_noise=not args.no_receiver_noise,
        )
    with TqdmProgress("seg-dataset", disable=args.quiet) as bar:
        report = build_seg_dataset(args.data, config, progress=bar)
    print(
        f"wrote {report.frames} frames to {report.path} in {report.wall_s:.1f} s: "
        + ", ".join(f"{k} {v}" for k, v in sorted(report.counts.items()))
    )
    return 0


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    text = "simulate B-mode frames with liver masks for segmentation training"
    p = sub.add_parser("seg-dataset", parents=parents, help=text, description=pipeline.__doc__)
    p.add_argument("--frames", type=int, default=800, help="number of frames (default 800)")
    p.add_argument("--seed", type=int, default=0, help="seed of poses, phantoms, speckle")
    p.add_argument(
        "--name",
        default="default",
        help="dataset name under <data>/datasets/seg/ (default: default)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument(
        "--no-receiver-noise",
        action="store_true",
        help="frames without the receiver's noise, as the simulator made them before "
        "2026-12-22 (the data the shipped network was trained on)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
