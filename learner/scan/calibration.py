"""Eye-to-hand calibration of the fixed RGB-D camera (Sec. 1.1): estimate ``T_base_camera``.

The arm presents an ArUco marker fixed to its flange at a set of poses; at pose i the camera sees
the marker at ``B_i = T_camera_marker`` and the arm reports ``A_i = T_base_flange``. With the
unknown constant ``X = T_base_camera`` and ``Y = T_flange_marker``::

    A_i · Y = X · B_i        (the AX = XB problem in its eye-to-hand form)

OpenCV's ``calibrateHandEye`` solves it when given ``A_i⁻¹`` in place of the gripper poses; the
estimate is then refined by non-linear least squares over all views. The marker's translation
from PnP is corrected with the depth image (a 4 cm marker at ~0.8 m gives poor PnP depth), which
makes the estimate millimetre-accurate. The error against the simulator's true camera pose is a
figure for the report only (it is computed in ``server``, never used here).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from learner.errors import LearnerError
from learner.rig import RGBDFrame, Rig

FloatArray = NDArray[np.float64]

ARUCO_DICTIONARY = cv2.aruco.DICT_4X4_50


class CalibrationError(LearnerError):
    """Too few usable views, or a stored calibration that cannot be read."""


@dataclass(frozen=True)
class MarkerSpec:
    """The calibration marker the arm presents (its pose on the flange is *not* needed)."""

    marker_id: int = 10
    side_m: float = 0.05
    dictionary: int = ARUCO_DICTIONARY


def detect_markers(rgb: np.ndarray, *, dictionary: int = ARUCO_DICTIONARY) -> dict[int, FloatArray]:
    """ArUco corners per marker id in an RGB image.

    Args:
        rgb: (H, W, 3) uint8 image.
        dictionary: an OpenCV predefined dictionary id.

    Returns:
        {id: (4, 2) corner pixels (top-left, top-right, bottom-right, bottom-left)}; a marker
        seen twice keeps its first detection.
    """
    gray = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    # Each cell's bit is read from 8×8 pixels of the marker warped flat, not OpenCV's 4×4: a
    # landmark on the phantom's flank, seen edge-on (2 px per cell across), decodes then
    # (placement -0.151, 0.273, -8.7°: the right nipple was never found). Only the decoding
    # changes: a marker found either way has the same corners, at the same cost.
    params.perspectiveRemovePixelPerCell = 8
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dictionary), params)
    corners, ids, _ = detector.detectMarkers(gray)
    found: dict[int, FloatArray] = {}
    if ids is None:
        return found
    for c, i in zip(corners, ids.ravel(), strict=True):
        found.setdefault(int(i), np.asarray(c, dtype=float).reshape(4, 2))
    return found


def depth_at(depth_m: np.ndarray, u: float, v: float, *, window: int = 2) -> float:
    """Median valid depth in a (2·window+1)² patch around pixel (u, v); NaN if none is valid."""
    h, w = depth_m.shape
    iu, iv = round(u), round(v)
    if not (0 <= iu < w and 0 <= iv < h):
        return float("nan")
    patch = depth_m[max(iv - window, 0) : iv + window + 1, max(iu - window, 0) : iu + window + 1]
    valid = patch[np.isfinite(patch) & (patch > 0)]
    return float(np.median(valid)) if valid.size else float("nan")


def back_project(u: float, v: float, depth: float, K: np.ndarray) -> FloatArray:
    """(3,) camera-frame point of pixel (u, v) at `depth` along the optical axis (pinhole)."""
    return np.array([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth])


def marker_pose_camera(
    corners: np.ndarray, K: np.ndarray, side_m: float, depth_m: np.ndarray | None = None
) -> FloatArray | None:
    """``T_camera_marker`` (4, 4) from the marker corners by PnP, its depth from the depth image.

    Returns None when PnP fails.
    """
    s = side_m / 2.0
    obj = np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])
    ok, rvec, tvec = cv2.solvePnP(
        obj, corners.astype(np.float64), K.astype(np.float64), None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    if depth_m is not None:
        u, v = corners.mean(axis=0)
        d = depth_at(depth_m, u, v)
        if np.isfinite(d):
            T[:3, 3] = back_project(u, v, d, K)
    return T


@dataclass(frozen=True)
class HandEyeCalibration:
    """Estimated camera pose in the base frame and the fit's own consistency figures.

    Attributes:
        T_base_camera: (4, 4) estimate of the camera pose in the base frame.
        T_flange_marker: (4, 4) estimate of the marker pose on the flange.
        n_views: views used.
        residual_mm: RMS position residual of ``A_i Y`` against ``X B_i``.
        residual_deg: RMS rotation residual.
        method: how it was solved.
    """

    T_base_camera: FloatArray
    T_flange_marker: FloatArray
    n_views: int
    residual_mm: float
    residual_deg: float
    method: str = "opencv-park+least-squares"

    def to_json(self) -> dict[str, object]:
        d = asdict(self)
        d["T_base_camera"] = self.T_base_camera.tolist()
        d["T_flange_marker"] = self.T_flange_marker.tolist()
        return d

    @classmethod
    def from_json(cls, d: dict[str, object]) -> HandEyeCalibration:
        try:
            return cls(
                T_base_camera=np.asarray(d["T_base_camera"], dtype=float).reshape(4, 4),
                T_flange_marker=np.asarray(d["T_flange_marker"], dtype=float).reshape(4, 4),
                n_views=int(d["n_views"]),  # type: ignore[call-overload]
                residual_mm=float(d["residual_mm"]),  # type: ignore[arg-type]
                residual_deg=float(d["residual_deg"]),  # type: ignore[arg-type]
                method=str(d.get("method", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"not a hand-eye calibration record ({exc})") from None

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> HandEyeCalibration:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(
                f"{path}: cannot read the calibration ({exc}); re-run it with "
                "`liverscan scan --recalibrate`"
            ) from None
        return cls.from_json(data)


def _T(rotvec: np.ndarray, t: np.ndarray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _residuals(A: np.ndarray, B: np.ndarray, X: np.ndarray, Y: np.ndarray) -> FloatArray:
    """(n, 6): position (m) and rotation-vector (rad) of ``(X B_i)⁻¹ A_i Y`` per view."""
    out = np.empty((len(A), 6))
    for i in range(len(A)):
        lhs = A[i] @ Y
        rhs = X @ B[i]
        E = np.linalg.inv(rhs) @ lhs
        out[i, :3] = lhs[:3, 3] - rhs[:3, 3]
        out[i, 3:] = Rotation.from_matrix(E[:3, :3]).as_rotvec()
    return out


def solve_eye_to_hand(
    T_base_flange: Sequence[np.ndarray], T_camera_marker: Sequence[np.ndarray]
) -> HandEyeCalibration:
    """Solve ``A_i Y = X B_i`` for ``X = T_base_camera`` and ``Y = T_flange_marker``.

    Args:
        T_base_flange: n (4, 4) flange poses ``A_i`` (n >= 3, with rotations about
            different axes).
        T_camera_marker: n (4, 4) marker poses ``B_i`` seen by the camera.

    Raises:
        CalibrationError: fewer than 3 views or mismatched lengths.
    """
    A = np.asarray(T_base_flange, dtype=float)
    B = np.asarray(T_camera_marker, dtype=float)
    if A.shape != B.shape or A.ndim != 3 or A.shape[1:] != (4, 4):
        raise CalibrationError(f"need matching (n, 4, 4) pose lists, got {A.shape} and {B.shape}")
    if len(A) < 3:
        raise CalibrationError(
            f"hand-eye calibration needs at least 3 usable views, got {len(A)}: is the "
            "calibration marker visible to the camera?"
        )
    A_inv = np.linalg.inv(A)
    R_x, t_x = cv2.calibrateHandEye(
        [a[:3, :3] for a in A_inv],
        [a[:3, 3] for a in A_inv],
        [b[:3, :3] for b in B],
        [b[:3, 3] for b in B],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    X0 = np.eye(4)
    X0[:3, :3] = R_x
    X0[:3, 3] = np.asarray(t_x).ravel()
    # Y from each view given X, averaged (rotation by the chordal mean).
    Ys = np.array([A_inv[i] @ X0 @ B[i] for i in range(len(A))])
    Y0 = np.eye(4)
    Y0[:3, :3] = Rotation.from_matrix(Ys[:, :3, :3]).mean().as_matrix()
    Y0[:3, 3] = Ys[:, :3, 3].mean(axis=0)

    lever_m = 0.01  # a rotation residual weighs like the position error it causes at 1 cm

    def fun(z: np.ndarray) -> np.ndarray:
        r = _residuals(A, B, _T(z[:3], z[3:6]), _T(z[6:9], z[9:12]))
        r[:, 3:] *= lever_m
        return r.ravel()

    z0 = np.concatenate(
        [
            Rotation.from_matrix(X0[:3, :3]).as_rotvec(),
            X0[:3, 3],
            Rotation.from_matrix(Y0[:3, :3]).as_rotvec(),
            Y0[:3, 3],
        ]
    )
    sol = least_squares(fun, z0, loss="soft_l1", f_scale=0.003)
    X = _T(sol.x[:3], sol.x[3:6])
    Y = _T(sol.x[6:9], sol.x[9:12])
    r = _residuals(A, B, X, Y)
    return HandEyeCalibration(
        T_base_camera=X,
        T_flange_marker=Y,
        n_views=len(A),
        residual_mm=float(np.sqrt(np.mean(np.sum(r[:, :3] ** 2, axis=1))) * 1e3),
        residual_deg=float(np.degrees(np.sqrt(np.mean(np.sum(r[:, 3:] ** 2, axis=1))))),
    )


def calibration_poses(
    center_base: np.ndarray,
    R_base_probe: np.ndarray,
    *,
    n: int = 16,
    spread_m: float = 0.05,
    tilt_deg: float = 15.0,
    rng: np.random.Generator,
) -> list[FloatArray]:
    """n probe poses around a centre with random offsets and tilts (rotation axes must vary)."""
    poses = []
    for _ in range(n):
        T = np.eye(4)
        rv = rng.normal(size=3)
        rv *= np.radians(tilt_deg) * rng.uniform(0.4, 1.0) / np.linalg.norm(rv)
        T[:3, :3] = Rotation.from_rotvec(rv).as_matrix() @ R_base_probe
        T[:3, 3] = np.asarray(center_base, dtype=float) + rng.uniform(-spread_m, spread_m, 3)
        poses.append(T)
    return poses


def _settle(rig: Rig, *, max_ticks: int, tol_m: float = 2e-4) -> None:
    prev = rig.observe().T_base_flange[:3, 3].copy()
    for _ in range(max_ticks):
        cur = rig.tick().T_base_flange[:3, 3]
        if float(np.linalg.norm(cur - prev)) < tol_m:
            return
        prev = cur.copy()


def collect_view(frame: RGBDFrame, spec: MarkerSpec) -> FloatArray | None:
    """``T_camera_marker`` of the calibration marker in one frame, or None if not seen."""
    corners = detect_markers(frame.rgb, dictionary=spec.dictionary).get(spec.marker_id)
    if corners is None:
        return None
    return marker_pose_camera(corners, np.asarray(frame.K, dtype=float), spec.side_m, frame.depth_m)


def calibrate(
    rig: Rig,
    poses: Sequence[np.ndarray],
    *,
    spec: MarkerSpec = MarkerSpec(),
    settle_ticks: int = 60,
) -> HandEyeCalibration:
    """Drive the arm through `poses` (probe poses in base), detect the marker, solve AX = XB.

    Poses the arm cannot reach, or where the marker is not seen, are skipped.

    Raises:
        CalibrationError: fewer than 3 usable views.
    """
    A: list[np.ndarray] = []
    B: list[np.ndarray] = []
    for T in poses:
        try:
            rig.command_pose(np.asarray(T, dtype=float))
        except Exception:  # the rig refused this pose: skip it
            continue
        _settle(rig, max_ticks=settle_ticks)
        view = collect_view(rig.rgbd(), spec)
        if view is None:
            continue
        A.append(rig.observe().T_base_flange.copy())
        B.append(view)
    rig.stop()
    return solve_eye_to_hand(A, B)
