"""Mamba's selective scan: a sequential torch reference and a fast exact CPU kernel.

The selective state-space recurrence of Mamba (Gu & Dao 2023, Algorithm 2), used inside every
parallel vision Mamba (PVM) layer of UltraLight VM-UNet (the paper's ref. [16]):

    a_t = exp(Δ_t A)              (d, n)   zero-order-hold discretisation of A
    h_t = a_t ⊙ h_{t-1} + Δ_t u_t B_t      (d, n)
    y_t = h_t C_t + D u_t                  (d,)
    out = y ⊙ silu(z)                      when a gate z is given

`selective_scan_ref` is the plain loop over t in torch (slow: one Python step per token).
`selective_scan` computes the same recurrence exactly (the same operations in the same order
per channel, so it agrees with the reference to float32 rounding) in a numba-compiled loop that
runs over (batch, channel) in parallel; its backward pass is the reverse recurrence, also
compiled, so training uses it too. For training the exponentials are computed by torch
(vectorised) before the loop; without autograd a fused kernel computes them in the loop with a
vectorisable Cephes `expf` (`_exp`, within 3e-7 relative of the exact value) and also applies the
D u skip and the silu gate, so no (b, d, L, n) tensor is materialised (about twice as fast).

Shapes follow mamba's `selective_scan_ref`: u, delta, z (b, d, L); A (d, n); B, C (b, n, L);
D, delta_bias (d,).
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np
import torch
import torch.nn.functional as F
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic

from learner.errors import LearnerError

__all__ = ["selective_scan", "selective_scan_ref"]


def _check(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor) -> None:
    if u.dim() != 3 or delta.shape != u.shape:
        raise LearnerError(
            f"selective scan: u and delta must both be (batch, d, L); got {tuple(u.shape)} "
            f"and {tuple(delta.shape)}"
        )
    if A.dim() != 2 or A.shape[0] != u.shape[1]:
        raise LearnerError(f"selective scan: A must be (d={u.shape[1]}, n); got {tuple(A.shape)}")
    if B.shape != (u.shape[0], A.shape[1], u.shape[2]):
        raise LearnerError(
            f"selective scan: B and C must be (batch, n, L) = "
            f"{(u.shape[0], A.shape[1], u.shape[2])}; got {tuple(B.shape)}"
        )


def _prepare(
    delta: torch.Tensor, delta_bias: torch.Tensor | None, delta_softplus: bool
) -> torch.Tensor:
    if delta_bias is not None:
        delta = delta + delta_bias[None, :, None]
    if delta_softplus:
        delta = F.softplus(delta)
    return delta


def _finish(
    y: torch.Tensor, u: torch.Tensor, D: torch.Tensor | None, z: torch.Tensor | None
) -> torch.Tensor:
    if D is not None:
        y = y + D[None, :, None] * u
    if z is not None:
        y = y * F.silu(z)
    return y


def selective_scan_ref(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    *,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
) -> torch.Tensor:
    """Sequential reference of the selective scan (one torch step per token).

    Args:
        u: Input (b, d, L).
        delta: Step sizes Δ before bias/softplus (b, d, L).
        A: State matrix, negative real (d, n).
        B: Input projections (b, n, L).
        C: Output projections (b, n, L).
        D: Skip weights (d,), optional.
        z: Gate (b, d, L), optional.
        delta_bias: Added to delta before softplus (d,), optional.
        delta_softplus: Apply softplus to delta.

    Returns:
        y (b, d, L).
    """
    _check(u, delta, A, B)
    delta = _prepare(delta, delta_bias, delta_softplus)
    dA = torch.exp(delta.unsqueeze(-1) * A.unsqueeze(1))  # (b, d, L, n)
    dBu = (delta * u).unsqueeze(-1) * B.transpose(1, 2).unsqueeze(1)  # (b, d, L, n)
    h = u.new_zeros(u.shape[0], u.shape[1], A.shape[1])
    ys = []
    for t in range(u.shape[2]):
        h = dA[:, :, t] * h + dBu[:, :, t]
        ys.append((h * C[:, None, :, t]).sum(-1))
    return _finish(torch.stack(ys, dim=2), u, D, z)


@njit(parallel=True, cache=True)
def _scan_fwd(dA: np.ndarray, du: np.ndarray, B: np.ndarray, C: np.ndarray, y: np.ndarray) -> None:
    # dA (b, d, L, n), du (b, d, L), B and C (b, L, n), y (b, d, L) written.
    b, d, L, n = dA.shape
    for bd in prange(b * d):
        i = bd // d
        j = bd % d
        h = np.zeros(n, np.float32)
        for t in range(L):
            x = du[i, j, t]
            acc = np.float32(0.0)
            for k in range(n):
                h[k] = dA[i, j, t, k] * h[k] + x * B[i, t, k]
                acc += h[k] * C[i, t, k]
            y[i, j, t] = acc


@njit(parallel=True, cache=True)
def _scan_bwd(
    dA: np.ndarray,
    du: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    gy: np.ndarray,
    g_dA: np.ndarray,
    g_du: np.ndarray,
    g_B: np.ndarray,
    g_C: np.ndarray,
) -> None:
    # Reverse recurrence: g_t = gy_t C_t + a_{t+1} g_{t+1} is dL/dh_t. g_B and g_C are per
    # channel (b, d, L, n) and summed over d by the caller, so threads never share a cell.
    b, d, L, n = dA.shape
    for bd in prange(b * d):
        i = bd // d
        j = bd % d
        hs = np.zeros((L + 1, n), np.float32)  # hs[t + 1] = h_t, hs[0] = h_{-1} = 0
        for t in range(L):
            x = du[i, j, t]
            for k in range(n):
                hs[t + 1, k] = dA[i, j, t, k] * hs[t, k] + x * B[i, t, k]
        g = np.zeros(n, np.float32)
        for t in range(L - 1, -1, -1):
            gyt = gy[i, j, t]
            x = du[i, j, t]
            s = np.float32(0.0)
            for k in range(n):
                g[k] += gyt * C[i, t, k]
                g_C[i, j, t, k] = gyt * hs[t + 1, k]
                g_dA[i, j, t, k] = g[k] * hs[t, k]
                g_B[i, j, t, k] = g[k] * x
                s += g[k] * B[i, t, k]
                g[k] *= dA[i, j, t, k]
            g_du[i, j, t] = s


# Lets LLVM vectorise the sums and use FMAs; no flag that assumes away NaN or infinity.
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}


@intrinsic
def _f32_from_bits(typingctx, i):  # type: ignore[no-untyped-def]
    """The float32 whose bit pattern is the int32 `i` (a vectorisable bit cast)."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@njit(inline="always", fastmath=_FAST, cache=True)
