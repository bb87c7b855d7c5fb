"""The ultrasound image state ξ = [s, c_x, c_y, θ, l, b] of a liver mask (Sec. 2.1, Eq. 1).

ξ comes from the first and second moments of the mask's pixel coordinates (the PCA of Fig. 3),
in the image frame O_I (origin at the top-left corner, x to the right, y down). Every component is
normalised by the image size so that it is O(1) and a fixed threshold means the same on any
image resolution:

=====  ===========================================  ==========================================
name   definition                                   normalisation / range
=====  ===========================================  ==========================================
s      area: number of mask pixels                  ``/ (H·W)`` ∈ [0, 1]
c_x    centroid column (pixel centres at j + 0.5)    ``/ W`` ∈ (0, 1)
c_y    centroid row (pixel centres at i + 0.5)       ``/ H`` ∈ (0, 1)
θ      angle of the major axis from the +x axis,    radians ``/ π`` ∈ (-0.5, 0.5]
       positive towards +y (clockwise on screen)
l      major-axis length ``4·sqrt(λ₁)``              ``/ sqrt(H² + W²)`` (the image diagonal)
b      minor-axis length ``4·sqrt(λ₂)``              ``/ sqrt(H² + W²)``
=====  ===========================================  ==========================================

λ₁ ≥ λ₂ are the eigenvalues of the pixel-coordinate covariance; for a filled ellipse with
semi-axes a ≥ b they are a²/4 and b²/4, so l and b are the full axis lengths 2a and 2b.

With this scaling the paper's switching test ``‖ξ_t - ξ_r‖_Ω ≤ e_c = 0.025`` with ``Ω = I``
(Eq. 1) means "near": a centroid shift of 2.5 % of the image width, an area change of 2.5 % of the
image, or a 4.5° rotation each use up the whole budget on their own. (The scan uses e_c = 0.04:
see `learner.scan.policy.ScanConfig.e_c` for why.)

The angle is made continuous where the principal axis is ill defined: θ is multiplied by a
smooth gate of the anisotropy ``e = (λ₁ - λ₂)/(λ₁ + λ₂)`` that is 0 for a round blob, rises to 1 at
``e = ANGLE_GATE`` and is 1 above it, so a nearly round mask has θ ≈ 0 instead of jumping by 90°
from frame to frame. (An elongated mask whose axis is near vertical still wraps from +0.5 to -0.5,
as any axis angle must.)

An empty or one-pixel mask has no shape: :data:`NOT_VISIBLE` is returned, area and axes 0 and the
centroid at the image centre.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.errors import LearnerError

FloatArray = NDArray[np.float64]

IMAGE_STATE_NAMES: tuple[str, ...] = ("s", "c_x", "c_y", "theta", "l", "b")

#: The state of a mask in which nothing (or a single pixel) is segmented.
NOT_VISIBLE: FloatArray = np.array([0.0, 0.5, 0.5, 0.0, 0.0, 0.0])
NOT_VISIBLE.setflags(write=False)

#: Anisotropy (λ₁ - λ₂)/(λ₁ + λ₂) above which θ is reported unchanged.
ANGLE_GATE = 0.1


class ImageStateError(LearnerError, ValueError):
    """A mask or image state of the wrong shape or type."""


def image_state(mask: np.ndarray) -> FloatArray:
    """ξ = [s, c_x, c_y, θ, l, b] of a binary mask, normalised as in the module docstring.

    Args:
        mask: ``(H, W)`` bool or integer mask; non-zero pixels belong to the liver.

    Returns:
        ``(6,)`` float image state; :data:`NOT_VISIBLE` (a copy) for fewer than two pixels.
    """
    m = np.asarray(mask)
    if m.ndim != 2 or m.shape[0] < 1 or m.shape[1] < 1:
        raise ImageStateError(f"mask must be a 2-D (H, W) array, got shape {m.shape}")
    if not (m.dtype == bool or np.issubdtype(m.dtype, np.integer)):
        raise ImageStateError(f"mask must be bool or integer, got dtype {m.dtype}")
    H, W = m.shape
    rows, cols = np.nonzero(m)
    n = rows.size
    if n < 2:
        return NOT_VISIBLE.copy()
    x = cols + 0.5
    y = rows + 0.5
    cx, cy = x.mean(), y.mean()
    dx, dy = x - cx, y - cy
    sxx, syy, sxy = float(dx @ dx) / n, float(dy @ dy) / n, float(dx @ dy) / n
    half_trace = 0.5 * (sxx + syy)
    radius = float(np.hypot(0.5 * (sxx - syy), sxy))
    lam1, lam2 = half_trace + radius, max(half_trace - radius, 0.0)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # (-π/2, π/2]
    anisotropy = radius / half_trace if half_trace > 0 else 0.0
    t = min(anisotropy / ANGLE_GATE, 1.0)
    gate = t * t * (3.0 - 2.0 * t)  # smoothstep
    diag = float(np.hypot(H, W))
    return np.array(
        [
            n / (H * W),
            cx / W,
            cy / H,
            gate * theta / np.pi,
            4.0 * np.sqrt(lam1) / diag,
            4.0 * np.sqrt(lam2) / diag,
        ]
    )


def is_visible(xi: ArrayLike) -> bool:
    """Whether an image state describes a segmented region (area > 0)."""
    return bool(np.asarray(xi, dtype=float)[0] > 0.0)


def image_state_error(xi: ArrayLike, xi_ref: ArrayLike, omega: ArrayLike | None = None) -> float:
    """Weighted error ``e = ‖ξ - ξ_r‖_Ω = sqrt((ξ - ξ_r)ᵀ Ω (ξ - ξ_r))``, Eq. (1).

    Args:
        xi: ``(6,)`` current image state.
        xi_ref: ``(6,)`` reference state ξ_r (see :func:`reference_image_state`).
        omega: the diagonal of Ω as ``(6,)`` weights, or a ``(6, 6)`` matrix; identity if None.
    """
    e = np.asarray(xi, dtype=float) - np.asarray(xi_ref, dtype=float)
    if e.shape != (6,):
        raise ImageStateError(f"image states must have shape (6,), got {e.shape}")
    if omega is None:
        return float(np.sqrt(e @ e))
    om = np.asarray(omega, dtype=float)
    if om.shape == (6,):
        val = e @ (om * e)
    elif om.shape == (6, 6):
        val = e @ om @ e
    else:
        raise ImageStateError(f"omega must have shape (6,) or (6, 6), got {om.shape}")
    if val < 0:
        raise ImageStateError("omega must be positive semi-definite")
    return float(np.sqrt(val))


def reference_image_state(initial_states: ArrayLike) -> FloatArray:
    """ξ_r: the mean of the demos' initial image states ``(N, 6) -> (6,)`` (Sec. 2.1)."""
    arr = np.asarray(initial_states, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 6 or arr.shape[0] < 1:
        raise ImageStateError(f"initial_states must have shape (N, 6), got {arr.shape}")
    return arr.mean(axis=0)
