"""Autonomous scans in the studio: one at a time, stepped tick by tick on the sim thread.

The scan itself (S1 then S2, Algorithm 1) is `pipelines.scan_runner`; this module wraps it as a
`TickController`, keeps the live status, the plot history and the plan the scene draws (S1
search path, enBIP's predicted future path), and stores each scan's report under
`<data>/scans/<id>.json` (the same keys as `liverscan scan --json`). An emergency stop ends the
scan at once, without retracting, and keeps its recording with outcome `emergency_stop`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import secrets
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from server.dataroot import DataRoot
from server.pipelines.progress import CancelToken
from server.studio.errors import Conflict, NotFound, Unavailable
from server.studio.ids import check_id
from server.studio.plan import ScanPlan, read_plan
from server.studio.simloop import ExclusiveAborted, SimLoop

if TYPE_CHECKING:
    from server.pipelines.scan_config import ScanRunConfig

log = logging.getLogger(__name__)

HISTORY_TICKS = 400  # 20 s of plot history at 20 Hz
ESTOP_MESSAGE = "emergency stop: the arm stopped where it was"
SHUTDOWN = ("interrupted", "the studio shut down during the scan")
TRUTH_MASKS = "truth"  # ground-truth masks, no network (server.pipelines.scan_config.TRUTH_MASKS)
PLAN_EVERY_TICKS = 4  # the scene's S1 path and enBIP prediction refresh at 5 Hz
PLAN_POINTS = 25  # points along the predicted future path
PLAN_MEMBERS = 8  # ensemble members drawn as the prediction's spread


@dataclass(frozen=True)
class ScanOptions:
    """What the Scan panel and `POST /api/scans` choose (the scan command's options).

    Attributes:
        model: enBIP model id ('' = the newest).
        placement: phantom placement `A`, `B` or `x_m,y_m,yaw_deg`.
        strategy: observation strategy A–D (Sec. 3.3.2).
        breathing_mm: respiratory motion amplitude of the organs.
        seed: seed of the rig and the policy.
        seg_model: segmentation model id ('' = the one the enBIP model was trained with, else
            the newest; `truth` = the simulator's ground-truth masks, no network).
        method: the S2 policy, `enbip` or a baseline fitted on the model's demos (`promp`,
            `dmp`, `gmr`, `replay`; `server.pipelines.baselines`).
    """

    model: str = ""
    placement: str = "A"
    strategy: str = "A"
    breathing_mm: float = 0.0
    seed: int = 0
    seg_model: str = ""
    method: str = "enbip"

    def validated(self) -> ScanOptions:
        """Self with the strategy upper-cased, or raise BadRequest naming the bad option (the
        scan's own checks: `pipelines.scan_runner.ScanRunConfig`)."""
        if self.model:
            check_id(self.model, what="model id")
        if self.seg_model and self.seg_model != TRUTH_MASKS:
            check_id(self.seg_model, what="segmentation model id")
        config = self.run_config()
        return ScanOptions(
            model=self.model,
            placement=self.placement,
            strategy=config.strategy,
            breathing_mm=float(self.breathing_mm),
            seed=int(self.seed),
            seg_model=self.seg_model,
            method=config.method,
        )

    def run_config(self) -> ScanRunConfig:
        """These options as the scan runner's configuration.

        Raises:
            BadRequest: a bad option, named in words.
        """
        # imported here: the scan runner loads numba and OpenCV, which the studio's other
        # modes never need
        from server.pipelines.scan_config import ScanRunConfig

        return ScanRunConfig(
            model=self.model or "latest",
            strategy=self.strategy,
            placement=self.placement,
            breathing_mm=self.breathing_mm,
            seed=self.seed,
            seg_model=self.seg_model or None,
            method=self.method,
        )


def status_from_report(obs: Any, report: Any) -> dict[str, Any]:
    """Live status of one scan tick from the policy's `TickReport`."""
    stage = getattr(report, "stage", "")
    return {
        "t_s": float(obs.t_s),
        "stage": str(getattr(stage, "value", stage)),
        "phase": _f(getattr(report, "phase", math.nan)),
        "phase_velocity": _f(getattr(report, "phase_velocity", math.nan)),
        "xi_error": _f(getattr(report, "xi_error", math.nan)),
        "waypoint": int(getattr(report, "waypoint", -1)),
        "force_n": float(np.asarray(obs.wrench_filtered)[2]),
        "message": str(getattr(report, "message", "") or ""),
    }


def _f(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


class ScanManager:
    """Starts, stops and remembers scans.

    A scan is `pipelines.scan_runner.run_scan` (the same code as `liverscan scan`) on the loop's
    own rig: the loop hands itself over for the scan's duration (`SimLoop.run_exclusive`), and
    `run_scan`'s per-tick callback publishes each tick, paces it to real time and serves the
    UI's and the API's calls in between.

    Args:
        loop: the run loop.
        data_root: the data folder (models/, calibration/, sessions/; reports go to scans/).
    """

    def __init__(self, loop: SimLoop, data_root: Path) -> None:
        self.loop = loop
        self.data_root = Path(data_root)
        self.folder = DataRoot(data_root).scans
        self.history: deque[dict[str, Any]] = deque(maxlen=HISTORY_TICKS)
        self.trail: deque[tuple[str, np.ndarray]] = deque(maxlen=4000)  # (stage, (3,) command)
        self.current: dict[str, Any] | None = None
        self.last: dict[str, Any] = {}
        self.plan = ScanPlan()  # replaced whole (sim thread), read by the UI thread
        self.policy: Any = None  # the running scan's policy (read it on the sim thread only)
        self._mean_path: tuple[Any, Any] | None = None  # (enBIP model, its MeanPathProgress)
        self._cancel = CancelToken()
        self._estop = False
        self._lock = threading.Lock()
        self._on_end: list[Callable[[dict[str, Any]], None]] = []

    @property
    def running(self) -> bool:
        """Whether a scan is driving the arm."""
        return self.current is not None and self.current["state"] == "running"

    def on_end(self, fn: Callable[[dict[str, Any]], None]) -> None:
        """Call `fn(scan_record)` when a scan ends."""
        self._on_end.append(fn)

    def start(self, options: ScanOptions) -> dict[str, Any]:
        """Start a scan with these options.

        Raises:
            Conflict: a scan is running.  BadRequest: bad options.  Unavailable: no model yet.
        """
        opts = options.validated()
        from server.pipelines import scan_runner

        with self._lock:
            if self.running:
                raise Conflict("a scan is already running: stop it first")
            config = opts.run_config()
            try:  # fail now, in plain words, rather than at the end of a background run
                model_dir = DataRoot(self.data_root).enbip_model(config.model)
            except NotFound as exc:
                raise Unavailable(str(exc)) from None
            if config.method != "enbip":  # fit (first time) or load it here, not on the loop
                from server.pipelines.baselines import load_or_fit_baseline

                load_or_fit_baseline(DataRoot(self.data_root), model_dir, config.method)
            try:  # the segmentation process loads its model here (~3 s once), not mid-scan
                scan_runner.prepare_segmenter(self.data_root, config)
            except (NotFound, scan_runner.ScanSetupError) as exc:
                # the scan reports it as its setup failure, in the same words as `scan`
                log.info("segmentation not prepared before the scan: %s", exc)
            if config.method == "enbip":
                try:  # the step kernel's first load (~0.7 s) here too, not in a loop tick
                    scan_runner.prepare_step_kernel(self.data_root, config)
                except Exception as exc:  # a warm-up only: the scan reports a bad model itself
                    log.info("enBIP step not prepared before the scan: %s", exc)
            scan_id = f"{datetime.now(UTC):%Y%m%d-%H%M%S}-scan-{secrets.token_hex(2)}"
            record: dict[str, Any] = {
                "id": scan_id,
                "options": asdict(opts),
                "started_at": datetime.now(UTC).isoformat(timespec="seconds"),
                "state": "running",
                "outcome": None,
                "message": "",
                "report": None,
            }
            self.history.clear()
            self.trail.clear()
            self.last = {}
            self.plan = ScanPlan(version=self.plan.version + 1)
            self.policy = None
            self._cancel = CancelToken()
            self._estop = False
            self.current = record

            def scan(rig: Any, hook: Callable[[Any, dict[str, Any]], None]) -> Any:
                wanted = {
                    "placement": opts.placement,
                    "seed": opts.seed,
                    "breathing_amplitude_mm": opts.breathing_mm,
                }
                current = self.loop.rig_options
                if any(
                    current.get(k, "A" if k == "placement" else 0) != v for k, v in wanted.items()
                ):
                    self.loop.rebuild(**wanted)
                    rig = self.loop.rig
                rig.set_admittance(False)

                def on_tick(obs: Any, report: Any) -> None:
                    status = status_from_report(obs, report)
                    status.update(self._progress(obs, status["phase"]))
                    self.last = status
                    self.history.append(status)
                    command = getattr(report, "command", None)
                    if command is not None:
                        self.trail.append((status["stage"], np.asarray(command)[:3, 3].copy()))
                    tick = int(getattr(report, "tick", 0))
                    if self.policy is not None and tick % PLAN_EVERY_TICKS == 0:
                        self._read_plan()
                    live = dict(status)
                    mask = getattr(report, "mask", None)
                    if mask is not None:
                        live["mask"] = mask
                    try:
                        hook(obs, live)
                    except ExclusiveAborted:  # end now, keep the recording (run_scan)
                        why = ("emergency_stop", ESTOP_MESSAGE) if self._estop else SHUTDOWN
                        raise scan_runner.ScanInterrupted(*why) from None

                def on_setup_tick(obs: Any) -> None:
                    status = status_from_report(obs, None)
                    status.update(stage="setup", message="moving to the start pose")
                    try:
                        hook(obs, status)
                    except ExclusiveAborted:  # ends before the policy commands anything
                        why = ("emergency_stop", ESTOP_MESSAGE) if self._estop else SHUTDOWN
                        raise scan_runner.ScanInterrupted(*why) from None

                def on_policy(policy: Any) -> None:
                    self.policy = policy

                return scan_runner.run_scan(
                    self.data_root,
                    config,
                    rig=rig,
                    hooks=scan_runner.ScanHooks(
                        on_tick=on_tick, on_policy=on_policy, on_setup_tick=on_setup_tick
                    ),
                    cancel=self._cancel,
                )

            future = self.loop.run_exclusive("scan", scan)
            future.add_done_callback(self._scan_done)
            return dict(record)

    def _progress(self, obs: Any, phase: float) -> dict[str, float]:
        """S2's progress along the demos' mean path (sim thread): ``progress`` is the arc-length
        fraction at the estimated phase φ̄, ``true_progress`` the one nearest to the probe
        (`learner.scan.progress`; their gap is the scan report's ``phase_error``). NaN outside
        S2."""
        im = getattr(self.policy, "imitation", None)
        if im is None or not math.isfinite(phase):
            return {"progress": math.nan, "true_progress": math.nan}
        enbip = self.policy.model.enbip
        if self._mean_path is None or self._mean_path[0] is not enbip:
            from learner.scan.progress import MeanPathProgress

            self._mean_path = (enbip, MeanPathProgress(enbip))
        path = self._mean_path[1]
        p_W = im.state(np.zeros(6), obs.T_base_probe)[6:9]
        return {
            "progress": float(path.of_phase(phase)),
            "true_progress": float(path.of_position(p_W)),
        }

    def _read_plan(self) -> None:
        """Refresh the scene's view of the plan (sim thread, at 5 Hz)."""
        try:
            self.plan = read_plan(
                self.policy, self.plan, n_points=PLAN_POINTS, n_members=PLAN_MEMBERS
            )
        except Exception:  # the drawing is display only: it must never stop the scan
            log.exception("reading the scan plan failed")

    def stop(self) -> dict[str, Any]:
        """Ask the running scan to stop (it retracts, then ends with outcome `stopped`)."""
        if not self.running:
            raise Conflict("no scan is running")
        self._cancel.cancel()
        return self.status()

    def emergency_stop(self) -> None:
        """Abort the scan at its next tick without retracting (sim thread); its recording is
        kept, with outcome `emergency_stop`."""
        if self.running:
            self._estop = True
            self.loop.abort_exclusive()

    def _scan_done(self, future: Any) -> None:
        from server.pipelines.scan_runner import ScanInterrupted

        self.policy = None
        try:
            report = future.result()
            result = report.to_json() if hasattr(report, "to_json") else dict(report)
        except (ExclusiveAborted, ScanInterrupted) as exc:  # stopped before run_scan recorded
            outcome = getattr(exc, "outcome", "emergency_stop" if self._estop else "interrupted")
            result = {"outcome": outcome, "message": str(exc)}
        except Exception as exc:  # a setup failure (no segmenter, calibration): say so
            result = {"outcome": "error", "message": f"{type(exc).__name__}: {exc}"}
        self._finish(result)

    def status(self) -> dict[str, Any]:
        """The current (or last) scan: state, options and the latest tick status."""
        if self.current is None:
            return {"state": "idle"}
        out = {k: v for k, v in self.current.items() if k != "report"}
        if self.running:
            out["live"] = _plain(self.last)
        return out

    def get(self, scan_id: str) -> dict[str, Any]:
        """A finished (or the running) scan's record with its report."""
        check_id(scan_id, what="scan id")
        if self.current is not None and self.current["id"] == scan_id:
            return _plain(dict(self.current))
        path = self.folder / f"{scan_id}.json"
        if not path.is_file():
            raise NotFound(f"no scan {scan_id!r}: list scans with GET /api/scans")
        return json.loads(path.read_text())

    def list(self) -> list[dict[str, Any]]:
        """Every stored scan record (newest first), without the reports."""
        out = []
        paths = sorted(
            self.folder.glob("*.json"), key=lambda p: (p.stat().st_mtime_ns, p.name), reverse=True
        )
        for path in paths:
            try:
                rec = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            rec.pop("report", None)
            out.append(rec)
        return out

    def _finish(self, result: dict[str, Any]) -> None:
        rec = self.current
        if rec is None:
            return
        done = {
            **rec,
            "outcome": str(result.get("outcome", "stopped")),
            "message": str(result.get("message", "")),
            "report": _plain(result),
            "session": str(result.get("session", "")),
            "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "state": "finished",
        }
        # the record is on disk (whole: written aside, then renamed) before the scan reads as
        # finished, so whoever sees `running` turn false finds it in `list()`
        path = self.folder / f"{rec['id']}.json"
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            part = path.with_suffix(".json.part")
            part.write_text(json.dumps(done, indent=1))
            os.replace(part, path)
        except OSError:
            log.exception("could not store the scan record %s", path)
        rec.update(done)
        for fn in list(self._on_end):
            try:
                fn(dict(rec))
            except Exception:
                pass


def _plain(value: Any) -> Any:
    """JSON-safe copy: arrays to lists, NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str | int | bool) or value is None:
        return value
    return str(value)
