"""Real autonomous scans in the studio (SimRig, `run_scan`, an enBIP model fitted to recorded
demos, ground-truth masks from the simulator): the emergency stop keeps the scan's recording,
and the scene draws the planned S1 path and enBIP's predicted future path."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _scan_setup import fast_library

from server.dataroot import DataRoot
from server.pipelines.scan_runner import load_or_calibrate, load_scan_model
from server.studio import ScanOptions, StudioConfig
from server.studio.plan import member_predictions
from sim.rig import SimRig

pytestmark = pytest.mark.slow

TRUTH = ScanOptions(seg_model="truth", seed=1)


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three recorded demos, an enBIP model fitted to their recorded ξ, a stored calibration."""
    root = fast_library(tmp_path_factory, count=3)
    with SimRig("A", seed=0) as rig:
        load_or_calibrate(root, rig)
    return root


@pytest.fixture(scope="module")
def running(data: Path) -> Iterator[Any]:
    from server.studio import start_studio

    # Not real time: the scan runs as fast as the simulator steps.
    rs = start_studio(
        StudioConfig(data_root=data, rig="sim", realtime=False), port=8380, api_port=8390
    )
    yield rs
    rs.stop()


def _finish(studio: Any, scan_id: str) -> dict[str, Any]:
    _wait(lambda: not studio.scans.running, 60, "the scan to end")
    return studio.scans.get(scan_id)


def test_member_predictions_average_to_the_mean_prediction(data: Path) -> None:
    # Ψ(φ)ᵀ w is linear in w: the members' mean is the mean-weight prediction of Eq. (13).
    model, _ = load_scan_model(DataRoot(data).enbip_model())
    run = model.enbip.start(rng=np.random.default_rng(0))
    for _ in range(5):
        run.step(np.asarray(run.predict(run.phase)) + 0.01)
    phases = np.linspace(run.phase, 1.0, 11)
    Y = member_predictions(run, model.enbip.basis, phases)
    assert Y.shape == (run.N, 11, model.enbip.n_dims)
    np.testing.assert_allclose(Y.mean(axis=0), run.predict(phases), atol=1e-9)
    assert np.ptp(Y[:, -1, 6:9], axis=0).max() > 0  # the members do disagree


