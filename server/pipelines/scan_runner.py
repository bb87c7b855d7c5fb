"""Run one autonomous scan on a simulated rig, recorded as a session (the studio calls this too).

`run_scan` composes the lab (`sim`) and the policy (`learner.scan`): it reuses (or runs) the
hand-eye calibration, loads the enBIP and segmentation models, moves the arm to a seeded start
pose near home, steps :class:`learner.scan.ScanPolicy` until it is done and records every tick
(kind=scan, source=autonomous) with stage, phase, phase velocity, ξ error and commands. What a
scan is asked to do (`ScanRunConfig`), its hooks and the rig it needs are in
`server.pipelines.scan_config`.

Success criterion (documented here, used by `liverscan scan` and `liverscan evaluate scan`),
reported as its two parts `phase_done` and `plane_reached` (`success_parts`):
the policy reached φ ≥ 0.98 in S2 without any stop, and the probe pose at that moment is within
`PLANE_TOL_MM` of the simulator's ground-truth left-lobe longitudinal standard plane pose
(`Phantom.standard_plane_base`, face centre pressed in at the working force) and within
`PLANE_TOL_DEG` of its orientation. Plane errors are figures against simulator truth and are
never given to the policy.
"""

from __future__ import annotations

import atexit
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from learner.enbip import EnBIP
from learner.rig import RigObservation
from learner.rotations import pose_error, quat_from_matrix
from learner.scan import (
    HandEyeCalibration,
    MarkerSpec,
    Outcome,
    ScanModel,
    ScanPolicy,
    ScanResult,
    Stage,
    Strategy,
    TickReport,
    calibrate,
    calibration_poses,
)
from learner.scan.progress import MeanPathProgress
from server.dataroot import CALIBRATION_FILE, ENBIP_FILE, ENBIP_META, ENBIP_PREFIX, DataRoot
from server.errors import RecorderError
from server.pipelines.progress import CancelToken, Progress
from server.pipelines.scan_config import (
    CLEAR_VIEW_M,
    STRATEGIES,
    TRUTH_MASKS,
    ScanHooks,
    ScanInterrupted,
    ScanObservation,
    ScanRig,
    ScanRunConfig,
    ScanSetupError,
    Segment,
    as_root,
    check_placement,
)

PLANE_TOL_MM = 3.0
PLANE_TOL_DEG = 3.0
START_JITTER_M = 0.015  # seeded offset of the start pose from home, per axis
FIG7_PHASES = (0.2, 0.4, 0.6, 0.8)
PROGRESS_EVERY_TICKS = 20  # one progress report per second of scan time

# ---- models ----------------------------------------------------------------------------------


def enbip_dirs(data_root: DataRoot | str | Path) -> list[Path]:
    """Trained enBIP model folders, oldest first (`DataRoot.enbip_models`)."""
    return as_root(data_root).enbip_models()


def load_scan_model(folder: Path) -> tuple[ScanModel, dict[str, Any]]:
    """The scan model in `folder` and its metadata JSON."""
    model = ScanModel.from_enbip(EnBIP.load(folder / ENBIP_FILE))
    meta_path = folder / ENBIP_META
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    return model, meta


def truth_masks(rig: ScanRig) -> Segment:
    """The simulator's ground-truth liver mask of the current frame, in place of a network.

    An oracle for evaluating the policy apart from segmentation (segmentation model `truth`);
    a real probe has no such mask.
    """
    return lambda frame: rig.observe().liver_mask_truth


def load_segmenter(
    data_root: DataRoot | str | Path, seg_model: str | None, *, threads: int = 1
) -> tuple[Segment, str]:
    """`(segment, id)` for a segmentation model id/folder, or the newest one for None/latest.

    `threads` are torch's: one by default, since two oversubscribe the cores beside the sim and
    UI threads of the studio (see `liverscan bench seg`); a headless scan may use two.

    Raises:
        NotFound: no such model.  ScanSetupError: the model cannot be loaded.
    """
    from learner.seg.infer import Segmenter, SegModelError

    path = as_root(data_root).seg_model(seg_model)
    try:
        seg = Segmenter.load(path, threads=threads)
    except SegModelError as exc:
        raise ScanSetupError(str(exc)) from None
    return seg.predict, path.name


_WORKERS: dict[tuple[str, int], Any] = {}  # the segmentation process kept between scans
_WORKERS_LOCK = threading.Lock()


