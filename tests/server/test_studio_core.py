"""Studio internals: the one sim thread, hand-guiding steps, jobs, control, and that the scene
draws the same kinematics and fan geometry as the simulator."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import viser.transforms as vtf

from server.studio import Conflict, NotFound, NotInControl, Studio, StudioConfig
from server.studio.control import AccessControl, is_loopback
from server.studio.fake_rig import FakeRig
from server.studio.guide import step_towards
from server.studio.jobs import JobManager, JobState
from server.studio.simloop import ExclusiveAborted, SimLoop


def _pose(rotvec: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = vtf.SO3.exp(np.asarray(rotvec, float)).as_matrix()
    T[:3, 3] = p
    return T


def test_step_towards_is_bounded_and_reaches_the_target() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        T0 = _pose(rng.normal(size=3), rng.normal(size=3) * 0.1)
        T1 = _pose(rng.normal(size=3), rng.normal(size=3) * 0.1)
        T = T0
        for _ in range(250):
            T_next = step_towards(T, T1, max_dp_m=0.003, max_dr_rad=math.radians(2))
            dp = np.linalg.norm(T_next[:3, 3] - T[:3, 3])
            dr = np.linalg.norm(vtf.SO3.from_matrix(T_next[:3, :3] @ T[:3, :3].T).log())
            assert dp <= 0.003 + 1e-12 and dr <= math.radians(2) + 1e-9
            T = T_next
            if np.allclose(T, T1, atol=1e-9):
                break
        assert np.allclose(T, T1, atol=1e-9)


def test_sim_loop_runs_calls_on_its_own_thread_and_counts_missed_ticks() -> None:
    class SlowRig(FakeRig):
        def tick(self) -> Any:
            time.sleep(0.08 if self._t_s > 0.5 else 0.0)  # from 0.5 s on each tick is late
            return super().tick()

    loop = SimLoop(SlowRig, realtime=True, rate_hz=20.0)
    loop.start()
    try:
        names = {loop.call(lambda rig: threading.current_thread().name) for _ in range(3)}
        assert names == {"sim"}
        with pytest.raises(ZeroDivisionError):
            loop.call(lambda rig: 1 / 0)
        time.sleep(1.5)
        stats = loop.stats()
        assert stats.ticks > 5 and 0 < stats.missed < stats.ticks
        assert stats.tick_ms_p95 > 50.0
        assert stats.tick_ms_max >= stats.tick_ms_p95 >= stats.tick_ms_median
    finally:
        loop.stop()
    assert not loop.running


def test_a_paused_loop_holds_an_exclusive_function_and_still_serves_calls_and_aborts() -> None:
    loop = SimLoop(FakeRig, realtime=True, rate_hz=5.0)  # 200 ms slots: no tick here is late
    loop.start()
    ticks: list[float] = []
    stop = threading.Event()

    def scan(rig: Any, hook: Any) -> int:
        while not stop.is_set():
            hook(rig.tick(), {})
            ticks.append(time.time())
        return len(ticks)

    try:
        done = loop.run_exclusive("scan", scan)
        _until(lambda: len(ticks) > 3)
        loop.paused = True
        time.sleep(0.5)  # the tick under way ends
        held = len(ticks)
        time.sleep(1.0)
        assert len(ticks) == held  # 5 ticks' time without one
        assert loop.call(lambda rig: threading.current_thread().name) == "sim"  # still served
        missed = loop.stats().missed
        loop.paused = False
        # held + 1 is the tick the pause held; the next one is the first timed after the pause
        _until(lambda: len(ticks) > held + 1)
        assert loop.stats().missed == missed  # the pause is not a late tick
        loop.paused = True
        time.sleep(0.5)
        loop.call(lambda rig: loop.abort_exclusive())  # as the emergency stop does
        with pytest.raises(ExclusiveAborted, match="scan aborted"):
            done.result(timeout=5)
        assert not loop.exclusive
    finally:
        stop.set()
        loop.paused = False
        loop.stop()


def _until(predicate: Any, timeout_s: float = 10.0) -> None:
    deadline = time.time() + timeout_s
    while not predicate():
        assert time.time() < deadline, "timed out"
        time.sleep(0.02)


def test_jobs_report_progress_and_cancel() -> None:
    jobs = JobManager(max_running=1)
    gate = threading.Event()

    def work(ctx: Any) -> dict[str, int]:
        for i in range(100):
            ctx.report(i / 100, f"step {i}")
            gate.wait(0.02)
        return {"steps": 100}

    job = jobs.start("test", "cancel me", work)
    with pytest.raises(Conflict, match="still running"):
        jobs.start("test", "second", work)
    time.sleep(0.1)
    assert 0 < job.ctx.progress < 1
    jobs.cancel(job.id)
    job.thread.join(5)  # type: ignore[union-attr]
    assert job.state == JobState.CANCELLED
    done = jobs.start("test", "finish", lambda ctx: {"answer": 42})
    done.thread.join(5)  # type: ignore[union-attr]
    assert done.state == JobState.DONE and done.to_dict()["result"] == {"answer": 42}
    failed = jobs.start("test", "fail", lambda ctx: 1 / 0)
    failed.thread.join(5)  # type: ignore[union-attr]
    assert failed.state == JobState.FAILED and "ZeroDivisionError" in failed.error
    with pytest.raises(NotFound, match="no job"):
        jobs.get("nope")


def test_one_browser_holds_control() -> None:
    open_studio = AccessControl(None)
    open_studio.take(1)
    with pytest.raises(NotInControl, match="holds control"):
        open_studio.take(2)
    with pytest.raises(NotInControl, match="read-only"):
        open_studio.require(2)
    open_studio.require(1)
    open_studio.release(2)  # not theirs: no effect
    assert open_studio.holder == 1
    open_studio.release(1)
    open_studio.take(2)
    assert open_studio.holder == 2
    guarded = AccessControl("tok")
    with pytest.raises(NotInControl, match="token"):
        guarded.take(1)
    with pytest.raises(NotInControl, match="token"):
        guarded.take(1, "wrong")
    guarded.take(1, "tok")
    assert guarded.holder == 1
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")


def test_watchers_cannot_act(tmp_path: Path) -> None:
    s = Studio(StudioConfig(data_root=tmp_path, rig="fake"))
    s.start()
    try:
        s.take_control(1)
        for act in (
            lambda: s.start_guiding(2),
            lambda: s.start_recording(2),
            lambda: s.delete_session(2, "x"),
            lambda: s.home(2),
            lambda: s.set_guide_target(2, np.eye(4)),
        ):
            with pytest.raises(NotInControl):
                act()
        s.start_guiding(1)
        assert s.mode == "guide"
        s.emergency_stop(2)  # a stop never needs control
        assert s.mode == "idle" and s.estopped
    finally:
        s.close()


def test_hand_guiding_moves_the_probe_at_a_bounded_speed(tmp_path: Path) -> None:
    s = Studio(StudioConfig(data_root=tmp_path, rig="fake"))
    s.start()
    try:
        T0 = s.latest().obs.T_base_probe.copy()  # type: ignore[union-attr]
        target = T0.copy()
        target[:3, 3] += [0.03, 0.0, -0.02]
        s.set_guide_target(None, target)
        positions, ticks = [], []
        for _ in range(60):
            snap = s.loop.wait_after(s.latest().tick, timeout_s=1.0)  # type: ignore[union-attr]
            positions.append(snap.obs.T_base_probe[:3, 3].copy())  # type: ignore[union-attr]
            ticks.append(snap.tick)  # type: ignore[union-attr]
        # per tick: a busy machine may let the loop run several ticks between two samples
        steps = np.linalg.norm(np.diff(np.array(positions), axis=0), axis=1) / np.diff(ticks)
        assert steps.max() <= s.config.guide.speed_m_s * 0.05 * 1.5
        assert np.linalg.norm(positions[-1] - target[:3, 3]) < 2e-3
    finally:
        s.close()


def test_scene_uses_the_simulators_kinematics() -> None:
    from server.studio.ui.scene import load_ur3_model
    from sim.ur3 import JOINT_NAMES, T_flange_probe, dh_forward_kinematics

    urdf = load_ur3_model()
    assert tuple(urdf.actuated_joint_names) == JOINT_NAMES
    rz_pi = np.diag([-1.0, -1.0, 1.0, 1.0])  # the scene's /ur3 frame: base_link turned by pi
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.uniform(-math.pi, math.pi, 6)
        urdf.update_cfg(q)
        T_tool0 = rz_pi @ urdf.get_transform("tool0", urdf.base_link)
        assert np.allclose(T_tool0, dh_forward_kinematics(q), atol=1e-3)
        T_probe = rz_pi @ urdf.get_transform("probe", urdf.base_link)
        assert np.allclose(T_probe, dh_forward_kinematics(q) @ T_flange_probe, atol=1e-3)


def test_fan_geometry_matches_the_ultrasound_scan_conversion() -> None:
    from server.studio.ui.scene import R_PROBE_IMAGE
    from server.studio.ui.us_view import fan_geometry, fan_rgba, overlay_mask
    from sim.phantom import Phantom
    from sim.ultrasound import UltrasoundSim

    # viser draws row 0 at local -y, column 0 at local -x: rows must grow along probe z (into
    # the body) and columns along probe x, as in the simulator's scan conversion
    assert np.allclose(R_PROBE_IMAGE @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(R_PROBE_IMAGE @ [1, 0, 0], [1, 0, 0])
    assert np.isclose(np.linalg.det(R_PROBE_IMAGE), 1.0)
    fan = fan_geometry()
    us = UltrasoundSim(Phantom("A"))
    assert fan.width_m == pytest.approx(256 * us.mm_per_px / 1e3, rel=1e-6)
    assert fan.top_m == 0.0
    image = np.zeros((256, 256), np.uint8)
    image[100:120, 50:60] = 200
    mask = np.zeros_like(image)
    mask[100:110, 50:60] = 1
    view = overlay_mask(image, mask)
    assert view.shape == (256, 256, 3) and view[105, 55, 1] > view[105, 55, 0]
    assert np.all(view[115, 55] == 200)
    rgba = fan_rgba(image, mask)
    assert rgba.shape == (128, 128, 4) and rgba[0, 0, 3] == 0 and rgba[55, 27, 3] > 0


def _scripted_run_scan(
    data_root: Any, config: Any, *, rig: Any, hooks: Any, cancel: Any, **options: Any
) -> dict[str, Any]:
    """Stands in for `run_scan` (which needs trained models): S1 then S2 on the studio's rig."""
    from types import SimpleNamespace

    obs = rig.observe()
    for k in range(10_000):
        if cancel.cancelled:
            return {"outcome": "stopped", "message": "operator"}
        hooks.on_tick(
            obs,
            SimpleNamespace(
                stage="s1" if k < 10 else "s2",
                phase=k / 100,
                phase_velocity=0.01,
                xi_error=0.1,
                waypoint=k,
                message="",
                mask=None,
                command=obs.T_base_probe,
            ),
        )
        obs = rig.tick()
    return {"outcome": "completed"}


