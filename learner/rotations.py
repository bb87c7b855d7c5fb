"""Rotations: the one set of conversions between rotation matrices, unit quaternions and rotation
vectors, rotation angles and the pose error.

Built on :class:`scipy.spatial.transform.Rotation`. Quaternions are ``wxyz`` (scalar first) and
canonical (``w >= 0``: q and -q are the same rotation); :func:`xyzw_from_wxyz` and
:func:`wxyz_from_xyzw` exist only for wire formats that put the scalar last (Foxglove's
``Quaternion``). Rotation vectors are axis · angle in radians.

Angles come from the norm of the rotation vector (scipy computes it as ``2 atan2(‖u‖, |w|)``), never
from ``acos((tr R - 1) / 2)``: near 0 that formula loses half the digits (for an angle of 1e-8 rad,
``(tr R - 1) / 2`` rounds to exactly 1 and acos returns 0), and near π it is as ill-conditioned.

All functions accept batches: matrices ``(..., 3, 3)``, quaternions ``(..., 4)``, rotation vectors
``(..., 3)``. The paper's logarithmic and exponential maps relative to a reference quaternion
(Eqs. 2, 14–17) live in :mod:`learner.manifold`, which uses these conversions.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from learner.errors import LearnerError

FloatArray = NDArray[np.float64]

_ORTHO_TOL = 1e-6


class QuaternionError(LearnerError, ValueError):
    """A malformed quaternion, tangent vector or rotation matrix."""


def _matrices(R: ArrayLike, *, check: bool) -> FloatArray:
    m = np.asarray(R, dtype=float)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise QuaternionError(f"rotation matrix must have shape (..., 3, 3), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise QuaternionError("rotation matrix contains NaN or inf")
    if check:
        ortho = np.abs(np.swapaxes(m, -1, -2) @ m - np.eye(3)).max(initial=0.0)
        if ortho > _ORTHO_TOL or np.any(np.linalg.det(m) < 0):
            raise QuaternionError("not a rotation matrix (not orthonormal or determinant -1)")
    return m


def _vectors(v: ArrayLike, n: int, what: str) -> FloatArray:
    arr = np.asarray(v, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise QuaternionError(f"{what} must have shape (..., {n}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise QuaternionError(f"{what} contains NaN or inf")
    return arr


def _from_matrix(m: FloatArray) -> Rotation:
    try:
        return Rotation.from_matrix(m.reshape(-1, 3, 3))
    except ValueError as exc:  # determinant <= 0
        raise QuaternionError(f"not a rotation matrix ({str(exc).split(' in ')[0]})") from None


def _from_quat(q: ArrayLike) -> Rotation:
    arr = _vectors(q, 4, "quaternion (wxyz)")
    if np.any(np.linalg.norm(arr, axis=-1) < 1e-12):
        raise QuaternionError("cannot normalise a zero quaternion")
    return Rotation.from_quat(arr.reshape(-1, 4), scalar_first=True)


def quat_from_matrix(R: ArrayLike, *, check: bool = True) -> FloatArray:
    """Canonical (``w >= 0``) unit quaternions ``(..., 4)`` wxyz from rotations ``(..., 3, 3)``.

    Args:
        R: rotation matrices.
        check: raise unless each matrix is orthonormal (``‖RᵀR - I‖ <= 1e-6``) with determinant
            +1. With False a slightly non-orthonormal matrix gives the quaternion of its nearest
            rotation (a recorder should not reject a pose for rounding).

    Raises:
        QuaternionError: wrong shape, NaN or inf, not a rotation.
    """
    m = _matrices(R, check=check)
    q = _from_matrix(m).as_quat(canonical=True, scalar_first=True)
    return q.reshape(*m.shape[:-2], 4)


def matrix_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` wxyz (normalised first).

    The closed form ``R = I + 2w[u]× + 2[u]×²`` written out, rather than scipy's: the same
    rotation (tested against scipy), and bit for bit what session files written earlier were
    read with, so old recordings load exactly as before.

    Raises:
        QuaternionError: wrong shape, NaN or inf, a zero quaternion.
    """
    arr = _vectors(q, 4, "quaternion (wxyz)")
    w, x, y, z = np.moveaxis(arr, -1, 0)
    norm = np.sqrt(x * x + y * y + z * z + w * w)  # this order: the bits of the earlier reader
    if np.any(norm < 1e-12):
        raise QuaternionError("cannot normalise a zero quaternion")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotvec_from_matrix(R: ArrayLike) -> FloatArray:
    """Rotation vectors ``(..., 3)`` (axis · angle, angle in [0, π]) of rotations (..., 3, 3)."""
    m = _matrices(R, check=False)
    return _from_matrix(m).as_rotvec().reshape(*m.shape[:-2], 3)


