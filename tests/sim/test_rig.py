"""SimRig: the rig Protocol, rates, determinism, bounded motion, and bad input."""

import dataclasses
import math

import numpy as np
import pytest

from learner.rig import Rig, RigObservation
from sim.admittance import AdmittanceConfig
from sim.errors import CommandError, PlacementError, SimError, UnreachableError
from sim.rig import SimObservation, SimRig


@pytest.fixture
def rig():
    r = SimRig("A", seed=0, ultrasound=False)
    yield r
    r.close()


def _probe_down(rig: SimRig, x_ph: float, y_ph: float, lift_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rig.phantom.T_base_phantom[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = rig.phantom.skin_point_base(x_ph, y_ph) + np.array([0.0, 0.0, lift_m])
    return T


def test_satisfies_the_rig_protocol(rig):
    as_protocol: object = rig
    assert isinstance(as_protocol, Rig)
    fields = {f.name for f in dataclasses.fields(SimObservation)}
    assert set(RigObservation.__annotations__) <= fields
    assert {"liver_mask_truth", "coupled_fraction"} <= fields
    obs = rig.observe()
    assert obs.T_base_probe.shape == (4, 4) and obs.T_base_flange.shape == (4, 4)
    assert obs.wrench_raw.shape == (6,) and obs.wrench_filtered.shape == (6,)
    assert obs.joint_positions.shape == (6,) and obs.joint_velocities.shape == (6,)
    assert obs.ultrasound.shape == (256, 256) and obs.ultrasound.dtype == np.uint8
    assert obs.liver_mask_truth.shape == (256, 256)
    # probe = flange shifted 0.15 m along flange z
    np.testing.assert_allclose(
        obs.T_base_probe[:3, 3],
        obs.T_base_flange[:3, 3] + 0.15 * obs.T_base_flange[:3, 2],
        atol=1e-6,
    )


def test_twenty_ticks_are_one_second_of_125hz_servo(rig):
    for _ in range(20):
        obs = rig.tick()
    assert obs.t_s == pytest.approx(1.0)
    assert rig.observe() is obs


def test_far_target_is_approached_at_bounded_speed(rig):
    start = rig.observe().T_base_probe[:3, 3].copy()
    target = _probe_down(rig, 0.25, 0.05, 0.03)
    rig.command_pose(target)
    obs = rig.tick()
    moved = np.linalg.norm(obs.T_base_probe[:3, 3] - start)
    assert moved <= rig.servo.max_linear_speed_m_s * 0.05 + 2e-3  # no jump
    assert np.all(np.abs(obs.joint_velocities) <= np.radians([180] * 3 + [360] * 3) + 1e-6)
    for _ in range(60):
        obs = rig.tick()
    assert np.linalg.norm(obs.T_base_probe[:3, 3] - target[:3, 3]) < 1e-3
    dr = np.arccos(np.clip((np.trace(obs.T_base_probe[:3, :3].T @ target[:3, :3]) - 1) / 2, -1, 1))
    assert math.degrees(dr) < 0.5


def test_same_seed_same_run_and_other_seed_differs():
    def run(seed):
        r = SimRig("B", seed=seed, ultrasound=False)
        try:
            r.command_pose(_probe_down(r, 0.08, 0.0, 0.005))
            r.set_admittance(True)
            out = []
            for _ in range(30):
                o = r.tick()
                out.append(
                    np.concatenate([o.wrench_raw, o.T_base_probe.ravel(), o.joint_positions])
                )
            return np.array(out)
        finally:
            r.close()

    a, b, c = run(11), run(11), run(12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def _still_running(rig, target_before):
    t0 = rig.observe().t_s
    obs = rig.tick()
    assert obs.t_s > t0
    np.testing.assert_array_equal(rig.target_pose, target_before)


def test_nan_command_is_rejected_and_sim_keeps_running(rig):
    before = rig.target_pose
    T = _probe_down(rig, 0.1, 0.0, 0.02)
    T[0, 3] = np.nan
    with pytest.raises(CommandError, match="NaN"):
        rig.command_pose(T)
    _still_running(rig, before)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.eye(3), r"\(4, 4\)"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), "not a rigid transform"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "not a rigid transform"),
        ("pose", "array of numbers"),
    ],
)
def test_malformed_command_is_rejected(rig, bad, match):
    before = rig.target_pose
    with pytest.raises(CommandError, match=match):
        rig.command_pose(bad)
    _still_running(rig, before)


