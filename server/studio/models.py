"""Trained models in the data folder, and training as a background job.

Training is `server.pipelines.train_enbip` / `server.pipelines.train_seg` (the same functions
`liverscan train enbip|seg` calls); a job runs one with the options the Train panel or
`POST /api/models/train` chose, its progress shown as the job's and its Cancel as the token.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from server.dataroot import DataRoot
from server.pipelines.progress import scaled
from server.pipelines.train_enbip import TrainEnbipConfig, train_enbip
from server.pipelines.train_seg import Arch, TrainSegConfig, dataset_folder, train_seg
from server.studio.errors import BadRequest
from server.studio.ids import check_id
from server.studio.jobs import JobContext

KINDS = ("enbip", "seg")
MODEL_FILES = {"enbip": ("model.npz", "meta.json"), "seg": ("model.pt", "model.json")}
# torch threads of a segmentation training job: the simulation loop keeps running beside it
SEG_TRAIN_THREADS = 2


def list_models(data_root: Path) -> list[dict[str, Any]]:
    """Every trained model folder under `<data>/models/` (newest first) with its metadata.

    enBIP models are `enbip-*/model.npz` (+ `meta.json`), segmentation models
    `seg-<arch>-*/model.pt` (+ `model.json`).
    """
    folder = DataRoot(data_root).models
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
        BadRequest: bad options.  Unavailable: no segmentation dataset to train on.
    """
    kind = str(request.get("kind", "enbip"))
    if kind not in KINDS:
        raise BadRequest(f"kind must be one of {', '.join(KINDS)}")
    sessions = request.get("sessions") or []
    if not isinstance(sessions, list):
        raise BadRequest("sessions must be a list of session ids")
    for sid in sessions:
        check_id(str(sid), what="session id")
    root = DataRoot(data_root)
    if kind == "enbip":
        return _enbip_job(root, request, [str(x) for x in sessions], list_sessions)
    return _seg_job(root, request)


def _option(request: dict[str, Any], key: str, default: Any) -> Any:
    value = request.get(key)
    return default if value is None else value


def _enbip_job(
    root: DataRoot,
    request: dict[str, Any],
    sessions: list[str],
    list_sessions: Callable[[], list[dict[str, Any]]],
) -> tuple[str, str, Callable[[JobContext], Any]]:
    config = TrainEnbipConfig(
        sessions=tuple(sessions) if sessions else "good",
        n_basis=int(_option(request, "n_basis", 15)),
    )
    good = [
        s["id"] for s in list_sessions() if s.get("kind") == "demo" and s.get("outcome") == "good"
    ]
    n = len(sessions) if sessions else len(good)
    if n < 2:
        raise BadRequest(
            "enBIP training needs at least 2 demos labelled good: record or label some"
        )

    def run(ctx: JobContext) -> Any:
        t0 = time.time()
        record = dict(
            train_enbip(root, config, progress=scaled(ctx.report, 0.0, 0.95), cancel=ctx.token)
        )
        record["fit_plot"] = fit_plot(Path(record["path"]) / "model.npz")
        ctx.report(1.0, f"trained in {time.time() - t0:.1f} s")
        return record

    return "enbip", f"train enbip on {n} demos (B = {config.n_basis})", run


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
    root: DataRoot, request: dict[str, Any]
) -> tuple[str, str, Callable[[JobContext], Any]]:
    config = TrainSegConfig(
        arch=cast(Arch, str(_option(request, "seg_model", "uvmunet"))),  # the config checks it
        epochs=int(_option(request, "epochs", 15)),
        threads=SEG_TRAIN_THREADS,
    )
    dataset_folder(root, config.dataset)  # none: refuse now, not in the job

    def run(ctx: JobContext) -> Any:
        t0 = time.time()
        result = train_seg(root, config, progress=ctx.report, cancel=ctx.token)
        ctx.report(1.0, f"trained in {time.time() - t0:.1f} s")
        return result

    return "seg", f"train seg {config.arch} ({config.epochs} epochs)", run
