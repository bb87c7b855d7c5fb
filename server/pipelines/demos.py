"""Demo sessions: the scripted bootstrap library, and sessions → enBIP training trajectories.

`record_scripted_demo` drives the scripted sonographer (`sim.sonographer`) through the real
`Recorder`, the same code path as a browser demonstration, labelled ``source=scripted``.
`demo_set` turns demo sessions into the system-state trajectories ``y_t = [ξ, p, ζ]`` in frame W
of Sec. 2.2.1 (Eq. 18, ζ = Log_{q_r}(q)), skipping and reporting bad sessions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from server.dataroot import DataRoot
from server.errors import BadArgument, Cancelled
from server.pipelines.progress import CancelToken, Progress, check
from server.sessions import (
    RATE_HZ,
    LandmarkSource,
    Outcome,
    SessionKind,
    SessionSource,
)
from server.sessions.library import Problem, SessionArrays, iter_sessions
from server.sessions.recorder import CameraFrame, Finished, Recorder

APPROACH_CLEARANCE_M = 0.04  # start the approach this far above the first pose, along -z_probe
CONTACT_FORCE_N = 14.0  # admittance target (paper Sec. 3.1)


#: The operator name of person-like demos (`record_scripted_demo(person_like=True)`).
PERSON_LIKE_OPERATOR = "person-like sonographer"


def demo_seed(seed: int, index: int) -> int:
    """The rig / sonographer seed of demo `index` of a library generated with `seed`."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _wait(rig: Any, done: Callable[[Any], bool], max_ticks: int) -> Any:
    obs = rig.observe()
    for _ in range(max_ticks):
        obs = rig.tick()
        if done(obs):
            break
    return obs


def record_scripted_demo(
    data_root: str | Path,
    *,
    placement: str = "A",
    seed: int = 0,
    breathing_amplitude_mm: float = 0.0,
    camera: bool = True,
    T_base_camera: np.ndarray | None = None,
    durable: bool = False,
    person_like: bool = False,
) -> Finished:
    """Record one scripted demonstration (kind=demo, source=scripted, outcome=good).

    The probe first approaches the first scripted pose from above with admittance control on;
    recording starts there and each scripted pose is then commanded once per 20 Hz tick.

    Args:
        data_root: the data folder.
        placement: phantom placement (`A`, `B` or `x,y,yaw`).
        seed: seeds the rig and the sonographer.
        camera: record one RGB-D frame at the start.
        T_base_camera: the estimated camera pose (hand-eye calibration), if any.
        durable: fsync at every flush (off for bulk generation: a crash just regenerates).
        person_like: replay the scripted poses as a person records them
            (`sim.sonographer.person_like_demo`: speed x0.6-1.6 within the demo, pauses, a
            different start each time); the operator is then "person-like sonographer".
    """
    from sim.rig import SimRig
    from sim.sonographer import person_like_demo, scripted_demo

    rig = SimRig(
        placement, seed=seed, realtime=False, breathing_amplitude_mm=breathing_amplitude_mm
    )
    try:
        make = person_like_demo if person_like else scripted_demo
        demo = make(rig.phantom, seed=seed, rate_hz=RATE_HZ)
        poses = np.asarray(demo.T_base_probe, dtype=float)
        first = poses[0]
        above = first.copy()
        above[:3, 3] -= APPROACH_CLEARANCE_M * first[:3, 2]
        rig.command_pose(above)
        _wait(rig, lambda o: bool(np.linalg.norm(o.T_base_probe[:3, 3] - above[:3, 3]) < 2e-3), 400)
        rig.set_admittance(True, force_n=CONTACT_FORCE_N)
        rig.command_pose(first)
        _wait(
            rig, lambda o: bool(o.in_contact) and o.wrench_filtered[2] > 0.5 * CONTACT_FORCE_N, 200
        )
        cam = None
        if camera:
            frame = rig.rgbd()
            cam = CameraFrame(frame.rgb, frame.depth_m, frame.K, T_base_camera)
        pl = rig.phantom.placement
        rec = Recorder.start(
            data_root,
            kind=SessionKind.DEMO,
            source=SessionSource.SCRIPTED,
            operator=PERSON_LIKE_OPERATOR if person_like else "scripted sonographer",
            placement=pl.name,
            phantom=rig.phantom.params(),
            seed=seed,
            landmarks_base=rig.phantom.markers_base(),
            landmark_source=LandmarkSource.PHANTOM_TRUTH,
            camera=cam,
            drop_when_busy=False,
            durable=durable,
        )
        try:
            for T in poses:
                rig.command_pose(T)
                rec.on_tick(rig.tick(), pose_command=T, admittance_force_n=CONTACT_FORCE_N)
        except BaseException:
            rec.abort()
            raise
        return rec.finish(outcome=Outcome.GOOD)
    finally:
        rig.close()


def stored_camera_pose(data_root: DataRoot | str | Path) -> np.ndarray | None:
    """``T_base_camera`` of the stored hand-eye calibration (`DataRoot.calibration`), if any."""
    root = data_root if isinstance(data_root, DataRoot) else DataRoot(data_root)
    try:
        from learner.scan.calibration import HandEyeCalibration

        path = root.calibration
        return HandEyeCalibration.load(path).T_base_camera if path.is_file() else None
    except Exception:  # no calibration module or an unreadable file: record no camera pose
        return None


