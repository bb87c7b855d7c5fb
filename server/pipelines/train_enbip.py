"""`liverscan train enbip`: fit an enBIP model from demo sessions (Sec. 2.2.2, Algorithm 1 l. 1–5).

The demos' image states come from a segmentation model (the one the scan will use, so that the
S1 switching reference ξ_r and the S2 observations agree) or, with ``--seg-model recorded``,
from the ξ stored at record time. Poses go to frame W (Eq. 18) with q_r the Riemannian mean of
the initial orientations (Eqs. 16–17). The model is stored under
``<data>/models/enbip-<UTC time>/`` as ``model.npz`` (the versioned enBIP file, its metadata
holding q_r and ξ_r) and ``meta.json`` (what it was trained on).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from server.errors import InvalidArgument, ServerError
from server.pipelines.scan_runner import ENBIP_FILE, ENBIP_META, ENBIP_PREFIX


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--sessions",
        default="good",
        metavar="good|all|ID,...",
        help="demo sessions to train on: 'good' (labelled good, default), 'all' (every demo, "
        "bad ones included) or comma-separated session ids",
    )
    parser.add_argument(
        "--seg-model",
        default="latest",
        metavar="ID|latest|recorded",
        help="segmentation model for the demos' image states (default: the newest); "
        "'recorded' uses the image states stored with the sessions",
    )
    parser.add_argument(
        "--n-basis", type=int, default=15, help="Gaussian basis functions per dimension (15)"
    )


def select_sessions(data_root: Path, which: str) -> tuple[list[Path], bool]:
    """Demo session files for `which` (good | all | ids) and whether bad ones are included."""
    from server.sessions.library import SessionLibrary

    lib = SessionLibrary(data_root)
    if which in ("good", "all"):
        entries = [e for e in lib.list().sessions if str(e.info.kind) == "demo"]
        if which == "good":
            entries = [e for e in entries if str(e.info.outcome) == "good"]
        return [e.path for e in entries], which == "all"
    ids = [s.strip() for s in which.split(",") if s.strip()]
    if not ids:
        raise InvalidArgument("--sessions: give good, all or a comma-separated list of session ids")
    try:
        return [lib.find(i) for i in ids], True
    except ServerError as exc:
        raise InvalidArgument(str(exc)) from None


def train_enbip(
    data_root: Path,
    *,
    sessions: str = "good",
    seg_model: str | None = "latest",
    n_basis: int = 15,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Fit and store an enBIP model; returns what was stored (the command's report).

    Raises:
        InvalidArgument: no sessions, no segmentation model, or a fit that fails.
    """
    from learner.enbip import EnBIP
    from learner.errors import LearnerError
    from learner.seg.infer import SegModelError, latest_model
    from server.pipelines.demos import demo_set

    data_root = Path(data_root)
    if n_basis < 2:
        raise InvalidArgument(f"--n-basis must be at least 2, got {n_basis}")
    paths, include_bad = select_sessions(data_root, sessions)
    if not paths:
        raise InvalidArgument(
            f"no demo sessions ({sessions}) under {data_root / 'sessions'}; record some or run "
            "`liverscan demos generate --count 50`"
        )
    seg_path: Path | None = None
    if seg_model not in (None, "recorded"):
        try:
            if seg_model == "latest":
                seg_path = latest_model(data_root / "models")
            else:
                seg_path = Path(str(seg_model))
                if not seg_path.exists():
                    seg_path = data_root / "models" / str(seg_model)
                if not seg_path.exists():
                    raise InvalidArgument(
                        f"no segmentation model {seg_model!r} under {data_root}/models"
                    )
        except SegModelError as exc:
            raise InvalidArgument(f"{exc} (or pass --seg-model recorded)") from None
    if progress:
        progress(
            f"loading {len(paths)} demo sessions"
            + (f", segmenting with {seg_path.name}" if seg_path else "")
        )
    t0 = time.perf_counter()
    try:
        ds = demo_set(paths, segmenter=seg_path, include_bad=include_bad)
    except (ServerError, LearnerError) as exc:
        raise InvalidArgument(str(exc)) from None
    load_s = time.perf_counter() - t0
    meta: dict[str, Any] = {
        **ds.metadata(),
        "body": "flange",
        "seg_model": seg_path.name if seg_path else None,
        "n_basis": n_basis,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    if progress:
        progress(f"fitting enBIP on {len(ds.states)} demos (B = {n_basis})")
    t1 = time.perf_counter()
    try:
        model = EnBIP.fit(list(ds.states), n_basis=n_basis, metadata=meta)
    except LearnerError as exc:
        raise InvalidArgument(f"enBIP fit failed: {exc}") from None
    fit_s = time.perf_counter() - t1
    folder = _new_model_dir(data_root)
    model.save(folder / ENBIP_FILE)
    record = {
        "id": folder.name,
        "path": str(folder),
        "n_demos": model.n_demos,
        "state_dim": model.state_dim,
        "n_basis": n_basis,
        "mean_length": float(model.lengths.mean()),
        "load_s": load_s,
        "fit_s": fit_s,
        **{k: v for k, v in meta.items() if k not in ("ticks",)},
    }
    (folder / ENBIP_META).write_text(json.dumps(record, indent=2))
    return record


def _new_model_dir(data_root: Path) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    root = data_root / "models"
    for k in range(100):
        folder = root / f"{ENBIP_PREFIX}{stamp}{'' if k == 0 else f'-{k}'}"
        try:
            folder.mkdir(parents=True, exist_ok=False)
            return folder
        except FileExistsError:
            continue
    raise InvalidArgument(f"cannot create a new model folder under {root}")


def run(args: argparse.Namespace) -> dict[str, Any]:
    seg = None if args.seg_model == "recorded" else args.seg_model
    progress = None if args.json else (lambda msg: print(msg, flush=True))
    record = train_enbip(
        args.data, sessions=args.sessions, seg_model=seg, n_basis=args.n_basis, progress=progress
    )
    out = dict(record)
    out["sessions"] = len(record.get("sessions", []))
    out["skipped"] = len(record.get("skipped", []))
    return out
