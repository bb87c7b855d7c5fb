"""The phantom frame {W} (Sec. 1.1) and the demo transform of Eq. (18).

{W} is built from three landmark positions given in the base frame {B} (metres):

* origin at the navel;
* ``z_W = z_B`` (the base z axis, up);
* ``x_W`` perpendicular to ``z_W`` and to ``m``, the vector from the navel to the midpoint of the
  two nipples: ``x_W = normalise(m × z_B)``;
* ``y_W = z_W × x_W`` (right-handed). With this choice of sign ``y_W`` is the horizontal part of
  ``m``: it points from the navel towards the nipple midpoint (cranially), and ``x_W`` points to
  the patient's **left** (towards the left nipple) for a patient lying face up.

Poses are 4x4 homogeneous matrices named ``T_<frame>_<body>`` (``T_base_W`` is the pose of {W} in
{B}); positions are in metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.errors import LearnerError

FloatArray = NDArray[np.float64]


class FrameError(LearnerError, ValueError):
    """Landmarks that do not define a frame, or a malformed pose."""


def _point(p: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(p, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise FrameError(f"{name} must be a finite (3,) position in metres, got {arr.shape}")
    return arr


def _poses(T: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(T, dtype=float)
    if arr.ndim < 2 or arr.shape[-2:] != (4, 4):
        raise FrameError(f"{name} must have shape (..., 4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FrameError(f"{name} contains NaN or inf")
    return arr


def phantom_frame(
    navel: ArrayLike, left_nipple: ArrayLike, right_nipple: ArrayLike, *, min_offset_m: float = 0.01
) -> FloatArray:
    """``T_base_W`` (4x4) from the navel and nipple positions in the base frame (Sec. 1.1).

    Args:
        navel: ``(3,)`` navel position in {B}, metres; the origin of {W}.
        left_nipple: ``(3,)`` patient's left nipple in {B}.
        right_nipple: ``(3,)`` patient's right nipple in {B}.
        min_offset_m: the horizontal distance from the navel to the nipple midpoint below which
            the x axis is undefined and a :class:`FrameError` is raised.

    Returns:
        ``(4, 4)`` pose of {W} in {B}.
    """
    origin = _point(navel, "navel")
    mid = 0.5 * (_point(left_nipple, "left_nipple") + _point(right_nipple, "right_nipple"))
    z = np.array([0.0, 0.0, 1.0])
    x = np.cross(mid - origin, z)
    norm = float(np.linalg.norm(x))
    if norm < min_offset_m:
        raise FrameError(
            "the nipple midpoint lies (almost) straight above or below the navel: the phantom "
            "frame's x axis is undefined; check the landmark positions"
        )
    x /= norm
    T = np.eye(4)
    T[:3, 0] = x
    T[:3, 1] = np.cross(z, x)
    T[:3, 2] = z
    T[:3, 3] = origin
    return T


def invert_pose(T: ArrayLike) -> FloatArray:
    """Inverse of rigid transforms ``(..., 4, 4)``: ``[Rᵀ, -Rᵀ p; 0, 1]``."""
    arr = _poses(T, "T")
    out = np.zeros_like(arr)
    Rt = np.swapaxes(arr[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, arr[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def to_phantom_frame(T_base_E: ArrayLike, T_base_W: ArrayLike) -> FloatArray:
    """Eq. (18): ``T_W_E = (T_base_W)⁻¹ · T_base_E`` for a whole trajectory ``(T, 4, 4)``."""
    return invert_pose(T_base_W) @ _poses(T_base_E, "T_base_E")


def to_base_frame(T_W_E: ArrayLike, T_base_W: ArrayLike) -> FloatArray:
    """Inverse of Eq. (18): ``T_base_E = T_base_W · T_W_E`` for ``(T, 4, 4)`` or ``(4, 4)``."""
    return _poses(T_base_W, "T_base_W") @ _poses(T_W_E, "T_W_E")