def test_target_outside_workspace_is_rejected_and_arm_does_not_move(rig):
    before = rig.target_pose
    q_before = rig.observe().joint_positions.copy()
    far = _probe_down(rig, 0.1, 0.0, 0.02)
    far[:3, 3] = [1.5, 0.2, 0.1]
    with pytest.raises(UnreachableError, match="outside the workspace"):
        rig.command_pose(far)
    edge = _probe_down(rig, 0.1, 0.0, 0.02)
    edge[:3, 3] = [0.0, 0.58, 0.25]  # inside the box, beyond the arm
    with pytest.raises(UnreachableError, match="reach"):
        rig.command_pose(edge)
    _still_running(rig, before)
    np.testing.assert_allclose(rig.observe().joint_positions, q_before, atol=1e-3)


def test_unknown_placement_is_a_clear_error():
    with pytest.raises(PlacementError, match="unknown phantom placement"):
        SimRig("C")
    with pytest.raises(PlacementError, match="scale"):
        SimRig("A", scale=3.0)
    r = SimRig("-0.10,0.32,8", seed=0, ultrasound=False)  # explicit placement still works
    try:
        assert r.tick().t_s > 0
    finally:
        r.close()


def test_bad_admittance_force_is_rejected(rig):
    with pytest.raises(CommandError, match="admittance force"):
        rig.set_admittance(True, force_n=float("nan"))
    assert not rig.admittance_enabled


def test_stop_holds_the_current_pose(rig):
    rig.command_pose(_probe_down(rig, 0.25, 0.05, 0.03))
    for _ in range(3):
        rig.tick()
    rig.stop()
    p0 = rig.tick().T_base_probe[:3, 3].copy()
    for _ in range(10):
        obs = rig.tick()
    assert np.linalg.norm(obs.T_base_probe[:3, 3] - p0) < 5e-3  # decelerates, then holds
    a = rig.tick().T_base_probe[:3, 3]
    assert np.linalg.norm(rig.tick().T_base_probe[:3, 3] - a) < 1e-5


def test_other_thread_is_refused(rig):
    import threading

    errors = []

    def call():
        try:
            rig.tick()
        except SimError as exc:
            errors.append(exc)

    t = threading.Thread(target=call)
    t.start()
    t.join()
    assert errors and "thread" in str(errors[0])


@pytest.mark.slow
def test_ultrasound_is_wired_and_couples_when_pressed():
    r = SimRig("A", seed=0, admittance=AdmittanceConfig(z_reference="target"))
    try:
        assert r.ultrasound_enabled
        assert r.phantom._anatomy is not None  # loaded with the rig, not in the first contact tick
        lifted = r.observe()
        assert lifted.coupled_fraction == 0.0 and not lifted.in_contact
        assert lifted.ultrasound[:128].max() == 0  # no echo: at most the receiver's deep noise
        r.command_pose(r.phantom.standard_plane_base())
        r.set_admittance(True)
        for _ in range(80):
            obs = r.tick()
        assert obs.in_contact and abs(obs.wrench_filtered[2] - 14.0) < 1.0
        assert obs.coupled_fraction > 0.9
        assert obs.ultrasound.mean() > 5 and obs.liver_mask_truth.any()  # the left lobe
    finally:
        r.close()


def test_realtime_paces_ticks_to_the_wall_clock():
    import time

    r = SimRig("A", seed=0, ultrasound=False, realtime=True)
    try:
        r.tick()
        t0 = time.perf_counter()
        for _ in range(4):
            r.tick()
        assert time.perf_counter() - t0 >= 4 * 0.05 - 0.01  # never faster than 20 Hz
    finally:
        r.close()
