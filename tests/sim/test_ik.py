"""IK: round trips, Jacobian, reach over the scan region, unreachable targets."""

import math

import numpy as np
import pybullet as pb
import pytest
from scipy.spatial.transform import Rotation

from sim.errors import UnreachableError
from sim.ik import IKSolver, pose_error, probe_jacobian, probe_pose, so3_log
from sim.phantom import Phantom
from sim.ur3 import REST_JOINTS_RAD, link_pose, load_ur3


def test_so3_log_inverts_rotation_vectors():
    rng = np.random.default_rng(0)
    for rv in [*rng.normal(size=(30, 3)), np.array([math.pi - 1e-6, 0, 0]), np.zeros(3)]:
        rv = rv if np.linalg.norm(rv) <= math.pi else rv / np.linalg.norm(rv) * 3.0
        R = Rotation.from_rotvec(rv).as_matrix()
        np.testing.assert_allclose(Rotation.from_rotvec(so3_log(R)).as_matrix(), R, atol=1e-6)


def test_jacobian_matches_finite_differences():
    q = REST_JOINTS_RAD + np.array([0.1, -0.2, 0.15, 0.3, -0.2, 0.5])
    T, J = probe_jacobian(q)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        T2 = probe_pose(q + dq)
        np.testing.assert_allclose((T2[:3, 3] - T[:3, 3]) / h, J[:3, i], atol=1e-5)
        np.testing.assert_allclose(so3_log(T2[:3, :3] @ T[:3, :3].T) / h, J[3:, i], atol=1e-5)


def test_round_trip_within_1mm_and_half_degree_checked_by_pybullet():
    client = pb.connect(pb.DIRECT)
    try:
        arm = load_ur3(client)
        rng = np.random.default_rng(7)
        ik = IKSolver(seed=3)
        for _ in range(25):
            q_true = REST_JOINTS_RAD + rng.uniform(-0.5, 0.5, 6)
            T = probe_pose(q_true)
            q = ik.solve(T, q_seed=REST_JOINTS_RAD + rng.uniform(-0.3, 0.3, 6))
            for j, qi in zip(arm.joints, q, strict=True):
                pb.resetJointState(arm.body, j, float(qi), physicsClientId=client)
            dp, dr = pose_error(T, link_pose(client, arm.body, arm.probe_link))
            assert dp < 1e-3 and math.degrees(dr) < 0.5
    finally:
        pb.disconnect(client)


def _probe_down(phantom: Phantom, x: float, y: float, tilt_deg: tuple[float, float]):
    yaw = math.radians(phantom.placement.yaw_deg)
    R = (
        Rotation.from_euler("z", yaw).as_matrix()
        @ np.diag([1.0, -1.0, -1.0])
        @ Rotation.from_euler("xy", np.radians(tilt_deg)).as_matrix()
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = phantom.skin_point_base(x, y)
    return T


@pytest.mark.parametrize("placement", ["A", "B"])
def test_scan_region_is_reachable_with_the_probe_down_and_tilted(placement):
    phantom = Phantom(placement)
    ik = IKSolver(seed=0)
    untilted, tilted, tilted_ok = 0, 0, 0
    for x in np.linspace(-0.02, 0.28, 4):
        for y in np.linspace(-0.06, 0.08, 3):
            ik.solve(_probe_down(phantom, x, y, (0.0, 0.0)), q_seed=REST_JOINTS_RAD)
            untilted += 1
            for tilt in [(25.0, 0.0), (0.0, 25.0), (0.0, -25.0), (-25.0, 0.0)]:
                tilted += 1
                try:
                    ik.solve(_probe_down(phantom, x, y, tilt), q_seed=REST_JOINTS_RAD)
                    tilted_ok += 1
                except UnreachableError:
                    pass
    assert untilted == 12
    assert tilted_ok / tilted >= 0.9  # the far corners at 25° tilt lie at the edge of reach


def test_unreachable_target_raises_with_advice():
    T = np.eye(4)
    T[:3, 3] = [0.9, 0.0, 0.1]
    with pytest.raises(UnreachableError, match="beyond the UR3's reach"):
        IKSolver(seed=0).solve(T, q_seed=REST_JOINTS_RAD)


def test_same_seed_same_solution():
    T = probe_pose(REST_JOINTS_RAD + 0.3)
    far = REST_JOINTS_RAD - 2.0
    a = IKSolver(seed=5).solve(T, q_seed=far)
    b = IKSolver(seed=5).solve(T, q_seed=far)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("placement", ["A", "B"])
def test_standard_plane_is_reachable(placement):
    T = Phantom(placement).standard_plane_base()
    q = IKSolver(seed=0).solve(T, q_seed=REST_JOINTS_RAD)
    dp, dr = pose_error(T, probe_pose(q))
    assert dp < 1e-3 and math.degrees(dr) < 0.5
