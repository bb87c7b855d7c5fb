"""The fast selective scan equals the sequential reference, forward and backward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.errors import LearnerError
from learner.seg.scan import _exp_array, selective_scan, selective_scan_ref


def _inputs(b: int, d: int, L: int, n: int, *, seed: int, dt_shift: float = 0.0):
    g = torch.Generator().manual_seed(seed)
    return {
        "u": torch.randn(b, d, L, generator=g),
        "delta": torch.randn(b, d, L, generator=g) + dt_shift,
        "A": -torch.rand(d, n, generator=g) * 8.0 - 0.1,
        "B": torch.randn(b, n, L, generator=g),
        "C": torch.randn(b, n, L, generator=g),
        "D": torch.randn(d, generator=g),
        "z": torch.randn(b, d, L, generator=g),
        "delta_bias": torch.randn(d, generator=g),
    }


def _run(fn, inputs):
    leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
    y = fn(
        leaves["u"],
        leaves["delta"],
        leaves["A"],
        leaves["B"],
        leaves["C"],
        leaves["D"],
        leaves["z"],
        delta_bias=leaves["delta_bias"],
        delta_softplus=True,
    )
    weights = torch.linspace(-1.0, 1.0, y.numel()).reshape(y.shape)
    grads = torch.autograd.grad((y * weights).sum(), list(leaves.values()))
    return y.detach(), dict(zip(leaves, grads, strict=True))


@pytest.mark.parametrize(
    ("shape", "dt_shift"),
    [((2, 6, 97, 16), 0.0), ((1, 3, 1, 4), 0.0), ((2, 4, 40, 16), 3.0), ((3, 5, 64, 8), -4.0)],
)
def test_fast_scan_matches_reference_forward_and_backward(shape, dt_shift):
    inputs = _inputs(*shape, seed=sum(shape), dt_shift=dt_shift)
    y_ref, g_ref = _run(selective_scan_ref, inputs)
    y_fast, g_fast = _run(selective_scan, inputs)
    scale = max(1.0, float(y_ref.abs().max()))
    assert (y_fast - y_ref).abs().max() / scale < 1e-5
    for name in inputs:
        gs = max(1.0, float(g_ref[name].abs().max()))
        assert (g_fast[name] - g_ref[name]).abs().max() / gs < 1e-5, name


def test_scan_without_optional_terms_is_the_bare_recurrence():
    inputs = _inputs(1, 2, 5, 3, seed=1)
    u, delta, A, B, C = (inputs[k] for k in ("u", "delta", "A", "B", "C"))
    y = selective_scan(u, delta, A, B, C)
    h = torch.zeros(2, 3)
    for t in range(5):
        h = (
            torch.exp(delta[0, :, t, None] * A) * h
            + delta[0, :, t, None] * u[0, :, t, None] * B[0, :, t]
        )
        torch.testing.assert_close(y[0, :, t], h @ C[0, :, t], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    ("shape", "dt_shift", "optional"),
    [((2, 4, 33, 16), 0.0, True), ((4, 12, 300, 16), -3.0, True), ((2, 5, 17, 8), 2.0, False)],
)
def test_fused_inference_path_matches_autograd_path_and_reference(shape, dt_shift, optional):
    # Without autograd the fused kernel (exp, D u and the silu gate in the loop) runs instead.
    inputs = _inputs(*shape, seed=3, dt_shift=dt_shift)
    if not optional:
        inputs = {k: v for k, v in inputs.items() if k not in ("D", "z")}
    args = [inputs.get(k) for k in ("u", "delta", "A", "B", "C", "D", "z")]
    kw = {"delta_bias": inputs["delta_bias"], "delta_softplus": True}
    with torch.inference_mode():
        y_fused = selective_scan(*args, **kw)
        y_ref = selective_scan_ref(*args, **kw)
    leaves = [a.clone().requires_grad_() if a is not None else None for a in args]
    y_autograd = selective_scan(*leaves, **kw).detach()
    scale = max(1.0, float(y_ref.abs().max()))
    assert (y_fused - y_ref).abs().max() / scale < 1e-5
    assert (y_fused - y_autograd).abs().max() / scale < 1e-5


def test_vectorised_exp_is_float32_exact():
    x = torch.linspace(-87.0, 88.0, 200_001).numpy()
    out = np.empty_like(x)
    _exp_array(x, out)
    exact = np.exp(x.astype(np.float64))
    # a few ulp: inlined into fastmath kernels, its range reduction may be reassociated
    assert np.abs(out / exact - 1.0).max() < 5e-7
    # outside the range it saturates: tiny stays tiny (not NaN), huge stays finite
    _exp_array(np.array([-1e4, -100.0, 100.0, 1e4], np.float32), out[:4])
    assert (out[:2] < 2e-38).all() and np.isfinite(out[2:4]).all() and (out[2:4] > 1e38).all()


@pytest.mark.parametrize("fn", [selective_scan, selective_scan_ref])
def test_bad_shapes_are_rejected(fn):
    x = _inputs(1, 4, 8, 16, seed=0)
    with pytest.raises(LearnerError, match="u and delta"):
        fn(x["u"], x["delta"][..., :4], x["A"], x["B"], x["C"])
    with pytest.raises(LearnerError, match="A must be"):
        fn(x["u"], x["delta"], x["A"][:2], x["B"], x["C"])
    with pytest.raises(LearnerError, match="B and C"):
        fn(x["u"], x["delta"], x["A"], x["B"][:, :3], x["C"])
