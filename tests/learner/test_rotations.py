"""The rotation module against scipy's `Rotation` on seeded random rotations, near 0 and near π."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from learner.rotations import (
    QuaternionError,
    angle_between_rad,
    matrix_from_quat,
    matrix_from_rotvec,
    pose_error,
    quat_from_matrix,
    quat_from_rotvec,
    rotation_angle_rad,
    rotvec_from_matrix,
    rotvec_from_quat,
    wxyz_from_xyzw,
    xyzw_from_wxyz,
)

N = 500


def _scipy_wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat(canonical=True, scalar_first=True)


@pytest.fixture()
def rots() -> Rotation:
    return Rotation.random(N, rng=np.random.default_rng(0))


def test_matrix_quat_round_trips_match_scipy(rots: Rotation) -> None:
    R = rots.as_matrix()
    q = quat_from_matrix(R)
    np.testing.assert_allclose(q, _scipy_wxyz(rots), atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(q), R, atol=1e-12)
    # the closed form of matrix_from_quat is scipy's rotation, from any scale of q
    np.testing.assert_allclose(matrix_from_quat(3.0 * q), rots.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_from_matrix(matrix_from_quat(q)), q, atol=1e-12)


def test_q_and_minus_q_are_the_same_rotation(rots: Rotation) -> None:
    q = _scipy_wxyz(rots)
    np.testing.assert_allclose(matrix_from_quat(-q), matrix_from_quat(q), atol=1e-15)
    np.testing.assert_allclose(rotvec_from_quat(-q), rotvec_from_quat(q), atol=1e-12)
    np.testing.assert_allclose(quat_from_matrix(matrix_from_quat(-q)), q, atol=1e-12)


def test_rotation_vectors_match_scipy(rots: Rotation) -> None:
    R, v = rots.as_matrix(), rots.as_rotvec()
    np.testing.assert_allclose(rotvec_from_matrix(R), v, atol=1e-12)
    np.testing.assert_allclose(matrix_from_rotvec(v), R, atol=1e-12)
    np.testing.assert_allclose(quat_from_rotvec(v), _scipy_wxyz(rots), atol=1e-12)
    np.testing.assert_allclose(rotvec_from_quat(_scipy_wxyz(rots)), v, atol=1e-12)
    np.testing.assert_allclose(rotation_angle_rad(R), rots.magnitude(), atol=1e-12)


def test_batches_keep_their_shape(rots: Rotation) -> None:
    R = rots.as_matrix().reshape(5, 100, 3, 3)
    assert quat_from_matrix(R).shape == (5, 100, 4)
    assert matrix_from_quat(quat_from_matrix(R)).shape == (5, 100, 3, 3)
    assert rotvec_from_matrix(R).shape == (5, 100, 3)
    assert rotation_angle_rad(R).shape == (5, 100)
    assert quat_from_matrix(np.eye(3)).shape == (4,)
    assert rotation_angle_rad(np.eye(3)).shape == ()


@pytest.mark.parametrize("angle", [1e-8, 1e-12, 1e-6])
def test_small_angles_are_exact_where_acos_is_not(angle: float) -> None:
    rng = np.random.default_rng(1)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(angle * axis).as_matrix()
    got = float(rotation_angle_rad(R))
    assert got == pytest.approx(angle, rel=1e-6)
    np.testing.assert_allclose(rotvec_from_matrix(R), angle * axis, rtol=1e-6, atol=0)
    acos = math.acos(min(1.0, (np.trace(R) - 1.0) / 2.0))
    if angle <= 1e-8:  # what the formula this module replaces gives: 0, or off by far more
        assert abs(acos - angle) > 0.1 * angle
    T_a, T_b = np.eye(4), np.eye(4)
    T_b[:3, :3] = R
    T_b[:3, 3] = [0.001, 0.0, 0.0]
    err = pose_error(T_a, T_b)
    assert err.translation_mm == pytest.approx(1.0)
    assert err.rotation_deg == pytest.approx(math.degrees(angle), rel=1e-6)


@pytest.mark.parametrize("delta", [0.0, 1e-9, 1e-6, 1e-3])
def test_angles_near_pi(delta: float) -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = math.pi - delta
        R = Rotation.from_rotvec(angle * axis).as_matrix()
        assert float(rotation_angle_rad(R)) == pytest.approx(angle, abs=1e-9)
        v = rotvec_from_matrix(R)
        # at π the axis is defined up to sign: v and -v are the same rotation
        np.testing.assert_allclose(matrix_from_rotvec(v), R, atol=1e-9)
        q = quat_from_matrix(R)
        assert q[0] >= 0 and q[0] == pytest.approx(math.sin(delta / 2), abs=1e-9)
        np.testing.assert_allclose(matrix_from_quat(q), R, atol=1e-12)


def test_angle_between_and_pose_error_match_scipy(rots: Rotation) -> None:
    a, b = rots[: N // 2], rots[N // 2 :]
    expected = (a.inv() * b).magnitude()
    np.testing.assert_allclose(
        angle_between_rad(a.as_matrix(), b.as_matrix()), expected, atol=1e-12
    )
    T_a, T_b = np.eye(4), np.eye(4)
    T_a[:3, :3], T_b[:3, :3] = a[0].as_matrix(), b[0].as_matrix()
    T_b[:3, 3] = [0.003, -0.004, 0.0]
    mm, deg = pose_error(T_a, T_b)  # unpacks as a tuple
    assert mm == pytest.approx(5.0) and deg == pytest.approx(math.degrees(expected[0]))
    assert pose_error(T_b, T_a) == pytest.approx(pose_error(T_a, T_b))


def test_wire_order_helpers_round_trip(rots: Rotation) -> None:
    q = _scipy_wxyz(rots)
    np.testing.assert_array_equal(xyzw_from_wxyz(q), rots.as_quat(canonical=True))
    np.testing.assert_array_equal(wxyz_from_xyzw(xyzw_from_wxyz(q)), q)


def test_bad_inputs_raise() -> None:
    with pytest.raises(QuaternionError, match=r"\(\.\.\., 3, 3\)"):
        quat_from_matrix(np.eye(4))
    with pytest.raises(QuaternionError, match="NaN"):
        quat_from_matrix(np.full((3, 3), np.nan))
    with pytest.raises(QuaternionError, match="not a rotation"):
        quat_from_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(QuaternionError, match="not a rotation"):
        quat_from_matrix(np.diag([1.0, 1.0, -1.0]), check=False)  # no nearest rotation exists
    with pytest.raises(QuaternionError, match="not a rotation"):
        quat_from_matrix(np.eye(3) * 1.01)
    # unchecked: a slightly scaled matrix gives its nearest rotation's quaternion
    np.testing.assert_allclose(quat_from_matrix(np.eye(3) * 1.01, check=False), [1, 0, 0, 0])
    with pytest.raises(QuaternionError, match="zero quaternion"):
        matrix_from_quat(np.zeros(4))
    with pytest.raises(QuaternionError, match=r"\(\.\.\., 3\)"):
        matrix_from_rotvec(np.zeros(4))