def test_scan_options_name_their_bad_option() -> None:
    from server.studio import BadRequest, ScanOptions

    assert ScanOptions(seg_model="truth", strategy="c").validated().strategy == "C"
    with pytest.raises(BadRequest, match="segmentation model id"):
        ScanOptions(seg_model="../models").validated()
    with pytest.raises(BadRequest, match="strategy"):
        ScanOptions(strategy="E").validated()


def test_scan_life_cycle_stop_and_emergency_stop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import server.pipelines.scan_runner as scan_runner
    from server.dataroot import DataRoot
    from server.studio import ScanOptions, Unavailable

    s = Studio(StudioConfig(data_root=tmp_path, rig="fake"))
    s.start()
    try:
        with pytest.raises(Unavailable, match="no enBIP model"):
            s.start_scan(None, ScanOptions())
        monkeypatch.setattr(scan_runner, "run_scan", _scripted_run_scan)
        monkeypatch.setattr(DataRoot, "enbip_model", lambda *a, **k: Path("model"))
        first = s.start_scan(None, ScanOptions(strategy="b"))
        assert first["options"]["strategy"] == "B"
        deadline = time.time() + 10
        while s.live()["stage"] != "s2" and time.time() < deadline:
            time.sleep(0.05)
        live = s.live()
        assert s.mode == "scan" and live["stage"] == "s2" and live["phase"] > 0.05
        with pytest.raises(Conflict, match="already running"):
            s.start_scan(None, ScanOptions())
        with pytest.raises(Conflict, match="scan is running"):
            s.start_guiding(None)
        s.stop_scan(None)
        deadline = time.time() + 10
        while s.scans.running and time.time() < deadline:
            time.sleep(0.05)
        assert s.scans.get(first["id"])["outcome"] == "stopped" and s.mode == "idle"
        second = s.start_scan(None, ScanOptions())
        time.sleep(0.5)
        s.emergency_stop(None)
        deadline = time.time() + 10
        while s.scans.running and time.time() < deadline:
            time.sleep(0.05)
        assert s.scans.get(second["id"])["outcome"] == "emergency_stop"
        assert [r["id"] for r in s.scans.list()] == [second["id"], first["id"]]
        before = s.latest()
        time.sleep(0.3)
        after = s.latest()
        assert before is not None and after is not None
        assert after.obs.t_s > before.obs.t_s  # the loop ticks on its own again
    finally:
        s.close()