def matrix_from_rotvec(v: ArrayLike) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (radians)."""
    arr = _vectors(v, 3, "rotation vector")
    return Rotation.from_rotvec(arr.reshape(-1, 3)).as_matrix().reshape(*arr.shape[:-1], 3, 3)


def rotvec_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation vectors ``(..., 3)`` of quaternions ``(..., 4)`` wxyz; q and -q give the same."""
    arr = np.asarray(q, dtype=float)
    return _from_quat(arr).as_rotvec().reshape(*arr.shape[:-1], 3)


def quat_from_rotvec(v: ArrayLike) -> FloatArray:
    """Canonical unit quaternions ``(..., 4)`` wxyz of rotation vectors ``(..., 3)``."""
    arr = _vectors(v, 3, "rotation vector")
    q = Rotation.from_rotvec(arr.reshape(-1, 3)).as_quat(canonical=True, scalar_first=True)
    return q.reshape(*arr.shape[:-1], 4)


def rotation_angle_rad(R: ArrayLike) -> FloatArray:
    """Rotation angles ``(...)`` in [0, π] rad of rotations ``(..., 3, 3)``: ‖rotation vector‖."""
    m = _matrices(R, check=False)
    return np.asarray(_from_matrix(m).magnitude(), dtype=float).reshape(m.shape[:-2])


def angle_between_rad(R_a: ArrayLike, R_b: ArrayLike) -> FloatArray:
    """Angle ``(...)`` in [0, π] rad of the rotation taking ``R_a`` to ``R_b``: ``∠(R_aᵀ R_b)``."""
    a = _matrices(R_a, check=False)
    b = _matrices(R_b, check=False)
    return rotation_angle_rad(np.swapaxes(a, -1, -2) @ b)


class PoseError(NamedTuple):
    """How far apart two poses are: the translation in mm and the rotation angle in degrees."""

    translation_mm: float
    rotation_deg: float


def pose_error(T_a: ArrayLike, T_b: ArrayLike) -> PoseError:
    """Distance of the origins (mm) and angle of the relative rotation (deg) of two (4, 4) poses.

    Unpacks as ``err_mm, err_deg = pose_error(T_a, T_b)``.
    """
    a = np.asarray(T_a, dtype=float)
    b = np.asarray(T_b, dtype=float)
    dp_mm = float(np.linalg.norm(a[:3, 3] - b[:3, 3])) * 1e3
    return PoseError(dp_mm, math.degrees(float(angle_between_rad(a[:3, :3], b[:3, :3]))))


def xyzw_from_wxyz(q: ArrayLike) -> FloatArray:
    """Scalar-last ``(..., 4)`` from scalar-first quaternions (for wire formats only)."""
    return np.roll(np.asarray(q, dtype=float), -1, axis=-1)


def wxyz_from_xyzw(q: ArrayLike) -> FloatArray:
    """Scalar-first ``(..., 4)`` from scalar-last quaternions (for wire formats only)."""
    return np.roll(np.asarray(q, dtype=float), 1, axis=-1)
