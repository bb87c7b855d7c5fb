"""enBIP (Sec. 2.2.3–2.2.4): fast vs reference step, Kalman limit, phase tracking, I/O, errors."""

from pathlib import Path

import numpy as np
import pytest

from learner.basis import DemoError, GaussianBasis, demo_phase
from learner.enbip import FORMAT_VERSION, EnBIP, EnBIPError, ModelFileError
from learner.synthetic import SyntheticTask
from learner.system_state import observation_mask


@pytest.fixture(scope="module")
def task() -> SyntheticTask:
    return SyntheticTask.create(np.random.default_rng(7))


@pytest.fixture(scope="module")
def model(task: SyntheticTask) -> EnBIP:
    return EnBIP.fit(task.demos(np.random.default_rng(8), 50, 250, 350), n_basis=15)


def run_through(model: EnBIP, y: np.ndarray, **kwargs: object) -> list:
    run = model.start(**kwargs)  # type: ignore[arg-type]
    return [run.step(obs) for obs in y]


@pytest.mark.parametrize("strategy", ["A", "B", "C", "D"])
def test_fast_step_equals_reference_for_every_strategy(
    model: EnBIP, task: SyntheticTask, strategy: str
) -> None:
    y, _ = task.demo(np.random.default_rng(1), 120)
    mask = observation_mask(strategy)  # type: ignore[arg-type]
    y = np.where(mask, y, np.nan)  # unobserved entries are ignored, even NaN
    fast = model.start(observed=mask, rng=np.random.default_rng(3))
    ref = model.start(observed=mask, rng=np.random.default_rng(3), method="reference")
    assert model.state_dim == 182
    for obs in y:
        a, b = fast.step(obs), ref.step(obs)
        assert a.phase == pytest.approx(b.phase, abs=1e-10)
        assert a.phase_velocity == pytest.approx(b.phase_velocity, abs=1e-12)
        np.testing.assert_allclose(a.prediction, b.prediction, rtol=1e-8, atol=1e-10)
        assert a.prediction.shape == (12,) and np.all(np.isfinite(a.prediction))
    # Same matrix sizes whatever is observed (partial observation by noise, Sec. 2.2.3).
    assert fast.ensemble.shape == ref.ensemble.shape == (182, 50)
    np.testing.assert_allclose(fast.ensemble, ref.ensemble, rtol=1e-8, atol=1e-10)
    assert fast.covariance().shape == (182, 182)