def _record_one(
    args: tuple[str, str, int, float, bool, np.ndarray | None, bool],
) -> tuple[str, float, float]:
    data_root, placement, seed, breathing, camera, T_cam, person_like = args
    t0 = time.perf_counter()
    done = record_scripted_demo(
        data_root,
        placement=placement,
        seed=seed,
        breathing_amplitude_mm=breathing,
        camera=camera,
        T_base_camera=T_cam,
        person_like=person_like,
    )
    return str(done.path), done.info.duration_s, time.perf_counter() - t0


@dataclass(frozen=True)
class GenerationReport:
    paths: tuple[str, ...]
    recorded_s: float  # total session duration
    wall_s: float  # wall-clock time of the whole generation
    per_demo_wall_s: tuple[float, ...]
    failed: tuple[str, ...] = ()  # "demo seed N: reason" for demos that could not be recorded

    @property
    def realtime_factor(self) -> float:
        """Recorded seconds per wall-clock second (× real time)."""
        return self.recorded_s / self.wall_s if self.wall_s > 0 else math.inf


@dataclass(frozen=True)
class DemosConfig:
    """What `generate_demos` records, validated once on construction.

    Attributes:
        count: number of demos.
        placement: phantom placement (`A`, `B` or `x_m,y_m,yaw_deg`).
        seed: library seed; demo i uses `demo_seed(seed, i)`.
        jobs: demos recorded at a time, in worker processes.
        breathing_amplitude_mm: respiratory motion amplitude.
        camera: record one RGB-D frame at the start of each demo.
        person_like: record person-like demos (`record_scripted_demo(person_like=True)`).

    Raises:
        BadArgument: a setting out of range, naming it in words.
    """

    count: int = 50
    placement: str = "A"
    seed: int = 0
    jobs: int = 1
    breathing_amplitude_mm: float = 0.0
    camera: bool = True
    person_like: bool = False

    def __post_init__(self) -> None:
        from server.pipelines.scan_config import check_placement

        if self.count < 1:
            raise BadArgument(f"count must be at least 1, got {self.count}")
        if self.jobs < 1:
            raise BadArgument(f"jobs must be at least 1, got {self.jobs}")
        amplitude = self.breathing_amplitude_mm
        if not (math.isfinite(amplitude) and 0.0 <= amplitude <= 40.0):  # the phantom's bounds
            raise BadArgument(f"breathing amplitude must lie in [0, 40] mm, got {amplitude}")
        check_placement(self.placement)


def generate_demos(
    data_root: DataRoot | str | Path,
    config: DemosConfig,
    *,
    progress: Progress | None = None,
    cancel: CancelToken | None = None,
) -> GenerationReport:
    """Record `config.count` scripted demos, `config.jobs` at a time in worker processes.

    The estimated camera pose of a stored hand-eye calibration is recorded when there is one.
    `progress` is called once per demo (recorded or failed); `cancel` is checked twice a second
    (with several jobs, the demos in flight are stopped and dropped; a demo is a session only once
    it is complete).
    Each demo is a complete session: a cancelled generation keeps the demos it finished.

    Raises:
        Cancelled: `cancel` was set.
    """
    root = data_root if isinstance(data_root, DataRoot) else DataRoot(data_root)
    T_cam = stored_camera_pose(root)
    tasks = [
        (
            str(root.path),
            config.placement,
            demo_seed(config.seed, i),
            config.breathing_amplitude_mm,
            config.camera,
            T_cam,
            config.person_like,
        )
        for i in range(config.count)
    ]
    t0 = time.perf_counter()
    results: list[tuple[str, float, float]] = []
    failed: list[str] = []

    def done(task: tuple[Any, ...], get: Callable[[], tuple[str, float, float]]) -> None:
        try:
            results.append(get())
            note = results[-1][0]
        except Exception as exc:  # one unlucky demo (unreachable pose...) must not stop the rest
            failed.append(f"demo seed {task[2]}: {type(exc).__name__}: {exc}")
            note = f"failed: {failed[-1]}"
        if progress is not None:
            n = len(results) + len(failed)
            progress(n / config.count, f"demo {n}/{config.count}: {note}")

    if config.jobs == 1:
        for task in tasks:
            check(cancel)
            done(task, partial(_record_one, task))
    else:
        # spawn: pybullet and torch state must not be forked
        with ProcessPoolExecutor(max_workers=config.jobs, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(_record_one, t): t for t in tasks}
            pending = set(futures)
            try:
                while pending:
                    check(cancel)  # twice a second: a demo takes seconds, minutes on a busy CPU
                    finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        done(futures[fut], fut.result)
            except Cancelled:
                _stop_workers(pool)
                raise
    wall = time.perf_counter() - t0
    return GenerationReport(
        paths=tuple(sorted(r[0] for r in results)),
        recorded_s=float(sum(r[1] for r in results)),
        wall_s=wall,
        per_demo_wall_s=tuple(r[2] for r in results),
        failed=tuple(failed),
    )


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Stop a cancelled generation now: the demos in flight are dropped (their `.part` files
    are salvaged as `recovered` at the next start and do not count as demos)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for proc in processes:
        proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


