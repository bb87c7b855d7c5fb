"""`liverscan evaluate seg`: k-fold cross-validation of both networks, the paper's Table 2.

For each fold the held-out frames are the test set; the other frames are split again (90/10,
seeded) into training and early-stopping validation frames. Reports mIoU, Dice, Acc, Spe, Sen
as mean ± std over the folds, and segmentation latency per 256×256 frame (median ± std over
many batch-size-1 calls of `Segmenter.predict`). Writes `table2.md`, `table2.json` and
`fig5.png` (frame, ground truth, both predictions; like the paper's Fig. 5) under
`<data>/reports/seg-table2-<version>/`. With `--models` the same table is made for trained
models on a dataset they were not trained on, without training.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from learner.seg.data import SegData
from learner.seg.infer import Segmenter, param_count
from learner.seg.metrics import confusion, metrics_from_confusion
from learner.seg.train import TrainResult, evaluate, fit, predict_masks, split_indices
from server.errors import InvalidArgument
from server.pipelines.train_seg import (
    add_training_arguments,
    config_from_args,
    load_frames,
    load_named_model,
)

METRICS = ("miou", "dice", "acc", "spe", "sen")
LABELS = {"miou": "mIoU", "dice": "Dice", "acc": "Acc", "spe": "Spe", "sen": "Sen"}
PAPER = {  # Table 2 of the paper (RTX 4060 laptop GPU)
    "uvmunet": {
        "miou": 0.9529,
        "dice": 0.9759,
        "acc": 0.9935,
        "spe": 0.9963,
        "sen": 0.9755,
        "latency_ms_median": 9.09,
    },
    "unet": {
        "miou": 0.9674,
        "dice": 0.9834,
        "acc": 0.9955,
        "spe": 0.9973,
        "sen": 0.9846,
        "latency_ms_median": 43.04,
    },
}


def time_segmenter(seg: Segmenter, frames: np.ndarray, runs: int) -> list[float]:
    """Wall time of `runs` calls of `predict`, after three warm-up calls."""
    for i in range(3):
        seg.predict(frames[i % len(frames)])
    samples = []
    for i in range(runs):
        t0 = time.perf_counter()
        seg.predict(frames[i % len(frames)])
        samples.append(time.perf_counter() - t0)
    return samples


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--folds", type=int, default=10, help="cross-validation folds (default 10)")
    p.add_argument(
        "--archs",
        default="uvmunet,unet",
        help="comma-separated networks to evaluate (default uvmunet,unet)",
    )
    p.add_argument(
        "--latency-runs",
        type=int,
        default=100,
        help="batch-size-1 calls timed per network (default 100)",
    )
    p.add_argument(
        "--models",
        metavar="ID[,ID]",
        default=None,
        help="evaluate these trained models (names under <data>/models/ or folders, one per "
        "network) instead of training: every frame of --dataset is a test frame, in --folds "
        "parts for the mean ± std; use a dataset the models were not trained on (e.g. "
        "`liverscan seg-dataset --seed 11 --name heldout`)",
    )
    add_training_arguments(p)


def _summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0}


def _figure(path: Path, data: SegData, preds: dict[str, np.ndarray]) -> None:
    """Rows of frame, ground truth (red), UVM-UNet (green) and UNet (blue), as in Fig. 5."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"truth": (1.0, 0.0, 0.0), "uvmunet": (0.0, 0.8, 0.0), "unet": (0.0, 0.3, 1.0)}
    cols = ["image", "truth", *preds]
    n = len(data)
    fig, axes = plt.subplots(n, len(cols), figsize=(2.2 * len(cols), 2.2 * n), squeeze=False)
    for r in range(n):
        img = data.images[r].astype(float) / 255.0
        for c, name in enumerate(cols):
            rgb = np.stack([img] * 3, axis=-1)
            if name != "image":
                mask = data.masks[r] if name == "truth" else preds[name][r]
                rgb[mask] = 0.5 * rgb[mask] + 0.5 * np.asarray(colours[name])
            axes[r][c].imshow(rgb)
            axes[r][c].set_axis_off()
            if r == 0:
                axes[r][c].set_title({"uvmunet": "UVM-UNet", "unet": "UNet"}.get(name, name))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _markdown(result: dict[str, Any], archs: list[str], meta: dict[str, Any]) -> str:
    lines = [
        f"# Table 2 on simulated frames: {meta['folds']}-fold cross-validation",
        "",
        f"{meta['frames']} frames from `{meta['dataset']}`; "
        + (
            f"trained models {', '.join(f'`{m}`' for m in meta['models'])}, not retrained: "
            "each fold's frames are a test set; "
            if meta.get("models")
            else f"{meta['epochs']} epochs at most per fold; "
        )
        + f"latency = batch-size-1 `Segmenter.predict` on this CPU with "
        f"{meta['threads']} threads (median ± std). Command: `{meta['command']}`.",
        "",
        "| Network | mIoU | Dice | Acc | Spe | Sen | Latency (ms) | Params |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for arch in archs:
        r = result[arch]
        cells = [f"{r[m]['mean']:.4f} ± {r[m]['std']:.4f}" for m in METRICS]
        lat = f"{r['latency_ms_median']:.2f} ± {r['latency_ms_std']:.2f}"
        lines.append(f"| {arch} | {' | '.join(cells)} | {lat} | {r['params']} |")
    lines += ["", "Paper (Table 2, RTX 4060 laptop GPU):", ""]
    for arch in archs:
        p = PAPER[arch]
        lines.append(
            f"- {arch}: "
            + ", ".join(f"{LABELS[m]} {p[m]}" for m in METRICS)
            + f", {p['latency_ms_median']} ms"
        )
    return "\n".join(lines) + "\n"


def _frames_and_folds(args: argparse.Namespace) -> tuple[SegData, list[np.ndarray]]:
    """The dataset's frames and their seeded `--folds` index sets."""
    data = load_frames(args)
    if not 2 <= args.folds <= len(data) // 2:
        raise InvalidArgument(f"--folds must be in [2, {len(data) // 2}] for {len(data)} frames")
    return data, split_indices(len(data), folds=args.folds, seed=args.seed)


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.models is not None:
        return _run_models(args)
    archs = [a.strip() for a in args.archs.split(",") if a.strip()]
    bad = [a for a in archs if a not in ("uvmunet", "unet")]
    if bad or not archs:
        raise InvalidArgument(f"--archs: unknown network(s) {bad}; use uvmunet and/or unet")
    data, folds = _frames_and_folds(args)
    t_start = time.perf_counter()
    per_fold: dict[str, list[dict[str, float]]] = {a: [] for a in archs}
    last: dict[str, TrainResult] = {}
    for k, test_idx in enumerate(folds):
        rest = np.setdiff1d(np.arange(len(data)), test_idx)
        rest = np.random.default_rng([args.seed, k]).permutation(rest)
        n_val = max(1, len(rest) // 10)
        val, train = data.subset(np.sort(rest[:n_val])), data.subset(np.sort(rest[n_val:]))
        test = data.subset(test_idx)
        for arch in archs:
            t0 = time.perf_counter()
            res = fit(train, val, config=config_from_args(args, arch))
            m = evaluate(res.model, test).as_dict()
            per_fold[arch].append(m)
            last[arch] = res
            print(
                f"fold {k + 1}/{args.folds} {arch}: Dice {m['dice']:.4f} mIoU {m['miou']:.4f} "
                f"({len(res.history)} epochs, {time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
    nets = {a: last[a].model for a in archs}
    return _report(args, data, test, per_fold, nets, t_start, {"epochs": args.epochs})


def _run_models(args: argparse.Namespace) -> dict[str, Any]:
    """The table for trained models on a dataset: nothing is trained, every frame is tested."""
    nets: dict[str, nn.Module] = {}
    names: list[str] = []
    for ident in (m.strip() for m in args.models.split(",")):
        if not ident:
            continue
        path, model, meta = load_named_model(args.data, ident, "--models")
        arch = str(meta.get("arch"))
        if arch in nets:
            raise InvalidArgument(f"--models: two {arch} models; give one per network")
        nets[arch] = model
        names.append(path.name)
    if not nets:
        raise InvalidArgument("--models: name at least one trained model")
    data, folds = _frames_and_folds(args)
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    per_fold: dict[str, list[dict[str, float]]] = {}
    for arch, model in nets.items():
        pred = predict_masks(model, data.images)
        per_fold[arch] = [
            metrics_from_confusion(confusion(pred[idx], data.masks[idx])).as_dict() for idx in folds
        ]
        dice = _summary([f["dice"] for f in per_fold[arch]])
        print(
            f"{arch}: Dice {dice['mean']:.4f} ± {dice['std']:.4f} on {len(data)} frames",
            file=sys.stderr,
            flush=True,
        )
    return _report(args, data, data, per_fold, nets, t_start, {"models": names})


def _report(
    args: argparse.Namespace,
    data: SegData,
    test: SegData,
    per_fold: dict[str, list[dict[str, float]]],
    nets: dict[str, nn.Module],
    t_start: float,
    how: dict[str, Any],
) -> dict[str, Any]:
    """Latency, `table2.json`, `table2.md` and `fig5.png` of per-fold metrics of networks."""
    archs = list(nets)
    frames = test.images[:8] if len(test) >= 1 else data.images[:8]
    result: dict[str, Any] = {}
    for arch in archs:
        entry: dict[str, Any] = {m: _summary([f[m] for f in per_fold[arch]]) for m in METRICS}
        seg = Segmenter(nets[arch], {"arch": arch, "input_size": 256})
        samples_ms = np.asarray(time_segmenter(seg, frames, args.latency_runs)) * 1e3
        entry.update(
            {
                "latency_ms_median": float(np.median(samples_ms)),
                "latency_ms_std": float(samples_ms.std()),
                "latency_ms_p95": float(np.percentile(samples_ms, 95)),
                "params": param_count(nets[arch]),
                "folds": per_fold[arch],
            }
        )
        result[arch] = entry
    version = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    folder = args.data / "reports" / f"seg-table2-{version}"
    folder.mkdir(parents=True, exist_ok=True)
    meta = {
        "folds": args.folds,
        "frames": len(data),
        "dataset": str(args.dataset),
        **how,
        "threads": args.threads,
        "seed": args.seed,
        "minutes": round((time.perf_counter() - t_start) / 60.0, 2),
        "command": "liverscan " + " ".join(sys.argv[1:]) if sys.argv else "",
    }
    (folder / "table2.json").write_text(
        json.dumps({**result, "meta": meta, "paper": PAPER}, indent=2)
    )
    (folder / "table2.md").write_text(_markdown(result, archs, meta))
    preds = {a: predict_masks(nets[a], test.images) for a in archs}
    has = np.flatnonzero(test.masks.any(axis=(1, 2)))
    if len(has) == 0:
        has = np.arange(len(test))
    pick = has[np.linspace(0, len(has) - 1, min(4, len(has))).astype(int)]
    _figure(folder / "fig5.png", test.subset(pick), {a: p[pick] for a, p in preds.items()})
    return {
        **{a: {k: v for k, v in result[a].items() if k != "folds"} for a in archs},
        "folds": args.folds,
        "frames": len(data),
        "minutes": meta["minutes"],
        "report": str(folder),
    }
