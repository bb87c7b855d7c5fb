"""Fitting an enBIP model from demo sessions (Sec. 2.2.2, Algorithm 1 l. 1–5).

The demos' image states come from a segmentation model (the one the scan will use, so that the
S1 switching reference ξ_r and the S2 observations agree) or from the ξ stored at record time.
Poses go to frame W (Eq. 18) with q_r the Riemannian mean of the initial orientations
(Eqs. 16–17). The model is stored under `<data>/models/enbip-<time>/` as `model.npz` (the
versioned enBIP file, its metadata holding q_r and ξ_r) and `meta.json` (what it was trained
on), written aside (`.<folder>.part`) and renamed when complete.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from server.dataroot import ENBIP_FILE, ENBIP_META, ENBIP_PREFIX, DataRoot
from server.errors import BadArgument, NotFound, ServerError
from server.pipelines.progress import CancelToken, Progress, check
from server.pipelines.train_seg import aside

MIN_BASIS, MAX_BASIS = 2, 60
GOOD, ALL, RECORDED, LATEST = "good", "all", "recorded", "latest"


@dataclass(frozen=True)
class TrainEnbipConfig:
    """Options of one enBIP fit (checked once, on construction).

    Attributes:
        sessions: `good` (demos labelled good), `all` (every demo, bad ones included) or a
            tuple of session ids.
        seg_model: Segmentation model whose masks of the recorded frames give the image states
            ξ: an id, a folder or `latest` (the newest); None or `recorded` uses the ξ stored
            with the sessions.
        n_basis: B, Gaussian basis functions per dimension (paper: 15).

    Raises:
        BadArgument: a value out of range, with what is allowed.
    """

    sessions: str | tuple[str, ...] = GOOD
    seg_model: str | None = LATEST
    n_basis: int = 15

    def __post_init__(self) -> None:
        if isinstance(self.sessions, str):
            if self.sessions not in (GOOD, ALL):
                raise BadArgument(
                    f"sessions must be good, all or a list of session ids, got {self.sessions!r}"
                )
        else:
            ids = tuple(str(s).strip() for s in self.sessions if str(s).strip())
            if not ids:
                raise BadArgument("give good, all or at least one session id to train on")
            object.__setattr__(self, "sessions", ids)
        if self.seg_model in ("", RECORDED):
            object.__setattr__(self, "seg_model", None)
        if int(self.n_basis) != self.n_basis or not MIN_BASIS <= self.n_basis <= MAX_BASIS:
            raise BadArgument(
                f"the number of basis functions must be a whole number from {MIN_BASIS} to "
                f"{MAX_BASIS} (the paper uses 15), got {self.n_basis}"
            )

    @property
    def include_bad(self) -> bool:
        """Whether demos labelled bad are trained on (`all`, or when named by id)."""
        return self.sessions != GOOD


def select_sessions(root: DataRoot, sessions: str | tuple[str, ...]) -> list[Path]:
    """The demo session files of `sessions` (good | all | ids); reading only, nothing moved.

    Raises:
        BadArgument: an unknown session id.
    """
    from server.sessions.library import SessionLibrary

    lib = SessionLibrary(root.path)
    if isinstance(sessions, str):
        entries = [e for e in lib.list().sessions if str(e.info.kind) == "demo"]
        if sessions == GOOD:
            entries = [e for e in entries if str(e.info.outcome) == "good"]
        return [e.path for e in entries]
    try:
        return [lib.find(i) for i in sessions]
    except ServerError as exc:
        raise BadArgument(str(exc)) from None


def resolve_seg_model(root: DataRoot, seg_model: str | None) -> Path | None:
    """The segmentation model folder for the image states (None: the recorded ξ).

    Raises:
        BadArgument: no such model.
    """
    if seg_model is None:
        return None
    try:
        return root.seg_model(seg_model)
    except NotFound as exc:
        raise BadArgument(
            f"{exc}; or train on the image states recorded with the sessions"
        ) from None


def train_enbip(
    root: DataRoot,
    config: TrainEnbipConfig,
    *,
    progress: Progress | None = None,
    cancel: CancelToken | None = None,
) -> dict[str, Any]:
    """Fit and store an enBIP model; returns what was stored (the model's `meta.json`).

    Raises:
        BadArgument: no sessions, no segmentation model, or a fit that fails.
        Cancelled: `cancel` was set (nothing is stored).
    """
    from learner.enbip import EnBIP
    from learner.errors import LearnerError
    from server.pipelines.demos import demo_set

    root = root if isinstance(root, DataRoot) else DataRoot(root)
    report = progress or (lambda fraction, message: None)
    report(0.0, "selecting demo sessions")
    paths = select_sessions(root, config.sessions)
    if not paths:
        raise BadArgument(
            f"no demo sessions ({config.sessions}) under {root.sessions}: record some, or "
            "generate scripted ones (`liverscan demos generate --count 50`)"
        )
    seg_path = resolve_seg_model(root, config.seg_model)
    check(cancel)
    report(
        0.05,
        f"loading {len(paths)} demo sessions"
        + (f", segmenting with {seg_path.name}" if seg_path else ""),
    )
    t0 = time.perf_counter()
    try:
        ds = demo_set(paths, segmenter=seg_path, include_bad=config.include_bad)
    except (ServerError, LearnerError) as exc:
        raise BadArgument(str(exc)) from None
    load_s = time.perf_counter() - t0
    check(cancel)
    meta: dict[str, Any] = {
        **ds.metadata(),
        "body": "flange",
        "seg_model": seg_path.name if seg_path else None,
        "n_basis": config.n_basis,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    report(0.8, f"fitting enBIP on {len(ds.states)} demos (B = {config.n_basis})")
    t1 = time.perf_counter()
    try:
        model = EnBIP.fit(list(ds.states), n_basis=config.n_basis, metadata=meta)
    except LearnerError as exc:
        raise BadArgument(f"enBIP fit failed: {exc}") from None
    fit_s = time.perf_counter() - t1
    check(cancel)
    folder = root.new_model_dir(ENBIP_PREFIX)
    record = {
        "id": folder.name,
        "path": str(folder),
        "n_demos": model.n_demos,
        "state_dim": model.state_dim,
        "n_basis": config.n_basis,
        "mean_length": float(model.lengths.mean()),
        "load_s": load_s,
        "fit_s": fit_s,
        **{k: v for k, v in meta.items() if k not in ("ticks",)},
    }
    part = aside(folder)
    try:
        part.mkdir(parents=True)
        model.save(part / ENBIP_FILE)
        (part / ENBIP_META).write_text(json.dumps(record, indent=2))
        part.rename(folder)
    finally:
        shutil.rmtree(part, ignore_errors=True)
    report(1.0, f"stored {folder.name}")
    return record
