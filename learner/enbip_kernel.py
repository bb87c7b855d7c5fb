"""The compiled inner loop of one enBIP step (Eqs. 4–13) for :class:`learner.enbip.EnBIPRun`.

One call does propagation, basis evaluation, the observation-space ensemble Kalman update and the
prediction, so the Python side pays one dispatch per step instead of ~30 numpy calls. It computes
exactly what ``EnBIPRun``'s ``"reference"`` step computes (the tests compare the two with the same
random draws); only the summation order differs. Everything is single-threaded loops (no BLAS
call); the SIMD width they are compiled for changes the order of sums, so the last bits, and
nothing else.

Layout of the packed arrays (all float64, C order):

* ``XT (N, L)``: the ensemble, one member ``x_i = [φ, φ̇, w]`` per row, ``L = 2 + B·D``, the
  weights basis-major (``w`` of basis b and dimension d in column ``2 + b·D + d``), so that
  ``h(x_i) = Σ_b Φ_b(φ_i) w_b`` is B contiguous axpys of length D;
* ``Z (N, 2 + D)``: standard normals: process noise (2) then observation perturbation (D);
* ``const``: ``[sqrt(R) (D), (N-1)·R (D), L_Qᵀ (2×2, row-major), φ̇⁰ (N)]``, φ̇⁰ the members'
  initial phase velocities (what ``reversion`` pulls φ̇ back to);
* ``work``: scratch ``[HX (N·D), HAT (D·N), S (D·D), VT (D·N), UT (D·L), Φ (B), h (D),
  y_pre (D)]``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def gaussian_basis_row(
    phase: float, B: int, kappa: float, out: np.ndarray
) -> None:  # pragma: no cover
    """Normalised Gaussian basis ``out[b] ∝ exp(-κ (u - b)²)``, ``u = phase·(B-1)``, Σ out = 1.

    One exponential instead of B: relative to the nearest centre b₀ (value 1, the largest) the
    neighbours follow by the ratios ``Φ_{b±1}/Φ_b = exp(-κ(1 ± 2(b - u)))``, whose own ratio is
    the constant ``exp(-2κ)``; the normalisation removes the common factor. All values are ≤ 1,
    so nothing overflows; values below 1e-250 (relative to the largest) are flushed to 0.
    """
    _basis_row(phase, B, kappa, math.exp(-2.0 * kappa), out)


@njit(cache=True, nogil=True)
def _basis_row(
    phase: float, B: int, kappa: float, g: float, out: np.ndarray
) -> None:  # pragma: no cover
    """:func:`gaussian_basis_row` given ``g = exp(-2κ)`` (a step computes it once).

    The two neighbour chains, up and down from b₀, are walked in the same loop (each is a chain
    of dependent multiplications; side by side they overlap) and summed as they go.
    """
    u = phase * (B - 1)
    b0 = min(max(int(u + 0.5), 0), B - 1)  # nearest centre (u >= 0)
    delta = u - b0
    r_up = math.exp(-kappa * (1.0 - 2.0 * delta))
    r_dn = g / r_up if r_up > _TINY else math.exp(-kappa * (1.0 + 2.0 * delta))  # exp(-κ(1+2δ))
    out[b0] = 1.0
    n_up = B - 1 - b0
    v_up = 1.0
    v_dn = 1.0
    t_up = 0.0
    t_dn = 0.0
    for k in range(1, max(n_up, b0) + 1):
        if k <= n_up:
            v_up *= r_up
            r_up *= g
            if v_up < _TINY:  # flush: subnormal arithmetic is ~100x slower
                v_up = 0.0
                r_up = 0.0
            out[b0 + k] = v_up
            t_up += v_up
        if k <= b0:
            v_dn *= r_dn
            r_dn *= g
            if v_dn < _TINY:
                v_dn = 0.0
                r_dn = 0.0
            out[b0 - k] = v_dn
            t_dn += v_dn
    inv = 1.0 / (1.0 + t_up + t_dn)
    for b in range(B):
        out[b] *= inv


_TINY = 1e-250

#: Let LLVM reorder sums and fuse multiply-adds (vectorised dot products); no NaN/inf
#: assumptions, so the NaN checks stay valid.
_FASTMATH = {"reassoc", "contract"}


def work_size(N: int, D: int, B: int) -> int:
    """Length of the ``work`` buffer of :func:`enkf_step`."""
    L = 2 + D * B
    return 3 * N * D + D * D + D * L + B + 2 * D


@njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _pair_add4(
    ra: np.ndarray,
    rb: np.ndarray,
    a: tuple[float, float, float, float],
    b: tuple[float, float, float, float],
    x0: np.ndarray,
    x1: np.ndarray,
    x2: np.ndarray,
    x3: np.ndarray,
) -> None:  # pragma: no cover
    """``ra += Σ_m a_m x_m`` and ``rb += Σ_m b_m x_m`` over four rows x_m, read once for both."""
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    for k in range(ra.shape[0]):
        v0, v1, v2, v3 = x0[k], x1[k], x2[k], x3[k]
        ra[k] += a0 * v0 + a1 * v1 + a2 * v2 + a3 * v3
        rb[k] += b0 * v0 + b1 * v1 + b2 * v2 + b3 * v3


@njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _pair_add1(
    ra: np.ndarray, rb: np.ndarray, a: float, b: float, x: np.ndarray
) -> None:  # pragma: no cover
    """``ra += a x`` and ``rb += b x``."""
    for k in range(ra.shape[0]):
        ra[k] += a * x[k]
        rb[k] += b * x[k]


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def enkf_step(
    XT: np.ndarray,
    Z: np.ndarray,
    y: np.ndarray,
    maskf: np.ndarray,
    const: np.ndarray,
    work: np.ndarray,
    kappa: float,
    lookahead: float,
    weight_gain: float = 1.0,
    deterministic: bool = False,
    reversion: float = 0.0,
) -> tuple[float, float, int]:  # pragma: no cover - compiled
    """One step in place on ``XT``; returns ``(φ̄, mean φ̇, info)``.

    Args:
        XT, Z, const, work: the packed arrays of the module docstring.
        y: ``(D,)`` observation; entries with ``maskf == 0`` are replaced by 0.
        maskf: ``(D,)`` 1.0 for observed dimensions, 0.0 otherwise.
        kappa: ``Δ²/(2σ²)`` (Δ the centre spacing 1/(B-1), σ the basis width).
        lookahead: Δφ of Eq. (13), NaN for "the ensemble-mean φ̇".
        weight_gain: the weights' part of the update of Eq. (5) is scaled by this (1: the
            paper's update; the phase and phase velocity always get the full update).
        deterministic: the deterministic update (DEnKF, Sakov & Oke 2008) instead of the
            perturbed observations of Eq. (6): member i's innovation is ``y - h̄ - HA_i/2``
            (the mean gets the full update, the anomalies half of it, no sampling noise).
        reversion: before the propagation each member's φ̇ moves this fraction of the way back
            to its initial value φ̇⁰ (0: the paper's constant velocity).

    Returns:
        ``(φ̄, φ̇̄, info)``: info 0 on success, 1 if S is not positive definite, 2 if an observed
        entry of ``y`` is NaN or inf (then ``XT`` is untouched). The prediction y_pre is left
        in the last D entries of ``work``.
    """
    N, L = XT.shape
    D = y.shape[0]
    B = (L - 2) // D
    for d in range(D):
        if maskf[d] != 0.0 and not math.isfinite(y[d]):
            return 0.0, 0.0, 2
    sqrtR = const[0:D]
    Rp = const[D : 2 * D]
    q00, q01, q10, q11 = const[2 * D], const[2 * D + 1], const[2 * D + 2], const[2 * D + 3]
    o = 0
    HX = work[o : o + N * D].reshape(N, D)
    o += N * D
    HAT = work[o : o + D * N].reshape(D, N)
    o += D * N
    S = work[o : o + D * D].reshape(D, D)
    o += D * D
    VT = work[o : o + D * N].reshape(D, N)
    o += D * N
    UT = work[o : o + D * L].reshape(D, L)
    o += D * L
    pb = work[o : o + B]
    o += B
    h = work[o : o + D]  # one member's h(x_i), accumulated apart from XT (the loop vectorises)
    o += D
    ypre = work[o : o + D]

    v0 = const[2 * D + 4 : 2 * D + 4 + N]
    g = math.exp(-2.0 * kappa)  # the basis rows' neighbour ratio
    # Eq. (4): constant velocity (or pulled back toward φ̇⁰) plus process noise; phase
    # reflected at 0.
    for i in range(N):
        if reversion != 0.0:
            XT[i, 1] += reversion * (v0[i] - XT[i, 1])
        z0 = Z[i, 0]
        z1 = Z[i, 1]
        p = XT[i, 0] + XT[i, 1] + z0 * q00 + z1 * q10
        XT[i, 1] += z0 * q01 + z1 * q11
        XT[i, 0] = abs(p)
    # Eq. (7): HX[i] = Σ_b Φ_b(min(φ_i, 1)) w_i,b.
    for i in range(N):
        _basis_row(min(XT[i, 0], 1.0), B, kappa, g, pb)
        row = XT[i]
        for d in range(D):
            h[d] = 0.0
        for b in range(B):
            f = pb[b]
            if f == 0.0:  # flushed (far from φ_i): adds nothing (the weights are finite)
                continue
            off = 2 + b * D
            for d in range(D):
                h[d] += f * row[off + d]
        for d in range(D):
            HX[i, d] = h[d]
    # Eq. (11): HA = HX - mean (stored transposed); Eq. (6): innovation Ỹ - HX, sd sqrt(R).
    for d in range(D):
        m = 0.0
        for i in range(N):
            m += HX[i, d]
        m /= N
        yd = y[d] if maskf[d] != 0.0 else 0.0
        if deterministic:
            for i in range(N):
                h = HX[i, d] - m
                HAT[d, i] = h
                VT[d, i] = (yd - m) - 0.5 * h
        else:
            for i in range(N):
                HAT[d, i] = HX[i, d] - m
                VT[d, i] = yd + sqrtR[d] * Z[i, 2 + d] - HX[i, d]
    # Eq. (10) times N-1: S' = HAᵀ HA + (N-1) R, then its Cholesky factor (lower, in place).
    for a in range(D):
        for c in range(a + 1):
            acc = 0.0
            for i in range(N):
                acc += HAT[a, i] * HAT[c, i]
            S[a, c] = acc
        S[a, a] += Rp[a]
    for j in range(D):
        s = S[j, j]
        for k in range(j):
            s -= S[j, k] * S[j, k]
        if not s > 0.0:
            return 0.0, 0.0, 1
        s = math.sqrt(s)
        S[j, j] = s
        for r in range(j + 1, D):
            t = S[r, j]
            for k in range(j):
                t -= S[r, k] * S[j, k]
            S[r, j] = t / s
    # VT = S'⁻¹ (Ỹ - HX)ᵀ for all members at once (forward then back substitution).
    for r in range(D):
        for k in range(r):
            f = S[r, k]
            for i in range(N):
                VT[r, i] -= f * VT[k, i]
        f = 1.0 / S[r, r]
        for i in range(N):
            VT[r, i] *= f
    for r in range(D - 1, -1, -1):
        for k in range(r + 1, D):
            f = S[k, r]
            for i in range(N):
                VT[r, i] -= f * VT[k, i]
        f = 1.0 / S[r, r]
        for i in range(N):
            VT[r, i] *= f
    # Eqs. (5), (8): Xᵀ += V (HAᵀ Xᵀ)  (the 1/(N-1) factors cancel, HAᵀ A = HAᵀ X), the weights'
    # columns scaled by weight_gain. Both products are written out; BLAS is slow for shapes
    # this small (2026-12-25, N = 50, L = 182, D = 12: the first 7.8 µs as a BLAS call against
    # 4.9 µs here; the second, inner dimension D, was 61 µs against ~15 µs on a slower day).
    # U = HAᵀ Xᵀ: two of U's rows per pass over four members' rows (XT's rows stay in L1).
    for j in range(D):
        u = UT[j]
        for k in range(L):
            u[k] = 0.0
    N4 = N - N % 4
    for j in range(0, D, 2):
        jb = min(j + 1, D - 1)  # an odd D's last row is paired with itself ...
        wb = 1.0 if jb != j else 0.0  # ... and summed once
        ua = UT[j]
        ub = UT[jb]
        for i in range(0, N4, 4):
            ca = (HAT[j, i], HAT[j, i + 1], HAT[j, i + 2], HAT[j, i + 3])
            cb = (wb * HAT[jb, i], wb * HAT[jb, i + 1], wb * HAT[jb, i + 2], wb * HAT[jb, i + 3])
            _pair_add4(ua, ub, ca, cb, XT[i], XT[i + 1], XT[i + 2], XT[i + 3])
        for i in range(N4, N):
            _pair_add1(ua, ub, HAT[j, i], wb * HAT[jb, i], XT[i])
    if weight_gain != 1.0:
        for j in range(D):
            u = UT[j]
            for k in range(2, L):
                u[k] *= weight_gain
    # Xᵀ += V U: four of U's rows per pass over two members' rows, added straight into XT.
    D4 = D - D % 4
    for i in range(0, N, 2):  # two members per pass: each row of U is read once for both
        ib = min(i + 1, N - 1)  # an odd ensemble's last member is paired with itself ...
        wb = 1.0 if ib != i else 0.0  # ... and updated once
        ra = XT[i]
        rb = XT[ib]
        for j in range(0, D4, 4):
            ca = (VT[j, i], VT[j + 1, i], VT[j + 2, i], VT[j + 3, i])
            cb = (wb * VT[j, ib], wb * VT[j + 1, ib], wb * VT[j + 2, ib], wb * VT[j + 3, ib])
            _pair_add4(ra, rb, ca, cb, UT[j], UT[j + 1], UT[j + 2], UT[j + 3])
        for j in range(D4, D):
            _pair_add1(ra, rb, VT[j, i], wb * VT[j, ib], UT[j])
    for i in range(N):
        XT[i, 0] = abs(XT[i, 0])
    # Eq. (12): the ensemble mean x̄ (into UT's first row, now free), in member order.
    xbar = UT[0]
    for k in range(L):
        xbar[k] = 0.0
    for i in range(N):
        row = XT[i]
        for k in range(L):
            xbar[k] += row[k]
    for k in range(L):
        xbar[k] /= N
    ph = xbar[0]
    phd = xbar[1]
    ahead = phd if math.isnan(lookahead) else lookahead
    # Eq. (13): y_pre = Ψ(φ̄ + Δφ)ᵀ w̄.
    _basis_row(min(max(ph + ahead, 0.0), 1.0), B, kappa, g, pb)
    for d in range(D):
        ypre[d] = 0.0
    for b in range(B):
        f = pb[b]
        off = 2 + b * D
        for d in range(D):
            ypre[d] += f * xbar[off + d]
    return ph, phd, 0
