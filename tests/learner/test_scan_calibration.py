"""Hand-eye calibration (eye-to-hand AX = XB) on synthetic poses with a known answer."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from learner.scan import CalibrationError, HandEyeCalibration, solve_eye_to_hand
from learner.scan.calibration import back_project, depth_at, marker_pose_camera


def _pose(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _views(n: int, rng: np.random.Generator, *, noise_m: float = 0.0, noise_rad: float = 0.0):
    X = _pose(np.array([np.pi * 0.9, 0.1, -0.2]), np.array([0.02, 0.52, 0.62]))  # base->camera
    Y = _pose(np.array([np.pi, 0.0, 0.0]), np.array([0.08, 0.0, 0.03]))  # flange->marker
    A, B = [], []
    for _ in range(n):
        rv = rng.normal(0, 0.3, 3) + np.array([np.pi, 0, 0])
        Ai = _pose(rv, rng.uniform(-0.05, 0.05, 3) + np.array([0, 0.3, 0.2]))
        Bi = np.linalg.inv(X) @ Ai @ Y
        Bi = Bi @ _pose(rng.normal(0, noise_rad, 3), np.zeros(3))  # PnP rotation noise
        Bi[:3, 3] += rng.normal(0, noise_m, 3)  # depth-based position noise
        A.append(Ai)
        B.append(Bi)
    return X, Y, A, B


def _err(T: np.ndarray, U: np.ndarray) -> tuple[float, float]:
    dp = float(np.linalg.norm(T[:3, 3] - U[:3, 3]))
    dr = float(np.linalg.norm(Rotation.from_matrix(T[:3, :3].T @ U[:3, :3]).as_rotvec()))
    return dp, dr


def test_exact_views_recover_camera_and_marker() -> None:
    X, Y, A, B = _views(10, np.random.default_rng(0))
    cal = solve_eye_to_hand(A, B)
    assert _err(cal.T_base_camera, X)[0] < 1e-6 and _err(cal.T_base_camera, X)[1] < 1e-6
    assert _err(cal.T_flange_marker, Y)[0] < 1e-6
    assert cal.residual_mm < 1e-3 and cal.n_views == 10


def test_noisy_views_and_an_outlier_stay_within_a_millimetre() -> None:
    X, _, A, B = _views(30, np.random.default_rng(1), noise_m=3e-4, noise_rad=0.01)
    B[3] = B[3] @ _pose(np.array([0.0, 0.5, 0.0]), np.zeros(3))  # a flipped PnP solution
    cal = solve_eye_to_hand(A, B)
    dp, dr = _err(cal.T_base_camera, X)
    assert dp < 3e-3 and np.degrees(dr) < 0.3
    # What matters: points in the workspace seen by the camera land where they are.
    p_base = np.array([[0.0, 0.3, 0.0, 1.0], [0.1, 0.25, -0.05, 1.0], [-0.1, 0.35, 0.1, 1.0]]).T
    mapped = cal.T_base_camera @ np.linalg.inv(X) @ p_base
    assert np.linalg.norm(mapped - p_base, axis=0).max() < 1.5e-3


def test_too_few_views_is_a_clear_error() -> None:
    _, _, A, B = _views(2, np.random.default_rng(2))
    with pytest.raises(CalibrationError, match="at least 3 usable views"):
        solve_eye_to_hand(A, B)
    with pytest.raises(CalibrationError, match="matching"):
        solve_eye_to_hand(A, B[:1])


def test_save_load_round_trip_and_bad_file(tmp_path) -> None:
    _, _, A, B = _views(6, np.random.default_rng(3))
    cal = solve_eye_to_hand(A, B)
    cal.save(tmp_path / "c.json")
    back = HandEyeCalibration.load(tmp_path / "c.json")
    np.testing.assert_allclose(back.T_base_camera, cal.T_base_camera)
    (tmp_path / "bad.json").write_text(json.dumps({"T_base_camera": [1, 2]}))
    with pytest.raises(CalibrationError, match="not a hand-eye calibration"):
        HandEyeCalibration.load(tmp_path / "bad.json")
    (tmp_path / "junk.json").write_text("{")
    with pytest.raises(CalibrationError, match="cannot read"):
        HandEyeCalibration.load(tmp_path / "junk.json")


def test_marker_pose_takes_its_depth_from_the_depth_image() -> None:
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    side, z = 0.04, 0.7
    corners_3d = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * side / 2 + [0, 0, z]
    corners = corners_3d[:, :2] / z * 600 + [320, 240]
    depth = np.full((480, 640), z + 0.003, np.float32)  # 3 mm depth bias
    T = marker_pose_camera(corners, K, side, depth)
    assert T is not None
    assert abs(T[2, 3] - (z + 0.003)) < 1e-6
    assert depth_at(depth, 1e4, 0) != depth_at(depth, 1e4, 0)  # NaN outside the image
    np.testing.assert_allclose(back_project(320, 240, 0.5, K), [0, 0, 0.5])