def segmenter_process(model_dir: Path, *, threads: int = 1) -> Any:
    """The segmentation network in a child process (`learner.seg.worker.SegWorker`), kept for
    the next scan: the scan policy hands it each frame and the network runs while the rig
    advances. One at a time: another model (or a dead process) replaces it.

    Raises:
        ScanSetupError: the process cannot be started.
    """
    from learner.seg.worker import SegWorker, SegWorkerError

    key = (str(Path(model_dir).resolve()), int(threads))
    with _WORKERS_LOCK:
        worker = _WORKERS.get(key)
        if worker is not None and worker.alive:
            return worker
        if not _WORKERS:
            atexit.register(close_segmenter_processes)
        for other in _WORKERS.values():
            other.close()
        _WORKERS.clear()
        try:
            worker = SegWorker(model_dir, threads=threads)
        except SegWorkerError as exc:
            raise ScanSetupError(str(exc)) from None
        _WORKERS[key] = worker
        return worker


def close_segmenter_processes() -> None:
    """End the kept segmentation process (at exit, or to free its memory)."""
    with _WORKERS_LOCK:
        for worker in _WORKERS.values():
            worker.close()
        _WORKERS.clear()


def prepare_segmenter(root: DataRoot | str | Path, config: ScanRunConfig) -> None:
    """Start the segmentation process of a scan about to run and wait until its model is
    loaded (~3 s the first time), so that the scan's loop does not wait for it mid-scan.

    Raises:
        NotFound: no such model.  ScanSetupError: it cannot be loaded.
    """
    from learner.seg.worker import SegWorkerError

    if config.seg_model == TRUTH_MASKS:
        return
    data = as_root(root)
    meta: dict[str, Any] = {}
    if not config.seg_model:
        try:
            meta = json.loads((data.enbip_model(config.model) / ENBIP_META).read_text())
        except (OSError, ValueError):
            meta = {}
    path = scan_seg_model(data, config.seg_model, meta)
    try:
        segmenter_process(path, threads=config.seg_threads).wait_ready()
    except SegWorkerError as exc:
        raise ScanSetupError(str(exc)) from None


def prepare_step_kernel(root: DataRoot | str | Path, config: ScanRunConfig) -> None:
    """Load the scan model and run one enBIP step, so that the step's compiled kernel (numba's
    on-disk cache, ~0.7 s the first time in a process) is loaded before the scan is handed to
    a real-time loop, where it would stall a tick.

    Raises:
        NotFound: no such model; whatever loading it raises (the scan reports it the same).
    """
    model, _ = load_scan_model(as_root(root).enbip_model(config.model))
    model.enbip.start(rng=0).step(np.zeros(model.enbip.n_dims))


def scan_seg_model(data: DataRoot, seg_model: str | None, enbip_meta: Any) -> Path:
    """The segmentation model folder of a scan: the one asked for, else the one the enBIP
    model was trained with, else the newest.

    Raises:
        NotFound: no such model.
    """
    trained = enbip_meta.get("seg_model") if isinstance(enbip_meta, dict) else None
    return data.seg_model(seg_model or trained)


# ---- hand-eye calibration ----------------------------------------------------------------------


def calibration_path(data_root: DataRoot | str | Path) -> Path:
    """The stored hand-eye calibration file (`DataRoot.calibration`)."""
    return as_root(data_root).calibration


def run_calibration(rig: ScanRig, *, seed: int = 0, n_poses: int = 30) -> HandEyeCalibration:
    """Eye-to-hand calibration on a SimRig: mount the flange marker, visit poses, solve AX = XB.

    Raises:
        ScanSetupError: `rig` is not the simulated lab (the marker is a simulated body).
    """
    from sim.calib_target import CalibrationTarget
    from sim.rig import SimRig

    if not isinstance(rig, SimRig):
        raise ScanSetupError(
            "no stored hand-eye calibration, and this rig cannot run one: calibrate on the "
            "simulated lab first"
        )
    target = CalibrationTarget(rig)
    try:
        R0 = rig.observe().T_base_probe[:3, :3]
        poses = calibration_poses(
            np.array([0.0, 0.30, 0.06]),
            R0,
            n=n_poses,
            spread_m=0.07,
            tilt_deg=20.0,
            rng=np.random.default_rng(seed),
        )
        return calibrate(target, poses, spec=MarkerSpec(target.marker_id, target.side_m))
    finally:
        target.remove()


