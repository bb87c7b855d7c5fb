"""Phantom frame {W} (Sec. 1.1) and the Eq. (18) transform of whole trajectories."""

import numpy as np
import pytest

from learner.frames import FrameError, invert_pose, phantom_frame, to_base_frame, to_phantom_frame
from learner.manifold import matrix_from_quat, quat_normalize


def supine_landmarks(yaw: float, offset: np.ndarray) -> tuple[np.ndarray, ...]:
    """Navel and nipples of a patient lying face up, head along the rotated +y of the base."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    navel = np.array([0.0, 0.0, 0.0])
    left = np.array([0.10, 0.25, 0.04])  # the patient's left is +x for head +y, face up
    right = np.array([-0.10, 0.25, 0.04])
    return tuple(Rz @ p + offset for p in (navel, left, right))


def test_frame_axes_follow_the_definition() -> None:
    offset = np.array([0.4, -0.1, 0.05])
    navel, left, right = supine_landmarks(0.4, offset)
    T = phantom_frame(navel, left, right)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, 3], navel)
    np.testing.assert_allclose(R[:, 2], [0, 0, 1])
    mid = 0.5 * (left + right) - navel
    assert abs(R[:, 0] @ mid) < 1e-12  # x ⟂ (navel -> nipple midpoint)
    assert R[:, 1] @ mid > 0  # y points towards the nipples
    assert R[:, 0] @ (left - right) > 0  # x points to the patient's left
    # The landmarks have the same coordinates in W whatever the placement.
    T0 = phantom_frame(*supine_landmarks(0.0, np.zeros(3)))
    for p, p0 in zip((navel, left, right), supine_landmarks(0.0, np.zeros(3)), strict=True):
        np.testing.assert_allclose(
            invert_pose(T) @ np.r_[p, 1], invert_pose(T0) @ np.r_[p0, 1], atol=1e-12
        )


def test_trajectory_round_trip() -> None:
    rng = np.random.default_rng(0)
    T_base_W = phantom_frame(*supine_landmarks(-1.1, np.array([0.3, 0.2, 0.0])))
    traj = np.tile(np.eye(4), (300, 1, 1))
    traj[:, :3, :3] = matrix_from_quat(quat_normalize(rng.standard_normal((300, 4))))
    traj[:, :3, 3] = rng.uniform(-0.5, 0.5, (300, 3))
    T_W = to_phantom_frame(traj, T_base_W)
    np.testing.assert_allclose(to_base_frame(T_W, T_base_W), traj, atol=1e-12)
    # Eq. (18) literally, one pose.
    np.testing.assert_allclose(T_W[7], np.linalg.inv(T_base_W) @ traj[7], atol=1e-12)
    np.testing.assert_allclose(
        invert_pose(traj) @ traj, np.tile(np.eye(4), (300, 1, 1)), atol=1e-12
    )


def test_bad_landmarks_raise() -> None:
    with pytest.raises(FrameError, match="undefined"):
        phantom_frame([0, 0, 0], [0, 0, 0.1], [0, 0, 0.2])
    with pytest.raises(FrameError, match="navel"):
        phantom_frame([0, 0], [1, 0, 0], [1, 1, 0])
    with pytest.raises(FrameError, match="NaN"):
        to_phantom_frame(np.full((4, 4), np.nan), np.eye(4))
    with pytest.raises(FrameError, match=r"\(\.\.\., 4, 4\)"):
        to_base_frame(np.eye(3), np.eye(4))
