"""Gaussian basis model (Sec. 2.2.2): evaluation, ridge fit, R_obs, demo checks."""

import numpy as np
import pytest

from learner.basis import DemoError, GaussianBasis, demo_phase, fit_demos, fit_weights, reconstruct
from learner.enbip_kernel import gaussian_basis_row


def test_basis_values_and_fast_row_agree() -> None:
    basis = GaussianBasis(15)
    assert basis.sigma == pytest.approx(1 / 14)
    phase = np.linspace(0, 1, 101)
    Phi = basis(phase)
    assert Phi.shape == (101, 15)
    g = np.exp(-0.5 * ((phase[:, None] - np.linspace(0, 1, 15)) / basis.sigma) ** 2)
    np.testing.assert_allclose(Phi, g / g.sum(axis=1, keepdims=True), rtol=1e-13)
    # The compiled three-exponential recurrence equals the closed form, also for narrow widths.
    for width in (None, 0.001, 0.02, 0.3):
        b = GaussianBasis(15, width=width)
        kappa = 0.5 / (14 * b.sigma) ** 2
        row = np.empty(15)
        for p in phase:
            gaussian_basis_row(p, 15, kappa, row)
            np.testing.assert_allclose(row, b(p), rtol=1e-9, atol=1e-15)


def test_fit_reproduces_smooth_curves_of_any_length() -> None:
    basis = GaussianBasis(15)
    for T in (40, 250, 1000):
        t = demo_phase(T)
        Y = np.stack([np.sin(2 * np.pi * t), np.exp(-3 * t), 0.3 + t**2], axis=1)
        w = fit_weights(Y, basis)
        assert w.shape == (3, 15)
        np.testing.assert_allclose(reconstruct(w, basis, t), Y, atol=1e-2)


def test_fit_demos_noise_and_velocity() -> None:
    rng = np.random.default_rng(0)
    basis = GaussianBasis(10)
    sigma = np.array([0.01, 0.1])
    demos = []
    for T in (200, 260, 330):
        t = demo_phase(T)
        clean = np.stack([np.sin(np.pi * t), np.cos(np.pi * t)], axis=1)
        demos.append(clean + sigma * rng.standard_normal((T, 2)))
    fit = fit_demos(demos, basis)
    assert fit.weights.shape == (3, 2, 10)
    np.testing.assert_allclose(fit.phase_velocities, 1 / np.array([200, 260, 330]))
    np.testing.assert_array_equal(fit.lengths, [200, 260, 330])
    # Residual variance estimates the noise (B of T degrees of freedom are used by the fit).
    np.testing.assert_allclose(np.sqrt(fit.R_obs), sigma, rtol=0.1)


def test_bad_demos_raise() -> None:
    basis = GaussianBasis(15)
    good = np.zeros((30, 3))
    with pytest.raises(DemoError, match="at least 2 demos"):
        fit_demos([good], basis)
    with pytest.raises(DemoError, match="same D"):
        fit_demos([good, np.zeros((30, 4))], basis)
    bad = good.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DemoError, match="NaN"):
        fit_demos([good, bad], basis)
    with pytest.raises(DemoError, match="fewer than the 15 basis functions"):
        fit_demos([good, np.zeros((10, 3))], basis)
    with pytest.raises(DemoError, match=r"\(T, D\)"):
        fit_demos([good, np.zeros(30)], basis)
    with pytest.raises(DemoError, match="n_basis"):
        GaussianBasis(1)
    with pytest.raises(DemoError, match="width"):
        GaussianBasis(5, width=-1.0)
