"""Force and plane figures in scan reports: the plane error split, S2 steady force, switch step,
Fig. 10 with S1 / switch / S2, and the paper's controller still selectable for comparison."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _scan_setup import fast_library

from server.pipelines.evaluate_scan import EvaluateScanConfig, evaluate_scans
from server.pipelines.scan_config import ScanRunConfig
from server.pipelines.scan_runner import STEADY_SKIP_TICKS, plane_error_split, steady_force
from sim.phantom import Phantom


def test_plane_error_split_is_along_the_plane_axis_and_across_it() -> None:
    plane = Phantom("B").standard_plane_base()
    z = plane[:3, 2]
    across = np.cross(z, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    T = plane.copy()
    T[:3, 3] += 0.0012 * z - 0.0005 * across
    axial, lateral = plane_error_split(T, plane)
    assert axial == pytest.approx(1.2) and lateral == pytest.approx(0.5)
    assert math.hypot(axial, lateral) == pytest.approx(
        np.linalg.norm(T[:3, 3] - plane[:3, 3]) * 1e3
    )
    assert plane_error_split(plane, plane) == (0.0, 0.0)


def test_steady_force_leaves_out_the_first_second() -> None:
    first_second = [20.0] * STEADY_SKIP_TICKS  # the switch transient
    mean, std = steady_force([*first_second, 13.9, 14.1, 13.9, 14.1])
    assert mean == pytest.approx(14.0) and std == pytest.approx(0.1)
    assert all(math.isnan(v) for v in steady_force(first_second))


def test_admittance_choice_is_checked() -> None:
    assert ScanRunConfig(admittance="paper").admittance_config().z_reference == "held"
    assert ScanRunConfig(admittance="ours").admittance_config().z_reference == "target"
    from server.errors import BadArgument

    with pytest.raises(BadArgument, match="force controller must be one of ours, paper"):
        ScanRunConfig(admittance="pid")
    with pytest.raises(BadArgument, match="force controller"):
        EvaluateScanConfig(admittance="pid")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return fast_library(tmp_path_factory, count=8)


@pytest.mark.slow
def test_force_and_plane_columns_and_fig10_against_the_paper_controller(data, tmp_path) -> None:
    reports = {}
    for name in ("ours", "paper"):
        out = tmp_path / name
        config = EvaluateScanConfig(
            strategies=("A",), runs=1, out=out, fig11=False, seg_model="truth", admittance=name
        )
        reports[name] = evaluate_scans(data, config)
        assert (out / "fig10_force_s1_s2.png").is_file()
        assert "switch step (N)" in (out / "report.md").read_text()
    ours = reports["ours"]["runs_detail"]["A"][0]
    paper = reports["paper"]["runs_detail"]["A"][0]
    for run in (ours, paper):
        assert run["success"], run["message"]
        split = math.hypot(run["plane_error_axial_mm"], run["plane_error_lateral_mm"])
        assert split == pytest.approx(run["plane_error_mm"], rel=1e-6)
        assert run["force_target_n"] == 14.0 and run["force_max_n"] < 20.0
    # the contract keys: steady = S2 after its first second (S1 has keys of its own)
    for run in (ours, paper):
        assert run["force_steady_mean_n"] == run["force_s2_steady_mean_n"]
        assert run["force_steady_std_n"] == run["force_s2_steady_std_n"]
        assert math.isfinite(run["force_s1_steady_mean_n"])
    # ours: on the target in S2, no step at the switch; the paper's law keeps its sliding error
    assert abs(ours["force_s2_steady_mean_n"] - 14.0) < 0.1
    assert ours["force_s2_steady_std_n"] < 0.3 and ours["force_switch_step_n"] < 2.0
    assert paper["force_s2_steady_mean_n"] - 14.0 > 0.15
    # the ground truth agrees with the physics: a scan ends on the plane along the axis
    assert abs(ours["plane_error_axial_mm"]) < 1.0
    row = reports["ours"]["table3"]["A"]
    assert row["force_switch_step_max_n"] == pytest.approx(ours["force_switch_step_n"])


def test_hand_guiding_carries_the_admittance_offset_over_each_command() -> None:
    from types import SimpleNamespace

    from server.studio.guide import GuideController

    calls: list[str] = []

    class Rig:
        def set_admittance(self, enabled: bool, *, force_n: float = 14.0) -> None:
            calls.append(f"admittance {enabled}")

        def rebase_admittance(self) -> None:
            calls.append("rebase")

        def command_pose(self, T: np.ndarray) -> None:
            calls.append("command")

        def stop(self) -> None:
            calls.append("stop")

    guide = GuideController()
    T = np.eye(4)
    target = T.copy()
    target[:3, 3] += [0.01, 0.0, -0.005]  # the gizmo's height is not the skin's
    guide.set_target(target)
    guide.before_tick(Rig(), SimpleNamespace(in_contact=False, T_base_probe=T))
    assert calls == ["command"]  # in the air: no admittance, nothing to carry over
    calls.clear()
    guide.before_tick(Rig(), SimpleNamespace(in_contact=True, T_base_probe=T))
    assert calls == ["admittance True", "rebase", "command"]


def _guide_up_the_slope(admittance) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Hand guiding on the simulator: the gizmo slides 5 cm up the sloped midline at 1 cm/s,
    held 5 mm into the body (a hand pressing down, not the skin's height); returns the
    filtered force once in contact for a second."""
    from server.studio.guide import GuideController
    from sim.rig import SimRig

    rig = SimRig("A", seed=8, ultrasound=False, admittance=admittance)
    try:
        R = rig.phantom.T_base_phantom[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        guide = GuideController()

        def gizmo(x_ph: float) -> np.ndarray:
            T = rig.phantom.pressed_pose_base(x_ph, 0.0, R)
            T[:3, 3] += 0.005 * T[:3, 2]
            return T

        above = gizmo(0.06)
        above[:3, 3] -= 0.03 * above[:3, 2]
        guide.set_target(above)
        obs = rig.observe()
        for _ in range(60):
            guide.before_tick(rig, obs)
            obs = rig.tick()
        forces: list[float] = []
        n = round(0.05 / 0.01 * 20)
        for k in range(-40, n + 1):  # 2 s pressing down, then the slide
            guide.set_target(gizmo(0.06 + 0.05 * max(k, 0) / n))
            guide.before_tick(rig, obs)
            obs = rig.tick()
            if k >= 0:
                assert obs.in_contact and not guide.last_error
                forces.append(float(obs.wrench_filtered[2]))
        guide.release(rig)
        return np.array(forces[20:])
    finally:
        rig.close()


@pytest.mark.slow
def test_guided_recording_holds_14n_while_the_hand_slides_up_the_slope() -> None:
    from sim.admittance import AdmittanceConfig

    ours = _guide_up_the_slope(AdmittanceConfig())
    paper = _guide_up_the_slope(AdmittanceConfig.paper())
    print(
        f"\nguiding: ours {ours.mean():.3f} ± {ours.std():.3f} N, "
        f"paper {paper.mean():.3f} ± {paper.std():.3f} N"
    )
    assert abs(ours.mean() - 14.0) < 0.1 and ours.std() < 0.3 and ours.max() < 15.0
    assert paper.mean() - 14.0 > 0.2  # Eq. (20) as printed: D_a * speed * slope
