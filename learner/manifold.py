"""Unit-quaternion maths on S^3 (wxyz order): product, Log/Exp maps, Riemannian mean, distance.

Implements the orientation handling of Sec. 2.2.1 and 2.2.4: the logarithmic map relative to a
reference quaternion (Eq. 2), the exponential map back (Eqs. 14–15), the Riemannian mean of the
demos' initial orientations (Eqs. 16–17) and the angular distance of Eq. (23).

Sign convention: q and -q are the same rotation. Every function that maps to the tangent space
first puts the relative quaternion ``q * conj(q_ref)`` on the hemisphere ``w >= 0``, so
``log_map(q, q_ref) == log_map(-q, q_ref)`` and ``|log_map| <= pi/2`` (half the rotation angle, as
in Eq. 2). All functions accept batches: quaternions are ``(..., 4)``, tangent vectors ``(..., 3)``.

The paper's tangent vector is half the rotation vector: ``quat_log(q) = rotvec(q) / 2`` and
``quat_exp(v)`` is the rotation by ``2 v``. Conversions to and from rotation matrices are
:mod:`learner.rotations`' (re-exported here), so there is one of each.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.rotations import QuaternionError, matrix_from_quat, quat_from_matrix

__all__ = [
    "IDENTITY_QUAT", "QuaternionError", "angular_distance", "exp_map", "log_map",
    "matrix_from_quat", "quat_canonical", "quat_conjugate", "quat_exp", "quat_from_matrix",
    "quat_log", "quat_multiply", "quat_normalize", "riemannian_mean",
]  # fmt: skip

FloatArray = NDArray[np.float64]

IDENTITY_QUAT: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])


def _as_quat(q: ArrayLike, name: str = "q") -> FloatArray:
    arr = np.asarray(q, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 4:
        raise QuaternionError(f"{name} must have shape (..., 4) in wxyz order, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise QuaternionError(f"{name} contains NaN or inf")
    return arr


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Scale quaternions ``(..., 4)`` to unit norm; raises on a (near) zero quaternion."""
    arr = _as_quat(q)
    norm = np.linalg.norm(arr, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise QuaternionError("cannot normalise a zero quaternion")
    return arr / norm


def quat_canonical(q: ArrayLike) -> FloatArray:
    """The representative of ±q with ``w >= 0`` (same rotation), shape ``(..., 4)``."""
    arr = _as_quat(q)
    return np.where(arr[..., :1] < 0.0, -arr, arr)


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate ``q̄ = [w, -x, -y, -z]`` of quaternions ``(..., 4)``."""
    arr = _as_quat(q)
    return arr * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> FloatArray:
    """Hamilton product ``q1 * q2`` of quaternions ``(..., 4)`` (broadcasting, wxyz)."""
    a = _as_quat(q1, "q1")
    b = _as_quat(q2, "q2")
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_log(q: ArrayLike) -> FloatArray:
    """Log map at the identity, Eq. (2): ``arccos(w) u/‖u‖`` (0 where ``u = 0``), ``(..., 3)``.

    The input is normalised and put on the ``w >= 0`` hemisphere first; ``atan2(‖u‖, w)`` is
    used in place of ``arccos(w)`` (equal for unit quaternions, accurate near the identity).
    """
    arr = quat_canonical(quat_normalize(q))
    w = arr[..., 0]
    u = arr[..., 1:]
    norm_u = np.linalg.norm(u, axis=-1)
    angle = np.arctan2(norm_u, w)
    # angle / norm_u -> 1 as u -> 0 (w -> 1): avoid the 0/0 of Eq. (2)'s second case.
    scale = np.where(norm_u > 1e-12, angle / np.where(norm_u > 1e-12, norm_u, 1.0), 1.0)
    return u * scale[..., None]


def quat_exp(v: ArrayLike) -> FloatArray:
    """Exp map at the identity, Eq. (15): ``[cos‖v‖, sin‖v‖ v/‖v‖]`` (1 at 0), ``(..., 4)``."""
    arr = np.asarray(v, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise QuaternionError(f"tangent vector must have shape (..., 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise QuaternionError("tangent vector contains NaN or inf")
    norm = np.linalg.norm(arr, axis=-1)
    # sin(n)/n with its limit 1 at n = 0 (np.sinc is sin(pi x)/(pi x)).
    sinc = np.sinc(norm / np.pi)
    return np.concatenate([np.cos(norm)[..., None], arr * sinc[..., None]], axis=-1)


def log_map(q: ArrayLike, q_ref: ArrayLike) -> FloatArray:
    """``Log_{q_ref}(q) = Log(q * q̄_ref)``, Eq. (2); shapes ``(..., 4), (..., 4) -> (..., 3)``."""
    return quat_log(quat_multiply(q, quat_conjugate(quat_normalize(q_ref))))


def exp_map(v: ArrayLike, q_ref: ArrayLike) -> FloatArray:
    """``Exp_{q_ref}(v) = Exp(v) * q_ref``, Eq. (14); shapes ``(..., 3), (..., 4) -> (..., 4)``.

    The result is canonical (``w >= 0``).
    """
    return quat_canonical(quat_multiply(quat_exp(v), quat_normalize(q_ref)))


def riemannian_mean(
    quats: ArrayLike,
    *,
    tol: float = 1e-12,
    max_iter: int = 100,
    initial: ArrayLike | None = None,
) -> FloatArray:
    """Riemannian centroid of unit quaternions ``(N, 4)`` by the fixed-point iteration of Eq. (17).

    ``q^{k+1} = Exp_{q^k}( (1/N) Σ_i Log_{q^k}(q_i) )`` maximises the likelihood of Eq. (16) for
    any isotropic tangent covariance Λ. Signs of the inputs do not matter (hemisphere handling in
    :func:`log_map`). Stops when the mean tangent step is below ``tol`` (radians).

    Args:
        quats: ``(N, 4)`` wxyz quaternions (need not be normalised).
        tol: convergence tolerance on the norm of the mean tangent vector.
        max_iter: iteration cap; the last iterate is returned if it is reached.
        initial: starting estimate; defaults to the first quaternion.

    Returns:
        ``(4,)`` canonical unit quaternion.
    """
    q = quat_normalize(quats)
    if q.ndim != 2 or q.shape[0] < 1:
        raise QuaternionError(f"quats must have shape (N, 4) with N >= 1, got {q.shape}")
    mean = quat_normalize(q[0] if initial is None else initial)
    for _ in range(max_iter):
        step = log_map(q, mean).mean(axis=0)
        mean = exp_map(step, mean)
        if float(np.linalg.norm(step)) < tol:
            break
    return quat_canonical(mean)


def angular_distance(q: ArrayLike, q_ref: ArrayLike, *, double_cover: bool = False) -> FloatArray:
    """Rotation angle between ``q`` and ``q_ref``, Eq. (23): ``ϑ = 2 ‖Log_{q_ref}(q)‖``.

    Args:
        q: ``(..., 4)`` quaternions.
        q_ref: ``(..., 4)`` reference quaternion(s) (the paper's q̄).
        double_cover: False (default) treats q and -q as the same rotation, so ϑ ∈ [0, π].
            True follows Eq. (23) literally on S^3: no hemisphere flip, ϑ ∈ [0, 2π], with
            ϑ = 2π where ``q * q̄_ref = [-1, 0, 0, 0]``.

    Returns:
        ``(...)`` angles in radians.
    """
    rel = quat_normalize(quat_multiply(q, quat_conjugate(quat_normalize(q_ref))))
    norm_u = np.linalg.norm(rel[..., 1:], axis=-1)
    w = rel[..., 0]
    if double_cover:
        return 2.0 * np.arctan2(norm_u, w)
    return 2.0 * np.arctan2(norm_u, np.abs(w))
