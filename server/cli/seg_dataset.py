"""`liverscan seg-dataset`: simulate B-mode frames with ground-truth liver masks for training
(see `server.pipelines.seg_dataset`)."""

from __future__ import annotations

import argparse
import time
from typing import Any

from learner.errors import LearnerError
from learner.seg.data import SegDatasetWriter
from server.errors import InvalidArgument
from server.pipelines import seg_dataset as pipeline
from server.pipelines.seg_dataset import FRAMES_PER_PHANTOM, KINDS


def run(args: argparse.Namespace) -> int:
    if args.frames < 1:
        raise InvalidArgument(f"--frames must be >= 1, got {args.frames}")
    root = args.data / "datasets" / "seg" / args.name
    t0 = time.perf_counter()
    try:
        writer = SegDatasetWriter(
            root,
            meta={
                "source": "sim.ultrasound",
                "seed": args.seed,
                "frames": args.frames,
                "frames_per_phantom": FRAMES_PER_PHANTOM,
                "kinds": KINDS,
            },
            overwrite=args.overwrite,
        )
        counts = pipeline.generate(
            writer, frames=args.frames, seed=args.seed, show_progress=not args.quiet
        )
        writer.close()
    except LearnerError as exc:
        raise InvalidArgument(str(exc)) from exc
    dt = time.perf_counter() - t0
    print(
        f"wrote {args.frames} frames to {root} in {dt:.1f} s: "
        + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