def _exp(x):  # type: ignore[no-untyped-def]
    # Cephes expf: x = n ln2 + r with |r| <= ln2 / 2 (ln2 split in two, Cody-Waite), a degree-6
    # polynomial for exp(r), 2^n from the exponent bits. Inputs are clamped to [-87, 88], where
    # exp stays a normal float32: below, the result is 1.6e-38 instead of a denormal or 0.
    x = min(max(x, np.float32(-87.0)), np.float32(88.0))
    nf = np.floor(x * np.float32(1.44269504088896341) + np.float32(0.5))
    r = x - nf * np.float32(0.693359375) - nf * np.float32(-2.12194440e-4)
    p = np.float32(1.9875691500e-4)
    p = p * r + np.float32(1.3981999507e-3)
    p = p * r + np.float32(8.3334519073e-3)
    p = p * r + np.float32(4.1665795894e-2)
    p = p * r + np.float32(1.6666665459e-1)
    p = p * r + np.float32(5.0000001201e-1)
    p = p * r * r + r + np.float32(1.0)
    return p * _f32_from_bits((np.int32(nf) + np.int32(127)) << 23)  # type: ignore[call-arg]


@njit(fastmath=_FAST, cache=True)
def _exp_array(x: np.ndarray, out: np.ndarray) -> None:
    # `_exp` elementwise over float32 arrays of one shape (for tests).
    xf = x.ravel()
    of = out.ravel()
    for i in range(xf.size):
        of[i] = _exp(xf[i])


@njit(parallel=True, fastmath=_FAST, cache=True)
def _scan_fused(
    u: np.ndarray,
    delta: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    z: np.ndarray,
    gate: bool,
    y: np.ndarray,
) -> None:
    # u, delta (softplus applied), z (b, d, L); A (d, n); B and C (b, L, n); D (d,); y (b, L, d)
    # written, token-major for the output projection: y = (h C + D u) silu(z) when gate, else
    # h C + D u.
    b, d, L = u.shape
    n = A.shape[1]
    for bd in prange(b * d):
        i = bd // d
        j = bd % d
        h = np.zeros(n, np.float32)
        a = np.empty(n, np.float32)
        yr = np.empty(L, np.float32)
        Aj = A[j]
        for t in range(L):
            dt = delta[i, j, t]
            x = dt * u[i, j, t]
            for k in range(n):
                a[k] = _exp(dt * Aj[k])
            acc = np.float32(0.0)
            for k in range(n):
                h[k] = a[k] * h[k] + x * B[i, t, k]
                acc += h[k] * C[i, t, k]
            yr[t] = acc
        Dj = D[j]
        if gate:
            for t in range(L):
                zt = z[i, j, t]
                yr[t] = (yr[t] + Dj * u[i, j, t]) * (zt / (np.float32(1.0) + _exp(-zt)))
        else:
            for t in range(L):
                yr[t] = yr[t] + Dj * u[i, j, t]
        for t in range(L):
            y[i, t, j] = yr[t]


