"""Trained models in the data folder, and training as a background job.

Training itself is `liverscan train enbip` / `liverscan train seg` (`server/train_enbip.py`,
`server/train_seg.py`); the studio runs the same `run(args)` on a job thread with the options
the Train panel or `POST /api/models/train` chose.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from server.studio.errors import BadRequest, Unavailable
from server.studio.ids import check_id
from server.studio.jobs import JobContext

KINDS = ("enbip", "seg")
MODEL_FILES = {"enbip": ("model.npz", "meta.json"), "seg": ("model.pt", "model.json")}


def list_models(data_root: Path) -> list[dict[str, Any]]:
    """Every trained model folder under `<data>/models/` (newest first) with its metadata.

    enBIP models are `enbip-*/model.npz` (+ `meta.json`), segmentation models
    `seg-<arch>-*/model.pt` (+ `model.json`).
    """
    folder = Path(data_root) / "models"
    if not folder.is_dir():
        return []
    out = []
    for kind, (weights, meta_name) in MODEL_FILES.items():
        for path in folder.glob(f"{kind}-*"):
            if not (path / weights).is_file():
                continue
            meta: dict[str, Any] = {}
            try:
                meta = json.loads((path / meta_name).read_text())
            except (OSError, ValueError):
                meta = {}
            out.append(
                {
                    "id": path.name,
                    "kind": kind,
                    "modified_s": (path / weights).stat().st_mtime,
                    "meta": _small(meta if isinstance(meta, dict) else {}),
                }
            )
    out.sort(key=lambda m: (m["modified_s"], m["id"]), reverse=True)
    return out


def _small(meta: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in meta.items() if isinstance(v, str | int | float | bool)}


def training_job(
    data_root: Path, request: dict[str, Any], list_sessions: Callable[[], list[dict[str, Any]]]
) -> tuple[str, str, Callable[[JobContext], Any]]:
    """Validate a training request and return (kind, title, job function).

    Request keys: kind (`enbip` or `seg`), sessions (ids; default: demos labelled good),
    n_basis (enBIP basis count), seg_model (`uvmunet` or `unet`), epochs (seg).

    Raises:
        BadRequest: bad options.  Unavailable: the trainer is not installed.
    """
    kind = str(request.get("kind", "enbip"))
    if kind not in KINDS:
        raise BadRequest(f"kind must be one of {', '.join(KINDS)}")
    sessions = request.get("sessions") or []
    if not isinstance(sessions, list):
        raise BadRequest("sessions must be a list of session ids")
    for sid in sessions:
        check_id(str(sid), what="session id")
    data_root = Path(data_root)
    if kind == "enbip":
        return _enbip_job(data_root, request, [str(x) for x in sessions], list_sessions)
    return _seg_job(data_root, request)


def _enbip_job(
    data_root: Path,
    request: dict[str, Any],
    sessions: list[str],
    list_sessions: Callable[[], list[dict[str, Any]]],
) -> tuple[str, str, Callable[[JobContext], Any]]:
    good = [
        s["id"] for s in list_sessions() if s.get("kind") == "demo" and s.get("outcome") == "good"
    ]
    n = len(sessions) if sessions else len(good)
    if n < 2:
        raise BadRequest(
            "enBIP training needs at least 2 demos labelled good: record or label some"
        )
    n_basis = int(request.get("n_basis") or 15)
    if not 3 <= n_basis <= 60:
        raise BadRequest("n_basis must lie in [3, 60]")
    try:
        from server.pipelines.train_enbip import train_enbip
    except ImportError as exc:
        raise Unavailable(f"`liverscan train enbip` is not available: {exc}") from None
    which = ",".join(sessions) if sessions else "good"

    def run(ctx: JobContext) -> Any:
        ctx.report(0.02, "loading demos")
        t0 = time.time()

        def progress(message: str) -> None:  # the trainer reports steps, not fractions
            ctx.report(min(0.95, ctx.progress + 0.08), str(message))

        record = train_enbip(data_root, sessions=which, n_basis=n_basis, progress=progress)
        record = dict(record)
        record["fit_plot"] = fit_plot(Path(record["path"]) / "model.npz")
        ctx.report(1.0, f"trained in {time.time() - t0:.1f} s")
        return record

    return "enbip", f"train enbip on {n} demos (B = {n_basis})", run


def fit_plot(model_file: Path, *, n: int = 101) -> dict[str, Any] | None:
    """Demo mean and σ per state dimension over phase (the paper's Fig. 7), as lists."""
    try:
        from learner.enbip import EnBIP

        phase = np.linspace(0.0, 1.0, n)
        mean, std = EnBIP.load(model_file).distribution(phase)
    except Exception:  # the plot is a nicety; the model is what matters
        return None
    return {"phase": phase.tolist(), "mean": mean.tolist(), "std": std.tolist()}


def _seg_job(
    data_root: Path, request: dict[str, Any]
) -> tuple[str, str, Callable[[JobContext], Any]]:
    arch = str(request.get("seg_model") or "uvmunet")
    if arch not in ("uvmunet", "unet"):
        raise BadRequest("seg_model must be uvmunet or unet")
    epochs = int(request.get("epochs") or 15)
    if not 1 <= epochs <= 500:
        raise BadRequest("epochs must lie in [1, 500]")
    from server.pipelines import train_seg as module

    parser = argparse.ArgumentParser(add_help=False)
    module.add_arguments(parser)
    args = parser.parse_args(["--arch", arch, "--epochs", str(epochs)])
    args.data = data_root
    args.json = True
    dataset = (
        Path(args.dataset)
        if Path(args.dataset).is_dir()
        else (data_root / "datasets" / "seg" / args.dataset)
    )
    if not dataset.is_dir():
        raise Unavailable(
            f"no segmentation dataset at {dataset}: make one with `liverscan seg-dataset` "
            "(or `liverscan bootstrap`)"
        )

    def run(ctx: JobContext) -> Any:
        ctx.report(0.02, f"training {arch} for up to {epochs} epochs")
        t0 = time.time()
        result = module.run(args)  # no progress hook: the bar moves at the end
        ctx.report(1.0, f"trained in {time.time() - t0:.1f} s")
        return result if isinstance(result, dict) else {"exit_code": result}

    return "seg", f"train seg {arch} ({epochs} epochs)", run
