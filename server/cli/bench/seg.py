"""`liverscan bench seg`: segmentation latency per 256×256 frame at batch size 1 (Table 2).

Times `Segmenter.predict` (uint8 frame in, bool mask out: conversion, network, threshold) for
UltraLight VM-UNet and the UNet. It uses the newest trained model of each architecture under
`<data>/models/` when there is one, else a freshly initialised network of the same shape
(latency does not depend on the weights).
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch

from learner.seg.data import synthetic_frames
from learner.seg.infer import (
    Segmenter,
    build_model,
    channels_last,
    param_count,
)
from learner.seg.scan import selective_scan_ref
from learner.seg.uvmunet import MambaBlock
from server.cli.bench import timing_summary
from server.dataroot import DataRoot
from server.errors import InvalidArgument, NotFound
from server.pipelines.evaluate_seg import time_segmenter


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=100, help="timed frames per network (default 100)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument(
        "--arch",
        choices=("uvmunet", "unet", "both"),
        default="both",
        help="which network(s) to time (default both)",
    )
    p.add_argument(
        "--unet-base",
        type=int,
        default=16,
        help="UNet width when no trained UNet exists (default 16)",
    )
    p.add_argument(
        "--with-ref",
        action="store_true",
        help="also time UVM-UNet with the sequential reference scan",
    )


def segmenter_for(args: argparse.Namespace, arch: str) -> tuple[Segmenter, str]:
    """The newest trained model of `arch`, or an untrained one; and where it came from."""
    try:
        path = DataRoot(args.data).seg_model(arch="unet" if arch == "unet" else "uvmunet")
        return Segmenter.load(path, threads=args.threads), str(path)
    except NotFound:
        options = {"base": args.unet_base} if arch == "unet" else {}
        model = channels_last(build_model(arch, options=options).eval())
        torch.set_num_threads(args.threads)
        meta = {"arch": arch, "options": options, "input_size": 256}
        return Segmenter(model, meta), "untrained"


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.runs < 1 or args.threads < 1:
        raise InvalidArgument("--runs and --threads must be >= 1")
    frames = synthetic_frames(8, rng=np.random.default_rng(0)).images
    out: dict[str, Any] = {}
    for arch in ("uvmunet", "unet"):
        if args.arch not in (arch, "both"):
            continue
        seg, source = segmenter_for(args, arch)
        samples = time_segmenter(
            seg, frames, args.runs if arch == "uvmunet" else max(1, args.runs // 2)
        )
        s = timing_summary(samples, "latency")
        out[arch] = {
            **s,
            "params": param_count(seg.model),
            "threads": args.threads,
            "runs": len(samples),
            "model": source,
        }
        if arch == "uvmunet" and args.with_ref:
            for m in seg.model.modules():
                if isinstance(m, MambaBlock):
                    m.scan = selective_scan_ref
            ref = timing_summary(time_segmenter(seg, frames, max(5, args.runs // 10)), "ref")
            out[arch]["ref_scan_latency_ms_median"] = ref["ref_ms_median"]
    return out