def load_or_calibrate(
    data_root: DataRoot | str | Path, rig: ScanRig, *, recalibrate: bool = False, seed: int = 0
) -> tuple[HandEyeCalibration, dict[str, Any]]:
    """Reuse the stored calibration (`DataRoot.calibration`), or calibrate now and store it.

    Returns:
        The calibration and its record (with the error against simulator truth, a report
        figure only).
    """
    path = as_root(data_root).calibration
    if path.is_file() and not recalibrate:
        record = json.loads(path.read_text())
        return HandEyeCalibration.from_json(record), record
    t0 = time.perf_counter()
    cal = run_calibration(rig, seed=seed)
    err_mm, err_deg = pose_error(cal.T_base_camera, rig.T_base_camera_truth)
    record = {
        **cal.to_json(),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "seed": seed,
        "wall_s": time.perf_counter() - t0,
        "truth_error_mm": err_mm,
        "truth_error_deg": err_deg,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(path)
    return cal, record


# ---- the scan ----------------------------------------------------------------------------------


@dataclass
class ScanTrace:
    """Per-tick series of one scan (for figures; not part of the JSON report)."""

    t_s: list[float] = field(default_factory=list)
    stage: list[str] = field(default_factory=list)
    phase: list[float] = field(default_factory=list)
    phase_velocity: list[float] = field(default_factory=list)
    force_n: list[float] = field(default_factory=list)
    position_m: list[np.ndarray] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)  # y (12,) in S2, NaN elsewhere
    xi_error: list[float] = field(default_factory=list)
    predicted_z: dict[float, np.ndarray] = field(default_factory=dict)  # Fig. 7


@dataclass(frozen=True)
class ScanReport:
    """What `liverscan scan --json` prints (see the module docstring for `success`)."""

    success: bool
    outcome: str
    message: str
    strategy: str
    placement: str
    seed: int
    breathing_mm: float
    model: str
    seg_model: str
    stage_switch_tick: int
    switch_waypoint: int
    inference_steps: int
    final_phase: float
    final_position_m: list[float]
    final_wxyz: list[float]
    plane_error_mm: float
    plane_error_deg: float
    force_steady_mean_n: float  # S2 in contact after its first second (the "steady")
    force_steady_std_n: float
    force_max_n: float  # filtered force, every tick of the scan
    force_s2_mean_n: float
    force_s2_std_n: float
    enbip_step_ms_mean: float
    enbip_step_ms_std: float
    enbip_step_ms_median: float
    duration_s: float
    wall_s: float
    realtime_factor: float
    ticks: int
    retracted: bool
    calibration_error_mm: float
    calibration_error_deg: float
    session: str
    # The plane error split, S2's steady force and the force step at the switch.
    plane_error_axial_mm: float = math.nan  # along the plane pose's probe axis, + deeper
    plane_error_lateral_mm: float = math.nan  # across the skin (perpendicular to that axis)
    force_s2_steady_mean_n: float = math.nan  # = force_steady_mean_n (kept for old readers)
    force_s2_steady_std_n: float = math.nan
    force_s1_steady_mean_n: float = math.nan  # S1 in contact after its first second
    force_s1_steady_std_n: float = math.nan
    force_switch_step_n: float = math.nan  # max |F - F(switch)| over the 2 s after the switch
    force_target_n: float = math.nan  # F_d
    trace: ScanTrace | None = field(default=None, repr=False, compare=False)
    # The two parts of `success`: which one failed when a scan fails.
    phase_done: bool = False
    plane_reached: bool = False
    # |s(φ̄) − s(probe)| along the demos' mean path, mean over S2 and at its last tick (#13).
    phase_error_mean: float = math.nan
    phase_error_final: float = math.nan
    method: str = "enbip"  # the S2 policy (`server.pipelines.baselines.METHODS`)
    # S1 never met Eq. (1) on its path and S2 started at the path's best waypoint
    # (`ScanConfig.e_fallback`)
    switch_fallback: bool = False

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("trace", None)
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()
        }


def _nonfinite(v: Any) -> bool:
    return isinstance(v, float) and not math.isfinite(v)


_SCAN_STAGE_NAMES = {Stage.S1: "S1", Stage.S2: "S2", Stage.DONE: "done"}