def run_parallel(kernel: Callable[..., None], *args: object) -> None:
    """Call a `parallel=True` numba kernel with torch's intra-op thread count.

    numba's OpenMP layer resets the shared OpenMP thread count when it starts up, so torch's
    count is put back afterwards.
    """
    threads = torch.get_num_threads()
    most: int = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]
    numba.set_num_threads(max(1, min(threads, most)))
    kernel(*args)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float32).contiguous().numpy()


class _ScanFn(torch.autograd.Function):
    """y_t = Σ_n C_tn h_tn with h_t = a_t h_{t-1} + du_t B_t, forward and backward compiled."""

    @staticmethod
    def forward(ctx, dA, du, Bt, Ct):  # type: ignore[no-untyped-def, override]
        ctx.save_for_backward(dA, du, Bt, Ct)
        y = np.empty(du.shape, np.float32)
        _scan_fwd(_np(dA), _np(du), _np(Bt), _np(Ct), y)
        return torch.from_numpy(y)

    @staticmethod
    def backward(ctx, gy):  # type: ignore[no-untyped-def, override]
        dA, du, Bt, Ct = ctx.saved_tensors
        shape = tuple(dA.shape)
        g_dA = np.empty(shape, np.float32)
        g_du = np.empty(tuple(du.shape), np.float32)
        g_B = np.empty(shape, np.float32)
        g_C = np.empty(shape, np.float32)
        _scan_bwd(_np(dA), _np(du), _np(Bt), _np(Ct), _np(gy), g_dA, g_du, g_B, g_C)
        return (
            torch.from_numpy(g_dA),
            torch.from_numpy(g_du),
            torch.from_numpy(g_B.sum(axis=1)),
            torch.from_numpy(g_C.sum(axis=1)),
        )


def selective_scan(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    *,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
) -> torch.Tensor:
    """Fast exact selective scan on the CPU (float32), differentiable.

    Same arguments and result as `selective_scan_ref`; the recurrence runs in a compiled loop
    parallel over (batch, channel), with its backward pass the compiled reverse recurrence.
    """
    _check(u, delta, A, B)
    if u.device.type != "cpu":
        return selective_scan_ref(
            u, delta, A, B, C, D, z, delta_bias=delta_bias, delta_softplus=delta_softplus
        )
    threads = torch.get_num_threads()
    most: int = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]
    numba.set_num_threads(max(1, min(threads, most)))
    # Contiguous (b, d, L) Δ makes Δ ⊗ A contiguous (b, d, L, n): no strided exp, no copy.
    delta = _prepare(delta, delta_bias, delta_softplus).contiguous()
    Bt = B.transpose(1, 2)  # (b, L, n)
    Ct = C.transpose(1, 2)
    needs_grad = any(t.requires_grad for t in (u, delta, A, B, C)) or any(
        t is not None and t.requires_grad for t in (D, z)
    )
    if torch.is_grad_enabled() and needs_grad:
        dA = torch.exp(delta.unsqueeze(-1) * A.unsqueeze(1))  # (b, d, L, n)
        du = (delta * u).contiguous()
        y = _finish(_ScanFn.apply(dA, du, Bt, Ct).to(u.dtype), u, D, z)
    else:
        out = np.empty((u.shape[0], u.shape[2], u.shape[1]), np.float32)  # (b, L, d)
        D_ = D if D is not None else u.new_zeros(u.shape[1])
        z_ = z if z is not None else u
        args = (_np(u), _np(delta), _np(A), _np(Bt), _np(Ct), _np(D_), _np(z_))
        _scan_fused(*args, z is not None, out)
        y = torch.from_numpy(out).to(u.dtype).transpose(1, 2)  # (b, d, L), a view
    if torch.get_num_threads() != threads:
        # numba's OpenMP layer resets the shared OpenMP thread count when it starts up
        torch.set_num_threads(threads)
    return y