# ---- sessions → enBIP trajectories ------------------------------------------------------------


@dataclass(frozen=True)
class DemoSet:
    """Training trajectories from demo sessions (Sec. 2.2.1).

    `states[i]` is ``(T_i, 12)`` ``[ξ, p, ζ]`` with p and ζ of the flange in frame W of demo i;
    `q_r` ``(4,)`` wxyz is the Riemannian mean of the initial orientations in W (Eqs. 16–17);
    `xi_r` ``(6,)`` the mean initial image state (the S1→S2 switching reference).
    """

    session_ids: tuple[str, ...]
    paths: tuple[Path, ...]
    states: tuple[np.ndarray, ...]
    T_base_W: tuple[np.ndarray, ...]
    q_r: np.ndarray
    xi_r: np.ndarray
    image_state_source: str  # "recorded:<mask source>" or "segmentation:<model folder>"
    problems: tuple[Problem, ...]

    def metadata(self) -> dict[str, Any]:
        """What a trained model should record about its data."""
        return {
            "sessions": list(self.session_ids),
            "image_state_source": self.image_state_source,
            "q_r_wxyz": self.q_r.tolist(),
            "xi_r": self.xi_r.tolist(),
            "ticks": [int(s.shape[0]) for s in self.states],
            "skipped": [str(p) for p in self.problems],
        }


def _image_states(a: SessionArrays, segmenter: Any) -> np.ndarray:
    if segmenter is None:
        return a.image_state
    from learner.image_state import image_state

    assert a.ultrasound is not None
    frames = a.ultrasound.copy()
    # off the skin only the receiver's noise shows: nothing to segment, as in the scan
    frames[~np.asarray(a.in_contact, dtype=bool)] = 0
    masks = segmenter.predict_many(frames)  # batched: the same masks, faster per frame
    return np.stack([image_state(mask) for mask in masks])


def demo_set(
    paths: Iterable[str | Path],
    *,
    segmenter: str | Path | None = None,
    include_bad: bool = False,
    min_ticks: int = 10,
) -> DemoSet:
    """Turn demo sessions into enBIP training trajectories in frame W.

    Args:
        paths: session files.
        segmenter: a segmentation model folder: ξ is recomputed from its masks of the recorded
            ultrasound frames; None uses the ξ stored at record time (see `mask_source`).
        include_bad: also use sessions labelled ``bad`` (skipped by default).
        min_ticks: shorter sessions are skipped.

    Raises:
        BadArgument: no usable session is left.
    """
    from learner.frames import phantom_frame
    from learner.image_state import reference_image_state
    from learner.system_state import demo_system_states

    model = None
    if segmenter is not None:
        from learner.seg.infer import Segmenter

        model = Segmenter.load(segmenter, threads=1)  # robust beside a busy core (studio jobs)
    problems: list[Problem] = []
    used: list[SessionArrays] = []
    xis, frames = [], []
    for item in iter_sessions(paths):
        if isinstance(item, Problem):
            problems.append(item)
            continue
        a, why = item, ""
        if a.info.kind != SessionKind.DEMO:
            why = f"a {a.info.kind} session, not a demo"
        elif a.info.outcome == Outcome.BAD and not include_bad:
            why = "labelled bad"
        elif a.ticks < min_ticks:
            why = f"only {a.ticks} ticks (< {min_ticks})"
        elif a.landmarks_base is None:
            why = "no /landmarks: frame W is unknown"
        if not why and model is not None:
            from server.sessions.library import load_session

            a = load_session(a.path, frames=True)
            if a.ultrasound is None:
                why = "no /ultrasound/image frames to segment"
        if not why:
            xi = _image_states(a, model)
            if not np.isfinite(xi).all():
                why = "missing image states (ξ) at some ticks"
        if why:
            problems.append(Problem(a.path, why))
            continue
        lm = a.landmarks_base
        assert lm is not None
        try:
            W = phantom_frame(lm["navel"], lm["left_nipple"], lm["right_nipple"])
        except ValueError as exc:
            problems.append(Problem(a.path, f"landmarks do not define frame W ({exc})"))
            continue
        used.append(a)
        xis.append(xi)
        frames.append(W)
    if not used:
        detail = "; ".join(map(str, problems)) or "no files given"
        raise BadArgument(f"no usable demo sessions ({detail})")
    states, q_r = demo_system_states(xis, [a.T_base_flange for a in used], frames)
    source = (
        f"segmentation:{segmenter}"
        if model is not None
        else "recorded:" + ",".join(sorted({str(a.info.mask_source) for a in used}))
    )
    return DemoSet(
        session_ids=tuple(a.info.id for a in used),
        paths=tuple(a.path for a in used),
        states=tuple(states),
        T_base_W=tuple(frames),
        q_r=q_r,
        xi_r=reference_image_state(np.stack([x[0] for x in xis])),
        image_state_source=source,
        problems=tuple(problems),
    )