@pytest.mark.parametrize(("n_dims", "n_demos"), [(5, 21), (7, 20), (7, 23)])
@pytest.mark.parametrize("update", ["stochastic", "deterministic"])
def test_fast_step_equals_reference_for_odd_sizes(n_dims: int, n_demos: int, update: str) -> None:
    # The compiled update's products take two dimensions and four members per pass (U = HAᵀXᵀ)
    # and four dimensions and two members (Xᵀ += VU), and the rest apart.
    task = SyntheticTask.create(np.random.default_rng(11), n_dims=n_dims)
    model = EnBIP.fit(task.demos(np.random.default_rng(12), n_demos, 80, 120), n_basis=9)
    y, _ = task.demo(np.random.default_rng(13), 100)
    kw = {"update": update, "weight_gain": 0.3}
    fast = model.start(rng=np.random.default_rng(4), **kw)  # type: ignore[arg-type]
    ref = model.start(rng=np.random.default_rng(4), method="reference", **kw)  # type: ignore[arg-type]
    for obs in y:
        a, b = fast.step(obs), ref.step(obs)
        assert a.phase == pytest.approx(b.phase, abs=1e-10)
        np.testing.assert_allclose(a.prediction, b.prediction, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(fast.ensemble, ref.ensemble, rtol=1e-8, atol=1e-10)
    assert fast.ensemble.shape == (2 + 9 * n_dims, n_demos)


def linear_gaussian_case(n: int, seed: int, method: str) -> tuple[float, float]:
    """One update with a known phase: errors of the ensemble vs the closed-form Kalman update."""
    rng = np.random.default_rng(seed)
    D, B, T = 2, 4, 40
    basis = GaussianBasis(B)
    mu = rng.normal(size=D * B)
    Lw = 0.5 * rng.normal(size=(D * B, D * B))
    Sigma = Lw @ Lw.T + 0.05 * np.eye(D * B)
    W = rng.multivariate_normal(mu, Sigma, size=n)  # (n, D·B), dimension-major
    Phi_t = basis(demo_phase(T))
    demos = [Phi_t @ w.reshape(D, B).T for w in W]
    model = EnBIP.fit(demos, n_basis=B, ridge=0.0, min_noise_var=3.0)
    run = model.start(
        rng=rng,
        phase_mean=0.4,
        phase_var=0.0,
        process_noise=0.0,
        method=method,  # type: ignore[arg-type]
        filter="paper",  # the perturbed observations of Eq. (6), R_obs as fitted
    )
    phase = 0.4 + 1.0 / T  # after one constant-velocity step
    H = np.kron(np.eye(D), basis(phase)[None, :])  # (D, D·B)
    R = np.diag(model.R_obs)
    y = H @ rng.multivariate_normal(mu, Sigma) + rng.normal(size=D) * 0.2
    run.step(y)
    G = Sigma @ H.T @ np.linalg.inv(H @ Sigma @ H.T + R)
    m_kf = mu + G @ (y - H @ mu)
    P_kf = Sigma - G @ H @ Sigma
    X = run.ensemble
    assert np.allclose(X[0], phase)  # phase known and unchanged by the update
    m_err = np.linalg.norm(X[2:].mean(axis=1) - m_kf) / np.sqrt(np.trace(Sigma))
    P_err = np.linalg.norm(np.cov(X[2:]) - P_kf) / np.linalg.norm(P_kf)
    return float(m_err), float(P_err)


@pytest.mark.parametrize("method", ["fast", "reference"])
def test_ensemble_update_approaches_kalman_update(method: str) -> None:
    small = np.mean([linear_gaussian_case(20, s, method) for s in range(4)], axis=0)
    large = np.mean([linear_gaussian_case(2000, s, method) for s in range(4)], axis=0)
    assert large[0] < small[0] / 3 and large[0] < 0.05
    # The posterior spread is right only if the perturbation has standard deviation sqrt(R)
    # (with R = 3 used as a standard deviation this error is ≈ 0.18).
    assert large[1] < small[1] / 3 and large[1] < 0.1


def test_phase_tracks_true_phase(model: EnBIP, task: SyntheticTask) -> None:
    errors = []
    for seed in range(3):
        y, phase = task.demo(np.random.default_rng(10 + seed), 300)
        est = run_through(model, y, rng=np.random.default_rng(seed))
        errors.append(np.mean(np.abs(np.array([e.phase for e in est]) - phase)))
        assert est[-1].done and est[-1].phase >= 0.98
        assert not est[len(est) // 2].done
    assert np.mean(errors) < 0.02


@pytest.mark.parametrize("strategy", ["A", "C"])
def test_phase_velocity_adapts_to_faster_and_slower_runs(
    model: EnBIP, task: SyntheticTask, strategy: str
) -> None:
    mask = observation_mask(strategy)  # type: ignore[arg-type]
    demo_speed = float(np.mean(model.phase_velocities))
    speeds = {}
    for T in (170, 480):  # demos took 250–350 steps
        y, phase = task.demo(np.random.default_rng(T), T)
        est = run_through(model, y, observed=mask, rng=np.random.default_rng(1))
        speeds[T] = np.mean([e.phase_velocity for e in est[-50:]])
        assert np.mean(np.abs(np.array([e.phase for e in est]) - phase)) < 0.03
        assert speeds[T] * T == pytest.approx(1.0, rel=0.2)
    assert speeds[170] > 1.3 * demo_speed and speeds[480] < demo_speed / 1.3


def test_unobserved_dimensions_are_predicted_from_observed(
    model: EnBIP, task: SyntheticTask
) -> None:
    image_only = observation_mask("C")
    hidden = ~image_only
    ratios = []
    for seed in range(3):
        y, phase = task.demo(np.random.default_rng(40 + seed), 300)
        clean = task.clean(phase, np.random.default_rng(40 + seed).standard_normal(3))
        est = run_through(
            model, y, observed=image_only, rng=np.random.default_rng(seed), phase_lookahead=0.0
        )
        pred = np.array([e.prediction for e in est])[100:, hidden]
        prior, _ = model.distribution(phase[100:])
        err = np.sqrt(np.mean((pred - clean[100:, hidden]) ** 2))
        err_prior = np.sqrt(np.mean((prior[:, hidden] - clean[100:, hidden]) ** 2))
        ratios.append(err / err_prior)
    assert np.mean(ratios) < 0.5


def test_phase_stays_in_range_without_freezing(model: EnBIP, task: SyntheticTask) -> None:
    y, _ = task.demo(np.random.default_rng(5), 300)
    run = model.start(rng=np.random.default_rng(0), phase_mean=0.0, phase_var=1e-4)
    assert np.all(run.ensemble[0] >= 0.0)
    for obs in np.vstack([y, np.repeat(y[-1:], 80, axis=0)]):  # keep going past the end
        est = run.step(obs)
        assert 0.0 <= est.phase <= 1.0
    X = run.ensemble
    assert np.all(X[0] >= 0) and np.all(np.isfinite(X))
    assert np.std(X[0]) > 1e-4  # members were not piled onto a bound
    assert run.done and est.done and est.step == 380


def test_ensemble_subsampling_and_options(model: EnBIP, task: SyntheticTask) -> None:
    y, _ = task.demo(np.random.default_rng(6), 50)
    run = model.start(rng=np.random.default_rng(0), ensemble_size=20, phase_lookahead=0.05)
    est = [run.step(obs) for obs in y]
    assert run.ensemble.shape == (182, 20)
    np.testing.assert_allclose(est[-1].prediction, run.predict(est[-1].phase + 0.05), atol=1e-9)


def test_save_load_round_trip(model: EnBIP, task: SyntheticTask, tmp_path: Path) -> None:
    path = tmp_path / "model.npz"
    meta = {"q_r": [1.0, 0.0, 0.0, 0.0], "names": ["a"] * 12}
    fitted = EnBIP.fit(task.demos(np.random.default_rng(9), 5, 40, 60), metadata=meta)
    fitted.save(path)
    loaded = EnBIP.load(path)
    assert loaded.metadata == meta and loaded.n_demos == 5 and loaded.state_dim == 182
    y, _ = task.demo(np.random.default_rng(2), 60)
    a = run_through(fitted, y, rng=np.random.default_rng(4))
    b = run_through(loaded, y, rng=np.random.default_rng(4))
    for ea, eb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ea.prediction, eb.prediction)
        assert ea.phase == eb.phase


def test_bad_inputs_raise(model: EnBIP, tmp_path: Path) -> None:
    good = np.zeros((40, 12))
    with pytest.raises(DemoError, match="at least 2 demos"):
        EnBIP.fit([good])
    with pytest.raises(DemoError, match="same D"):
        EnBIP.fit([good, np.zeros((40, 11))])
    with pytest.raises(DemoError, match="NaN or inf"):
        EnBIP.fit([good, np.full((40, 12), np.inf)])
    with pytest.raises(DemoError, match="fewer than the 15 basis functions"):
        EnBIP.fit([good, np.zeros((14, 12))])
    with pytest.raises(EnBIPError, match="JSON"):
        EnBIP.fit([good, good], metadata={"x": object()})
    with pytest.raises(EnBIPError, match=r"observed must be a \(12,\) bool mask"):
        model.start(observed=np.ones(11, dtype=bool))
    with pytest.raises(EnBIPError, match="bool mask"):
        model.start(observed=np.ones(12))
    with pytest.raises(EnBIPError, match="ensemble_size"):
        model.start(ensemble_size=51)
    with pytest.raises(EnBIPError, match="phase_var"):
        model.start(phase_var=-1.0)
    run = model.start(rng=0)
    with pytest.raises(EnBIPError, match=r"observation must have shape \(12,\)"):
        run.step(np.zeros(11))
    bad = np.zeros(12)
    bad[3] = np.nan
    for method in ("fast", "reference"):
        with pytest.raises(EnBIPError, match="NaN or inf in an observed"):
            model.start(rng=0, method=method).step(bad)  # type: ignore[arg-type]
    # Files: not a model at all, an npz without header, another format, another version.
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"definitely not a model")
    with pytest.raises(ModelFileError, match="not an enBIP model file"):
        EnBIP.load(junk)
    single = tmp_path / "single.npy"
    np.save(single, np.zeros(3))
    with pytest.raises(ModelFileError, match="not an enBIP model file"):
        EnBIP.load(single)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(ModelFileError, match="no JSON header"):
        EnBIP.load(other)
    path = tmp_path / "m.npz"
    model.save(path)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    header = str(arrays["header"])
    np.savez(other, **{**arrays, "header": np.array(header.replace("liverscan-enbip", "x"))})
    with pytest.raises(ModelFileError, match="format is not"):
        EnBIP.load(other)
    old = header.replace(f'"version": {FORMAT_VERSION}', '"version": 0')
    np.savez(other, **{**arrays, "header": np.array(old)})
    with pytest.raises(ModelFileError, match="version 0 is incompatible"):
        EnBIP.load(other)