def test_scene_draws_the_search_path_and_the_predicted_path(running: Any) -> None:
    studio, scene = running.studio, running.ui.scene
    first = studio.start_scan(None, TRUTH)
    try:
        _wait(lambda: studio.scans.plan.waypoints_m is not None, 30, "the S1 path")
        planned = studio.loop.call(
            lambda rig: np.asarray(studio.scans.policy.path.T_base_probe)[:, :3, 3].copy()
        )
        _wait(lambda: "s1_waypoints" in scene.plan_nodes, 5, "the S1 path in the scene")
        dots = np.asarray(scene.plan_nodes["s1_waypoints"].points, dtype=float)
        np.testing.assert_allclose(dots, planned, atol=1e-6)
        segs = np.asarray(scene.plan_nodes["s1_search"].points, dtype=float)
        np.testing.assert_allclose(segs[:, 0], planned[:-1], atol=1e-6)
        np.testing.assert_allclose(segs[:, 1], planned[1:], atol=1e-6)

        _wait(lambda: studio.scans.plan.future is not None, 30, "enBIP's prediction")
        live = studio.scans.plan.future
        assert live is not None
        # The future path starts near the probe and runs a few cm over the phantom.
        probe = studio.latest().obs.T_base_probe[:3, 3]
        assert np.linalg.norm(live.mean_m[0] - probe) < 0.03
        assert 0.005 < np.linalg.norm(live.mean_m[-1] - live.mean_m[0]) < 0.25
        assert np.all(live.std_m >= 0) and live.std_m.max() > 0
        # the phase plot's data: S2 ticks carry the progress at φ̄ and the true progress (#13)
        s2 = [h for h in list(studio.scans.history) if h["stage"] == "s2"]
        assert s2 and all(0.0 <= h["true_progress"] <= 1.0 for h in s2)
        assert all(0.0 <= h["progress"] <= 1.0 for h in s2)
    except BaseException:
        studio.emergency_stop(None)  # leave the arm still for the next test
        raise
    studio.stop_scan(None)
    assert _finish(studio, first["id"])["outcome"] == "stopped"
    # Once the scan has ended the plan stays put: the scene shows exactly its last prediction.
    plan = studio.scans.plan
    future = plan.future
    assert future is not None
    _wait(lambda: running.ui.plan_drawn == plan.version, 5, "the last plan drawn")
    nodes = scene.plan_nodes
    mean = np.asarray(nodes["enbip_mean"].points, dtype=float)
    np.testing.assert_allclose(mean[:, 0], future.mean_m[:-1], atol=1e-6)
    np.testing.assert_allclose(mean[:, 1], future.mean_m[1:], atol=1e-6)
    members = np.asarray(nodes["enbip_members"].points, dtype=float).reshape(
        len(future.members_m), -1, 2, 3
    )
    np.testing.assert_allclose(members[:, :, 0], future.members_m[:, :-1], atol=1e-6)
    # the commanded probe paths are drawn piece by piece; joined, they are the whole trail
    s1 = np.array(
        [p for st, p in studio.scans.trail if st in ("s1", "settle", "approach", "move_above")]
    )
    _wait(lambda: scene._path_drawn.get("s1_path", (0,))[0] >= len(s1) - 1, 5, "the S1 path")
    chunks = scene._path_nodes["s1_path"]
    segs = np.concatenate([np.asarray(c.points, dtype=float) for c in chunks])
    assert len(chunks) >= 1 and len(segs) >= len(s1) - 2
    np.testing.assert_allclose(segs[1:, 0], segs[:-1, 1])  # one joined line
    np.testing.assert_allclose(segs[0, 0], s1[0], atol=1e-6)
    spheres = nodes["enbip_spread"]  # one batched mesh: a sphere of radius σ per point
    assert spheres.visible and len(spheres.batched_positions) >= 2
    np.testing.assert_allclose(spheres.batched_positions[0], future.mean_m[0], atol=1e-6)
    np.testing.assert_allclose(spheres.batched_positions[-1], future.mean_m[-1], atol=1e-6)
    assert float(spheres.batched_scales[0]) == pytest.approx(
        max(float(future.std_m[0]), 1e-4), rel=1e-6
    )


def test_an_emergency_stop_keeps_the_scans_recording(running: Any, data: Path) -> None:
    from server.sessions.library import load_session

    studio = running.studio
    scan = studio.start_scan(None, replace(TRUTH, method="replay"))  # a baseline's S2 (#17)
    assert scan["options"]["method"] == "replay"
    _wait(lambda: studio.live().get("stage") in ("s1", "s2"), 60, "the probe on the skin")
    studio.emergency_stop(None)
    record = _finish(studio, scan["id"])
    assert record["outcome"] == "emergency_stop", record
    report = record["report"]
    assert report["outcome"] == "emergency_stop" and not report["success"]
    assert report["retracted"] is False  # it stopped where it was, on the skin
    path = Path(record["session"])
    assert path.parent == data / "sessions" and path.suffix == ".mcap" and path.is_file()
    assert not list((data / "sessions").glob("*.part"))
    session = load_session(path)
    assert str(session.info.kind) == "scan" and str(session.info.source) == "autonomous"
    assert str(session.info.outcome) == "bad" and "emergency_stop" in session.info.notes
    assert session.info.method == "replay"  # the session says which S2 method made it
    assert session.ticks == report["ticks"] > 100
    listed = {s["id"]: s for s in studio.list_sessions()}
    assert listed[session.info.id]["kind"] == "scan"  # the Library shows it, to replay