def _move_to_start(
    rig: ScanRig,
    rng: np.random.Generator,
    *,
    max_ticks: int = 80,
    on_tick: Callable[[ScanObservation], None] | None = None,
) -> None:
    """A seeded start pose near home (runs differ in where the arm starts). `on_tick(obs)`
    after every tick (a live caller paces and shows them; it may raise `ScanInterrupted`)."""
    T = rig.observe().T_base_probe.copy()
    T[:3, 3] += rng.uniform(-START_JITTER_M, START_JITTER_M, 3)
    rig.command_pose(T)
    for _ in range(max_ticks):
        obs = rig.tick()
        if on_tick is not None:
            on_tick(obs)
        if np.linalg.norm(obs.T_base_probe[:3, 3] - T[:3, 3]) < 1e-3:
            break


def _fraction(policy: ScanPolicy, report: TickReport) -> float:
    """A rough share of the scan done: S1 by waypoint to one half, S2 by phase to the end."""
    if report.stage is Stage.S2 and math.isfinite(report.phase):
        return 0.5 + 0.5 * min(max(report.phase, 0.0), 1.0)
    if report.stage is Stage.S1 and policy.path is not None and report.waypoint >= 0:
        return 0.1 + 0.4 * min(report.waypoint / max(len(policy.path), 1), 1.0)
    return 1.0 if report.stage is Stage.DONE else 0.05