def test_phase_spread_floor_keeps_the_filter_able_to_correct_the_phase(
    model: EnBIP, task: SyntheticTask
) -> None:
    y, phase = task.demo(np.random.default_rng(12), 300)
    start = int(np.searchsorted(phase, 0.5))  # observations from φ = 0.5 on ...
    errs = {}
    for floor in (0.0, 0.03):
        run = model.start(  # ... to an ensemble collapsed at φ = 0.2
            rng=np.random.default_rng(1), phase_mean=0.2, phase_var=1e-12, phase_spread_floor=floor
        )
        est = [run.step(obs) for obs in y[start : start + 60]]
        errs[floor] = abs(est[-1].phase - phase[start + 59])
        if floor:
            assert np.std(run.ensemble[0]) >= floor - 1e-9
    assert errs[0.03] < 0.01 and errs[0.0] > 3 * errs[0.03]  # measured: 0.003 vs 0.022
    # the inflation happens after the update: the first estimate is the paper filter's
    a = model.start(rng=np.random.default_rng(2)).step(y[0])
    b = model.start(rng=np.random.default_rng(2), phase_spread_floor=0.03).step(y[0])
    assert a.phase == b.phase
    np.testing.assert_array_equal(a.prediction, b.prediction)
    with pytest.raises(EnBIPError):
        model.start(phase_spread_floor=-1.0)
