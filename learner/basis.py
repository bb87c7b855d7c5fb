"""Gaussian basis model of demonstrations over phase (Sec. 2.2.2).

Each state dimension d is written ``y_t^d = Φ(φ_t)ᵀ w^d + ε``, with B normalised Gaussian basis
functions ``Φ_b(φ) = g_b(φ) / Σ_k g_k(φ)``, ``g_b(φ) = exp(-(φ - c_b)² / (2σ²))``, whose centres
``c_b`` are evenly spaced over [0, 1] and whose width σ defaults to the spacing. The paper does
not say which Gaussian basis it uses; normalised ones reproduce constants exactly and fit the ends
of [0, 1] far better than plain ones (max error of a straight line 0.1 % instead of 3.7 % with
B = 15). A demo of T steps has phase ``φ_t = t/(T-1)`` and
phase velocity ``φ̇ = 1/T``; its weights come from ridge-regularised least squares, and the
observation noise R_obs is the per-dimension variance of the fit residuals over all demos.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.errors import LearnerError

FloatArray = NDArray[np.float64]


class DemoError(LearnerError, ValueError):
    """Demonstrations that cannot be fitted (too few, ragged D, NaN, too short)."""


@dataclass(frozen=True)
class GaussianBasis:
    """B normalised Gaussian basis functions on [0, 1].

    Attributes:
        n_basis: B, the number of basis functions per dimension.
        width: σ in phase units; ``None`` means the centre spacing ``1/(B-1)``.
    """

    n_basis: int = 15
    width: float | None = None
    centers: FloatArray = field(init=False, repr=False)
    sigma: float = field(init=False)

    def __post_init__(self) -> None:
        if int(self.n_basis) != self.n_basis or self.n_basis < 2:
            raise DemoError(f"n_basis must be an integer >= 2, got {self.n_basis}")
        sigma = 1.0 / (self.n_basis - 1) if self.width is None else float(self.width)
        if not np.isfinite(sigma) or sigma <= 0:
            raise DemoError(f"basis width must be a positive number, got {self.width}")
        object.__setattr__(self, "centers", np.linspace(0.0, 1.0, int(self.n_basis)))
        object.__setattr__(self, "sigma", sigma)

    def __call__(self, phase: ArrayLike) -> FloatArray:
        """Basis values ``Φ(φ)``: phase ``(...)`` -> ``(..., B)``; each row sums to 1."""
        d = np.asarray(phase, dtype=float)[..., None] - self.centers
        d2 = d * d
        # Relative to the nearest centre (the normalisation cancels it): no 0/0 for narrow σ.
        d2 -= d2.min(axis=-1, keepdims=True)
        g = np.exp(d2 * (-0.5 / (self.sigma * self.sigma)))
        return g / g.sum(axis=-1, keepdims=True)


def demo_phase(n_steps: int) -> FloatArray:
    """Phase of each step of a demo of T steps: ``φ_t = t/(T-1)``, shape ``(T,)``."""
    return np.linspace(0.0, 1.0, n_steps)


def fit_weights(Y: ArrayLike, basis: GaussianBasis, *, ridge: float = 1e-6) -> FloatArray:
    """Ridge least-squares weights of one demo ``(T, D) -> (D, B)``.

    Solves ``(ΦᵀΦ + λ I) w = Φᵀ y`` per dimension with ``λ = ridge · trace(ΦᵀΦ)/B`` (so the
    regularisation does not depend on the demo length).
    """
    arr = np.asarray(Y, dtype=float)
    Phi = basis(demo_phase(arr.shape[0]))  # (T, B)
    G = Phi.T @ Phi
    lam = ridge * float(np.trace(G)) / basis.n_basis
    G[np.diag_indices_from(G)] += lam
    return np.linalg.solve(G, Phi.T @ arr).T


def reconstruct(weights: ArrayLike, basis: GaussianBasis, phase: ArrayLike) -> FloatArray:
    """``y(φ) = Ψ(φ)ᵀ w``: weights ``(D, B)`` at phases ``(T,)`` -> ``(T, D)``."""
    return basis(phase) @ np.asarray(weights, dtype=float).T


@dataclass(frozen=True)
class BasisFit:
    """Basis decomposition of N demos.

    Attributes:
        weights: ``(N, D, B)`` weights w of every demo.
        phase_velocities: ``(N,)`` φ̇ = 1/T_i of every demo.
        R_obs: ``(D,)`` observation-noise variances (diagonal of R_obs), from the residuals.
        lengths: ``(N,)`` demo lengths T_i.
        second_moment: ``(D,)`` mean of y² over all demo samples (the scale of each dimension).
    """

    weights: FloatArray
    phase_velocities: FloatArray
    R_obs: FloatArray
    lengths: NDArray[np.int64]
    second_moment: FloatArray


def validate_demos(demos: Sequence[ArrayLike], n_basis: int) -> list[FloatArray]:
    """Check a demo set, return it as float arrays; :class:`DemoError` names any problem."""
    if isinstance(demos, np.ndarray) and demos.ndim == 2:
        raise DemoError("demos must be a sequence of (T_i, D) arrays, got a single 2-D array")
    arrays = [np.asarray(d, dtype=float) for d in demos]
    if len(arrays) < 2:
        raise DemoError(f"at least 2 demos are needed to form an ensemble, got {len(arrays)}")
    for i, a in enumerate(arrays):
        if a.ndim != 2:
            raise DemoError(f"demo {i} must be a (T, D) array, got shape {a.shape}")
        if a.shape[1] != arrays[0].shape[1]:
            raise DemoError(
                f"all demos must have the same D: demo 0 has {arrays[0].shape[1]} dimensions, "
                f"demo {i} has {a.shape[1]}"
            )
        if not np.all(np.isfinite(a)):
            raise DemoError(f"demo {i} contains NaN or inf values")
        if a.shape[0] < n_basis:
            raise DemoError(
                f"demo {i} has {a.shape[0]} steps, fewer than the {n_basis} basis functions; "
                "record a longer demo or use fewer basis functions"
            )
    if arrays[0].shape[1] < 1:
        raise DemoError("demos must have at least one dimension")
    return arrays


def fit_demos(
    demos: Sequence[ArrayLike],
    basis: GaussianBasis,
    *,
    ridge: float = 1e-6,
    min_noise_var: float = 1e-10,
) -> BasisFit:
    """Fit every demo (Sec. 2.2.2) and estimate R_obs from the pooled residuals.

    Args:
        demos: N arrays ``(T_i, D)`` (lengths may differ).
        basis: the basis model.
        ridge: relative ridge strength, see :func:`fit_weights`.
        min_noise_var: floor on each R_obs entry (a dimension fitted exactly would make the
            innovation covariance singular).
    """
    arrays = validate_demos(demos, basis.n_basis)
    weights = np.stack([fit_weights(a, basis, ridge=ridge) for a in arrays])
    sq = np.zeros(arrays[0].shape[1])
    y2 = np.zeros(arrays[0].shape[1])
    count = 0
    for a, w in zip(arrays, weights, strict=True):
        r = a - reconstruct(w, basis, demo_phase(a.shape[0]))
        sq += (r * r).sum(axis=0)
        y2 += (a * a).sum(axis=0)
        count += a.shape[0]
    lengths = np.array([a.shape[0] for a in arrays], dtype=np.int64)
    return BasisFit(
        weights=weights,
        phase_velocities=1.0 / lengths.astype(float),
        R_obs=np.maximum(sq / count, min_noise_var),
        lengths=lengths,
        second_moment=y2 / count,
    )