def run_scan(
    root: DataRoot | str | Path,
    config: ScanRunConfig | None = None,
    *,
    rig: ScanRig | None = None,
    hooks: ScanHooks | None = None,
    progress: Progress | None = None,
    cancel: CancelToken | None = None,
) -> ScanReport:
    """Run one full autonomous scan and report it.

    Args:
        root: the data folder (models/, calibration/, sessions/).
        config: what to scan (default: `ScanRunConfig()`).
        rig: an existing rig to scan with (the studio's; it is not closed, and its placement,
            seed and breathing are used as they are); None builds a fresh `SimRig`.
        hooks: live callbacks and stand-ins (see `ScanHooks`).
        progress: `(fraction, message)` about once per second of scan time.
        cancel: a set token stops the scan gracefully at its next tick (the probe retracts,
            outcome `stopped`) and the report is returned, e.g. the studio's Stop button.

    Raises:
        NotFound: a missing model.  ScanSetupError: a model that cannot be loaded, or no
        calibration on a rig that cannot run one.
    """
    from server.sessions import (
        LandmarkSource,
        MaskSource,
        SessionKind,
        SessionSource,
    )
    from server.sessions import Outcome as SessionOutcome
    from server.sessions.recorder import CameraFrame, Recorder
    from sim.rig import SimRig

    opts = config or ScanRunConfig()
    hooks = hooks or ScanHooks()
    data = as_root(root)
    strat = Strategy(opts.strategy)
    model_dir = data.enbip_model(opts.model)
    scan_model, meta = load_scan_model(model_dir)
    segment: Segment | None = None
    seg_id = "custom"
    segmenter_factory = hooks.segmenter_factory
    if segmenter_factory is None and opts.seg_model == TRUTH_MASKS:
        segmenter_factory = truth_masks
        seg_id = TRUTH_MASKS
    if segmenter_factory is None:
        seg_path = scan_seg_model(data, opts.seg_model, meta)
        worker = segmenter_process(seg_path, threads=opts.seg_threads)
        if not worker.ready:  # loaded here too, so that a bad model is refused before the arm moves
            load_segmenter(data, str(seg_path), threads=opts.seg_threads)
        segment, seg_id = worker, seg_path.name
    cfg = opts.scan_config()
    from server.pipelines.baselines import imitation_factory_for

    s2_factory = imitation_factory_for(data, model_dir, opts.method)  # None: enBIP
    rng = np.random.default_rng(np.random.SeedSequence([opts.seed, 7]))
    own_rig = rig is None
    if rig is None:
        rig = SimRig(
            opts.placement,
            seed=opts.seed,
            breathing_amplitude_mm=opts.breathing_mm,
            breathing_period_s=opts.breathing_period_s,
            admittance=opts.admittance_config(),
        )
    # Compile / load the enBIP step kernel now, so the scan's per-step times are honest.
    scan_model.enbip.start(rng=0).step(np.zeros(scan_model.enbip.n_dims))
    if segmenter_factory is not None:
        segment = segmenter_factory(rig)
    assert segment is not None
    rec = None
    policy: ScanPolicy | None = None
    try:
        cal, _ = load_or_calibrate(data, rig, recalibrate=opts.recalibrate, seed=0)
        cal_mm, cal_deg = pose_error(cal.T_base_camera, rig.T_base_camera_truth)
        interrupted: ScanInterrupted | None = None
        try:
            _move_to_start(rig, rng, on_tick=hooks.on_setup_tick)
        except ScanInterrupted as stop:  # e.g. the emergency stop: the policy never commands
            interrupted = stop
        policy = ScanPolicy(
            rig,
            scan_model,
            segment,
            cal.T_base_camera,
            config=cfg,
            rng=rng,
            imitation_factory=s2_factory,
        )
        if hooks.on_policy is not None:
            hooks.on_policy(policy)
        if opts.record and interrupted is None:
            pl = rig.phantom.placement
            rec = Recorder.start(
                data.path,
                kind=SessionKind.SCAN,
                source=SessionSource.AUTONOMOUS,
                operator="autonomous",
                notes=f"method {opts.method}, strategy {strat.value}",
                method=opts.method,
                placement=pl.name,
                phantom=rig.phantom.params(),
                model_ids=(model_dir.name, seg_id),
                seed=opts.seed,
                mask_source=MaskSource.TRUTH if seg_id == TRUTH_MASKS else MaskSource.SEGMENTATION,
                drop_when_busy=False,
                durable=False,
            )
        trace = ScanTrace()
        s2_phase: list[float] = []  # φ̄ and the body position in W of every S2 tick (#13)
        s2_p_W: list[np.ndarray] = []
        forces: list[float] = []
        s1_forces: list[float] = []  # S1 and S2 ticks in contact
        s2_forces: list[float] = []
        t_start = rig.observe().t_s
        wall0 = time.perf_counter()
        landmarks_sent = False
        camera_sent = None  # the DETECT frame recorded (the one its markers were looked for in)
        failed: Any = None  # a recorder whose writes failed (disk full), and why
        failure = ""
        obs = rig.observe()
        aligner = _MaskAligner()
        while interrupted is None:
            if cancel is not None and cancel.cancelled and not policy.done:
                policy.request_stop()
            report = policy.step(obs)
            force = float(obs.wrench_filtered[2])
            forces.append(force)
            if report.stage in (Stage.S1, Stage.S2) and obs.in_contact:
                (s2_forces if report.stage is Stage.S2 else s1_forces).append(force)
            if rec is not None:
                try:
                    frame = policy.detect_frame
                    if frame is not None and camera_sent is None:
                        rec.set_camera(
                            CameraFrame(frame.rgb, frame.depth_m, frame.K, cal.T_base_camera)
                        )
                        camera_sent = frame
                    if not landmarks_sent and policy.landmarks is not None:
                        rec.set_landmarks(policy.landmarks.base, source=LandmarkSource.ARUCO)
                        landmarks_sent = True
                    for sample in aligner.push(obs, report, _recorded_streams(policy, report, cfg)):
                        rec.on_tick(sample)
                except RecorderError as exc:  # disk full: the scan goes on, unrecorded
                    failed, failure, rec = rec, str(exc), None
            if opts.keep_trace:
                _trace_tick(trace, policy, obs, report)
            im = policy.imitation
            if report.stage is Stage.S2 and im is not None and math.isfinite(report.phase):
                s2_phase.append(report.phase)
                s2_p_W.append(im.state(np.zeros(6), obs.T_base_probe)[6:9])
            if hooks.on_tick is not None:
                try:
                    hooks.on_tick(obs, report)
                except ScanInterrupted as stop:
                    interrupted = stop
                    break
            if progress is not None and report.tick % PROGRESS_EVERY_TICKS == 0:
                note = f"{report.stage}: {report.message}" if report.message else str(report.stage)
                progress(_fraction(policy, report), note)
            if policy.done:
                break
            obs = rig.tick()
        if rec is not None:
            try:
                for sample in aligner.flush():
                    rec.on_tick(sample)
            except RecorderError as exc:
                failed, failure, rec = rec, str(exc), None
        wall = time.perf_counter() - wall0
        duration = float(obs.t_s - t_start)
        result = policy.result if interrupted is None else _interrupted_result(policy, obs)
        assert result is not None
        outcome = result.outcome.value if interrupted is None else interrupted.outcome
        message = result.message if interrupted is None else interrupted.message
        session = ""
        plane_mm, plane_deg = _plane_error(result, rig)
        phase_done, plane_reached = success_parts(result, plane_mm, plane_deg)
        success = phase_done and plane_reached
        if rec is not None:
            try:
                done = rec.finish(
                    outcome=SessionOutcome.GOOD if success else SessionOutcome.BAD,
                    notes=f"method {opts.method}, strategy {strat.value}; {outcome}: {message}",
                )
                session = str(done.path)
            except RecorderError as exc:  # the summary could not be written (disk full)
                failed, failure = rec, str(exc)
            rec = None
        if failed is not None:  # keep what was written before the failure
            session, note = _recover_recording(failed, failure)
            message = f"{message}; {note}"
        report_out = _report(
            result,
            success=success,
            strategy=strat.value,
            placement=rig.phantom.placement.name,
            seed=opts.seed,
            breathing_mm=opts.breathing_mm,
            model=model_dir.name,
            seg_model=seg_id,
            plane=(plane_mm, plane_deg),
            forces=forces,
            s1_forces=s1_forces,
            s2_forces=s2_forces,
            duration=duration,
            wall=wall,
            cal=(cal_mm, cal_deg),
            session=session,
            trace=trace if opts.keep_trace else None,
        )
        report_out = _with_force_plane(report_out, result, rig, s2_forces, forces, cfg.force_n)
        if progress is not None:
            progress(1.0, f"{outcome}: {message}")
        phase_err = phase_errors(scan_model, s2_phase, s2_p_W)
        return replace(
            report_out,
            outcome=outcome,
            message=message,
            phase_done=phase_done,
            plane_reached=plane_reached,
            phase_error_mean=phase_err[0],
            phase_error_final=phase_err[1],
            method=opts.method,
        )
    finally:
        if rec is not None:
            rec.abort()
        if policy is not None:
            policy.close()  # the frame still being segmented, so the process is free
        if own_rig:
            rig.close()


