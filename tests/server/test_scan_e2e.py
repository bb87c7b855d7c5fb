"""The autonomous scan end to end on the real simulated lab: training from demo sessions,
hand-eye calibration, full scans at placements A and B, recording, evaluation smoke run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _scan_setup import fast_library

from learner.scan import ScanConfig
from server.cli import main
from server.pipelines.evaluate_scan import EvaluateScanConfig, evaluate_scans, repeatability
from server.pipelines.progress import CancelToken
from server.pipelines.scan_runner import CLEAR_VIEW_M, ScanRunConfig, load_or_calibrate, run_scan
from server.sessions import MaskSource
from server.sessions.library import load_session
from sim.rig import SimRig

REPORT_KEYS = {
    "success", "outcome", "stage_switch_tick", "inference_steps", "final_position_m",
    "final_wxyz", "plane_error_mm", "plane_error_deg", "force_steady_mean_n",
    "force_steady_std_n", "force_max_n", "duration_s", "session",
}  # fmt: skip


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return fast_library(tmp_path_factory, count=8)


def test_train_enbip_stores_a_versioned_model_with_its_data(data, capsys) -> None:
    models = sorted((data / "models").glob("enbip-*"))
    assert len(models) == 1
    meta = json.loads((models[0] / "meta.json").read_text())
    assert meta["n_demos"] == 8 and meta["n_basis"] == 15 and len(meta["sessions"]) == 8
    assert meta["body"] == "flange" and len(meta["q_r_wxyz"]) == 4 and len(meta["xi_r"]) == 6
    assert main(["train", "enbip", "--data", str(data), "--sessions", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


@pytest.mark.slow
def test_calibration_is_accurate_stored_and_reused(data) -> None:
    with SimRig("A", seed=3) as rig:
        cal, record = load_or_calibrate(data, rig)
    assert record["n_views"] >= 20
    assert record["truth_error_mm"] < 3.0 and record["truth_error_deg"] < 0.3
    with SimRig("B", seed=4) as rig:
        again, _ = load_or_calibrate(data, rig)
    np.testing.assert_array_equal(again.T_base_camera, cal.T_base_camera)


@pytest.mark.slow
@pytest.mark.parametrize("placement", ["A", "B"])
def test_full_scan_succeeds_and_is_recorded(data, placement) -> None:
    report = run_scan(data, ScanRunConfig(placement=placement, seed=1, seg_model="truth"))
    out = report.to_json()
    assert REPORT_KEYS <= set(out)
    assert report.success, out
    assert report.retracted and report.stage_switch_tick > 0 and report.inference_steps > 50
    assert report.plane_error_mm < 3.0 and report.plane_error_deg < 3.0
    # both parts of success, and the phase knows where the probe is
    assert report.phase_done and report.plane_reached and not report.switch_fallback
    assert report.phase_error_mean < 0.03 and report.phase_error_final < 0.03
    assert abs(report.force_steady_mean_n - 14.0) < 1.0 and report.force_max_n < 25.0
    json.dumps(out)  # finite or None everywhere
    session = load_session(report.session)
    assert str(session.info.kind) == "scan" and str(session.info.source) == "autonomous"
    assert session.info.mask_source == MaskSource.TRUTH and report.seg_model == "truth"
    assert session.ticks == report.ticks
    assert np.isfinite(session.scan_phase).sum() >= report.inference_steps - 1
    # the camera frame recorded is the one DETECT found the markers in (no second render)
    from mcap.reader import make_reader

    with open(report.session, "rb") as fh:
        topics = [c.topic for _, c, _ in make_reader(fh).iter_messages()]
    assert topics.count("/camera/rgb") == 1 and topics.count("/camera/depth") == 1
    assert session.landmarks_base is not None and session.T_base_camera is not None


@pytest.mark.slow
def test_a_path_that_never_meets_eq1_scans_from_its_best_waypoint(data) -> None:
    # With the default library the phantom 5 cm down the bed and turned by -12° makes the
    # search path cross the liver at another angle, never within e_c of ξ_r (README); this
    # library's model still meets Eq. (1) there, so e_c is made too tight to be met.
    kw: dict = {"placement": "-0.07,0.25,-12", "seed": 5, "seg_model": "truth", "record": False}
    tight = ScanConfig(clear_view_position_m=CLEAR_VIEW_M, e_c=0.002)
    report = run_scan(data, ScanRunConfig(**kw, policy=tight))
    out = report.to_json()
    assert report.success and out["switch_fallback"] is True, out
    assert report.phase_done and report.plane_reached and report.plane_error_mm < 3.0
    report = run_scan(data, ScanRunConfig(**kw, policy=tight, e_fallback=0.0))  # --s1-fallback 0
    assert report.outcome == "path_end_without_switch" and not report.success
    assert report.retracted and report.inference_steps == 0


def test_a_landmark_seen_edge_on_at_the_phantoms_flank_is_still_found() -> None:
    # At this placement the right nipple's marker turns onto the phantom's flank, ~2 px per
    # cell across: OpenCV's default 4 px per cell never decoded it (`markers_not_found` for
    # every seed); the navel and the left nipple are in plain view.
    from learner.scan.calibration import detect_markers

    with SimRig("-0.151,0.273,-8.7", seed=3) as rig:
        found = detect_markers(np.asarray(rig.rgbd().rgb))
    assert sorted(found) == [0, 1, 2]
    width = np.ptp(found[2][:, 0]) / np.ptp(found[0][:, 0])
    assert width < 0.6  # it is seen edge-on: narrower than the navel's marker


@pytest.mark.slow
def test_markers_out_of_view_and_an_unreachable_target_end_retracted(data) -> None:
    # The phantom pushed to the foot of the bed: the nipple markers leave the camera's view.
    report = run_scan(
        data, ScanRunConfig(placement="0.06,0.40,0", seed=2, seg_model="truth", record=False)
    )
    assert report.outcome == "markers_not_found" and "left_nipple" in report.message
    assert report.retracted and not report.success
    # A target beyond the arm's reach: the rig refuses it, the policy stops.
    cfg = ScanConfig(clear_view_position_m=(0.0, 0.3, 0.9))
    report = run_scan(data, ScanRunConfig(seed=2, seg_model="truth", policy=cfg, record=False))
    assert report.outcome == "ik_failure" and "reach" in report.message
    assert report.retracted


@pytest.mark.slow
def test_pressing_too_hard_is_a_protective_stop_that_retracts(data) -> None:
    # An admittance target above the 25 N ceiling: the probe presses until the policy stops it.
    cfg = ScanConfig(force_n=30.0, clear_view_position_m=CLEAR_VIEW_M)
    report = run_scan(data, ScanRunConfig(seed=3, seg_model="truth", policy=cfg, record=False))
    assert report.outcome == "protective_stop_force"
    assert report.retracted and 25.0 < report.force_max_n < 32.0


@pytest.mark.slow
def test_a_cancelled_scan_retracts_and_reports_stopped(data) -> None:
    token = CancelToken()
    seen: list[float] = []

    def progress(fraction: float, message: str) -> None:
        seen.append(fraction)
        if fraction >= 0.1:  # S1 has begun: the probe is on the skin
            token.cancel()

    config = ScanRunConfig(seed=4, seg_model="truth", record=False)
    report = run_scan(data, config, progress=progress, cancel=token)
    assert report.outcome == "stopped" and not report.success, report.to_json()
    assert report.retracted and report.inference_steps == 0
    assert seen[-1] == 1.0 and 0.1 <= max(seen[:-1]) < 0.5


def test_scan_command_without_a_model_says_how_to_get_one(tmp_path, capsys) -> None:
    assert main(["scan", "--data", str(tmp_path), "--json"]) == 2
    assert "liverscan train enbip" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_scan_smoke_writes_table_and_figures(data, tmp_path) -> None:
    config = EvaluateScanConfig(
        strategies=("A",), runs=2, out=tmp_path, fig11=False, seg_model="truth"
    )
    seen: list[float] = []
    report = evaluate_scans(data, config, progress=lambda f, m: seen.append(f))
    assert seen == [0.5, 1.0]
    row = report["table3"]["A"]
    assert row["runs"] == 2
    for name in (
        "report.md",
        "report.json",
        "fig7_predicted_z.png",
        "fig10_force_position.png",
        "fig8_states.png",
        "fig9_phase.png",
    ):
        assert (tmp_path / name).is_file(), name
    assert "| A |" in (tmp_path / "report.md").read_text()


def test_repeatability_matches_eqs_21_to_23() -> None:
    p = np.array([[0.0, 0.0, 0.0], [0.002, 0.0, 0.0]])
    q = np.array([[1.0, 0.0, 0.0, 0.0], [np.cos(0.005), np.sin(0.005), 0.0, 0.0]])
    e_p, e_q = repeatability(p, q)
    assert e_p == pytest.approx(np.sqrt(2 * 0.001**2 / 1))
    assert e_q == pytest.approx(np.sqrt(2 * 0.005**2))  # ϑ = 2‖Log‖ = 0.005 each side


def test_bench_loop_explains_a_missing_segmentation_model_and_bad_threads(data, capsys) -> None:
    assert main(["bench", "loop", "--data", str(data), "--ticks", "10", "--json"]) == 2
    err = capsys.readouterr().err
    assert "segmentation" in err.lower() and "train" in err.lower()
    assert main(["bench", "loop", "--data", str(data), "--seg-threads", "0", "--json"]) == 2
    assert "threads" in capsys.readouterr().err


def test_the_move_to_the_start_pose_goes_through_the_setup_hook(data) -> None:
    # the studio paces and publishes these ticks (they used to run inside one loop slot) and
    # serves its emergency stop between them: an interruption there ends the scan before the
    # policy commands anything, and nothing is recorded
    from server.pipelines.scan_config import ScanHooks, ScanInterrupted

    seen: list[float] = []
    rig = SimRig("A", seed=5)

    def setup_tick(obs) -> None:
        seen.append(float(obs.t_s))
        if len(seen) == 3:
            raise ScanInterrupted("emergency_stop", "stopped during the set-up")

    try:
        report = run_scan(
            data,
            ScanRunConfig(seed=5, seg_model="truth"),
            rig=rig,
            hooks=ScanHooks(on_setup_tick=setup_tick),
        )
        assert len(seen) == 3 and seen[0] < seen[1] < seen[2]  # one call per rig tick
        assert report.outcome == "emergency_stop" and not report.success
        assert report.ticks == 0 and report.session == ""  # the policy never stepped
        held = rig.observe().T_base_probe
        for _ in range(10):  # no target of the policy's: the arm goes on to the start pose only
            obs = rig.tick()
        assert np.linalg.norm(obs.T_base_probe[:3, 3] - held[:3, 3]) < 0.01
    finally:
        rig.close()