class _MaskAligner:
    """Records every tick with the mask and ξ of its own ultrasound frame.

    With one tick of image latency (`ScanConfig.image_latency_ticks`) the policy segments the
    frame of tick t while it acts at t + 1, so the mask of t arrives with the report of t + 1:
    each tick's sample is held back one tick and written when its mask is known. The frame of
    the last tick is never segmented (the scan ended): its sample has no mask.
    """

    def __init__(self) -> None:
        self._held: tuple[int, Any] | None = None  # (tick, TickSample) not yet written

    def push(self, obs: RigObservation, report: Any, streams: dict[str, Any]) -> list[Any]:
        """The samples to write now, given this tick's observation, report and streams."""
        from server.sessions.tick import TickSample

        mask = streams.pop("liver_mask", None)
        xi = streams.pop("image_state", None)
        out = []
        if self._held is not None:
            tick, sample = self._held
            if mask is not None and report.image_tick == tick:
                sample = replace(sample, liver_mask=mask, image_state=xi)
            out.append(sample)
        own = mask is not None and report.image_tick == report.tick
        sample = TickSample.from_observation(
            obs, liver_mask=mask if own else None, image_state=xi if own else None, **streams
        )
        self._held = (report.tick, sample)
        return out

    def flush(self) -> list[Any]:
        """The sample still held (the last tick's)."""
        held, self._held = self._held, None
        return [] if held is None else [held[1]]


def _recorded_streams(policy: ScanPolicy, report: Any, cfg: Any) -> dict[str, Any]:
    """The slow streams recorded with one scan tick (scan state, command, mask)."""
    from server.sessions import ScanState

    extra: dict[str, Any] = {
        "scan_state": ScanState(
            stage=_SCAN_STAGE_NAMES.get(report.stage, str(report.stage)),
            phase=report.phase,
            phase_velocity=report.phase_velocity,
            image_state_error=report.xi_error,
            waypoint=report.waypoint if report.waypoint >= 0 else None,
        ),
        "admittance_force_n": cfg.force_n if policy.admittance_on else None,
    }
    if report.command is not None:
        extra["pose_command"] = report.command
    if report.mask is not None:
        extra["liver_mask"] = report.mask
        extra["image_state"] = report.xi
    else:
        extra["liver_mask"] = None
    return extra


def _recover_recording(failed: Any, failure: str) -> tuple[str, str]:
    """After a recording failed mid-scan: (session path or '', what to tell the user)."""
    try:
        done = failed.recover()
    except RecorderError as exc:
        return "", f"recording stopped: {exc}"
    return str(done.path), (
        f"recording stopped: {failure}; the {done.info.ticks} ticks written before it are kept "
        f"as session {done.info.id}"
    )


def _interrupted_result(policy: ScanPolicy, obs: RigObservation) -> ScanResult:
    """The scan as far as it got when `on_tick` interrupted it (the arm stopped where it was)."""
    im = policy.imitation
    return ScanResult(
        outcome=Outcome.STOPPED,  # the report and the session carry the interruption's outcome
        message="interrupted",
        ticks=policy.tick,
        stage_switch_tick=policy.stage_switch_tick,
        switch_waypoint=policy.switch_waypoint,
        switch_fallback=policy.switch_fallback,
        inference_steps=im.run.n_steps if im is not None else 0,
        final_phase=im.run.phase if im is not None else math.nan,
        T_base_probe_final=np.asarray(obs.T_base_probe, dtype=float).copy(),
        enbip_step_s=tuple(im.step_s) if im is not None else (),
        retracted=not bool(obs.in_contact),
    )


def success_parts(result: ScanResult, plane_mm: float, plane_deg: float) -> tuple[bool, bool]:
    """The two parts of `success`: ``(phase_done, plane_reached)``.

    ``phase_done``: the phase estimate reached the done phase without a stop (outcome
    COMPLETED); ``plane_reached``: the final probe pose is within `PLANE_TOL_MM` /
    `PLANE_TOL_DEG` of the standard plane, whatever the outcome. A scan whose motion ended on
    the plane with a short phase (END_REACHED) has ``plane_reached`` and not ``phase_done``.
    """
    plane_reached = bool(plane_mm <= PLANE_TOL_MM and plane_deg <= PLANE_TOL_DEG)
    return bool(result.completed), plane_reached


def phase_errors(
    model: ScanModel, phase: list[float], p_W: list[np.ndarray]
) -> tuple[float, float]:
    """Mean and final phase error of S2 against the true progress (`learner.scan.progress`).

    Returns NaN for both when S2 never ran.
    """
    if not phase:
        return math.nan, math.nan
    err = MeanPathProgress(model.enbip).errors(np.asarray(phase), np.asarray(p_W))
    return float(err.mean()), float(err[-1])


def _plane_error(result: ScanResult, rig: ScanRig) -> tuple[float, float]:
    if result.T_base_probe_final is None:
        return math.nan, math.nan
    return pose_error(result.T_base_probe_final, rig.phantom.standard_plane_base())


def plane_error_split(T_base_probe: np.ndarray, T_plane: np.ndarray) -> tuple[float, float]:
    """(along-axis mm, across-skin mm) of a probe pose's position error to the plane pose.

    Along-axis: the component along the plane pose's probe z (into the body), + when deeper
    than the plane; across-skin: the norm of the rest.
    """
    d = np.asarray(T_base_probe[:3, 3] - T_plane[:3, 3], dtype=float)
    z = np.asarray(T_plane[:3, 2], dtype=float)
    axial = float(d @ z)
    return axial * 1e3, float(np.linalg.norm(d - axial * z)) * 1e3


SWITCH_WINDOW_TICKS = 40  # 2 s at 20 Hz
STEADY_SKIP_TICKS = 20  # a stage's first second, left out of its steady force


def steady_force(forces: list[float]) -> tuple[float, float]:
    """(mean, std) of one stage's in-contact forces after its first second (NaN when none)."""
    st = np.asarray(forces[STEADY_SKIP_TICKS:], dtype=float)
    return (float(st.mean()), float(st.std())) if st.size else (math.nan, math.nan)


def _with_force_plane(
    report: ScanReport,
    result: ScanResult,
    rig: Any,
    s2_forces: list[float],
    forces: list[float],
    force_n: float,
) -> ScanReport:
    """The report with the force and plane figures of the scan (see the `ScanReport` fields)."""
    axial = lateral = step = math.nan
    if result.T_base_probe_final is not None:
        axial, lateral = plane_error_split(
            result.T_base_probe_final, rig.phantom.standard_plane_base()
        )
    mean, std = steady_force(s2_forces)
    k = result.stage_switch_tick
    if 0 <= k < len(forces):
        window = np.asarray(forces[k : k + SWITCH_WINDOW_TICKS + 1], dtype=float)
        step = float(np.max(np.abs(window - forces[k])))
    return replace(
        report,
        plane_error_axial_mm=axial,
        plane_error_lateral_mm=lateral,
        force_s2_steady_mean_n=mean,
        force_s2_steady_std_n=std,
        force_switch_step_n=step,
        force_target_n=float(force_n),
    )


def _trace_tick(
    trace: ScanTrace, policy: ScanPolicy, obs: RigObservation, report: TickReport
) -> None:
    trace.t_s.append(float(obs.t_s))
    trace.stage.append(str(report.stage))
    trace.phase.append(report.phase)
    trace.phase_velocity.append(report.phase_velocity)
    trace.force_n.append(float(obs.wrench_filtered[2]))
    trace.position_m.append(np.asarray(obs.T_base_probe[:3, 3], dtype=float).copy())
    trace.xi_error.append(report.xi_error)
    im = policy.imitation
    if report.stage is Stage.S2 and im is not None and report.prediction is not None:
        trace.state.append(im.state(report.xi, obs.T_base_probe))
        for ph in FIG7_PHASES:
            if ph not in trace.predicted_z and report.phase >= ph:
                grid = np.linspace(0.0, 1.0, 101)
                trace.predicted_z[ph] = np.asarray(im.run.predict(grid))[:, 8].copy()
    else:
        trace.state.append(np.full(12, np.nan))


def _report(
    result: ScanResult,
    *,
    success: bool,
    strategy: str,
    placement: str,
    seed: int,
    breathing_mm: float,
    model: str,
    seg_model: str,
    plane: tuple[float, float],
    forces: list[float],
    s1_forces: list[float],
    s2_forces: list[float],
    duration: float,
    wall: float,
    cal: tuple[float, float],
    session: str,
    trace: ScanTrace | None,
) -> ScanReport:
    T = result.T_base_probe_final
    pos = [float(v) for v in T[:3, 3]] if T is not None else [math.nan] * 3
    wxyz = [float(v) for v in quat_from_matrix(T[:3, :3])] if T is not None else [math.nan] * 4
    steps_ms = np.asarray(result.enbip_step_s, dtype=float) * 1e3
    # Steady state (the contract of `force_steady_*`): S2 in contact after its first second.
    s2_mean, s2_std = steady_force(s2_forces)
    s1_mean, s1_std = steady_force(s1_forces)
    return ScanReport(
        success=success,
        outcome=result.outcome.value,
        message=result.message,
        strategy=strategy,
        placement=placement,
        seed=seed,
        breathing_mm=breathing_mm,
        model=model,
        seg_model=seg_model,
        stage_switch_tick=result.stage_switch_tick,
        switch_waypoint=result.switch_waypoint,
        switch_fallback=result.switch_fallback,
        inference_steps=result.inference_steps,
        final_phase=result.final_phase,
        final_position_m=pos,
        final_wxyz=wxyz,
        plane_error_mm=plane[0],
        plane_error_deg=plane[1],
        force_steady_mean_n=s2_mean,
        force_steady_std_n=s2_std,
        force_max_n=float(np.max(forces)) if forces else math.nan,
        force_s2_mean_n=float(np.mean(s2_forces)) if s2_forces else math.nan,
        force_s2_std_n=float(np.std(s2_forces)) if s2_forces else math.nan,
        enbip_step_ms_mean=float(steps_ms.mean()) if steps_ms.size else math.nan,
        enbip_step_ms_std=float(steps_ms.std()) if steps_ms.size else math.nan,
        enbip_step_ms_median=float(np.median(steps_ms)) if steps_ms.size else math.nan,
        duration_s=duration,
        wall_s=wall,
        realtime_factor=duration / wall if wall > 0 else math.nan,
        ticks=result.ticks,
        retracted=result.retracted,
        calibration_error_mm=cal[0],
        calibration_error_deg=cal[1],
        session=session,
        trace=trace,
        force_s1_steady_mean_n=s1_mean,
        force_s1_steady_std_n=s1_std,
    )


__all__ = [
    "CALIBRATION_FILE",
    "CLEAR_VIEW_M",
    "ENBIP_FILE",
    "ENBIP_META",
    "ENBIP_PREFIX",
    "PLANE_TOL_DEG",
    "PLANE_TOL_MM",
    "STRATEGIES",
    "TRUTH_MASKS",
    "Outcome",
    "ScanHooks",
    "ScanInterrupted",
    "ScanObservation",
    "ScanReport",
    "ScanRig",
    "ScanRunConfig",
    "ScanSetupError",
    "ScanTrace",
    "Segment",
    "as_root",
    "calibration_path",
    "check_placement",
    "close_segmenter_processes",
    "enbip_dirs",
    "load_or_calibrate",
    "load_scan_model",
    "load_segmenter",
    "plane_error_split",
    "pose_error",
    "prepare_segmenter",
    "run_calibration",
    "run_scan",
    "scan_seg_model",
    "segmenter_process",
    "truth_masks",
]
