"""The phase accuracy benchmark, the paper filter kept for the ablation."""

import math

import numpy as np
import pytest

from learner.enbip import (
    PAPER_PHASE_MEAN,
    PAPER_PHASE_VAR,
    PAPER_PROCESS_NOISE,
    PRIOR_MEMBERS,
    EnBIP,
    EnBIPError,
    leave_out_residuals,
)
from learner.enbip_accuracy import Accuracy, leave_one_out_accuracy, synthetic_accuracy
from learner.synthetic import SyntheticTask


def test_robust_filter_beats_the_paper_filter_on_time_warped_demos_with_idle_ends() -> None:
    # Warped demos that hold their end for a fifth of the time (as the scan demos do): there the
    # observations say nothing about the phase and only φ̇ carries it.
    def accuracy(name: str) -> Accuracy:
        return synthetic_accuracy(
            problems=3, filter_seeds=1, tests=2, hold=0.2, start_options={"filter": name}
        )

    paper, robust = accuracy("paper"), accuracy("robust")
    # measured: paper 0.0275, robust 0.0146
    assert paper.phase_mae > 0.022 > 0.018 > robust.phase_mae
    assert robust.runs == paper.runs == 24
    # the one-step predictions stay about as good (measured +11 % and +6 %)
    assert robust.pred_observed < 1.2 * paper.pred_observed
    assert robust.pred_unobserved < 1.2 * paper.pred_unobserved


def test_robust_filter_meets_the_synthetic_goal_that_the_paper_filter_misses() -> None:
    # The benchmark's synthetic problem (`bench enbip --accuracy`), one filter seed per run.
    def accuracy(**start: object) -> Accuracy:
        return synthetic_accuracy(problems=3, filter_seeds=1, tests=2, start_options=start)

    paper, robust = accuracy(filter="paper"), accuracy(filter="robust")
    # measured (3 filter seeds): paper 0.031, robust 0.0144; the goal of #13 is 0.015
    assert paper.phase_mae > 0.025 > 0.016 > robust.phase_mae
    assert robust.pred_observed < 1.2 * paper.pred_observed
    # the deterministic update is what buys most of it
    stochastic = accuracy(filter="robust", update="stochastic")
    assert stochastic.phase_mae > robust.phase_mae + 0.001


def test_deterministic_fast_step_equals_the_reference() -> None:
    task = SyntheticTask.create(np.random.default_rng(11))
    model = EnBIP.fit(task.warped_demos(np.random.default_rng(12), 20, 200, 260))
    y, _ = task.warped_demo(np.random.default_rng(13), 200)
    fast = model.start(rng=np.random.default_rng(2), weight_gain=0.3)
    ref = model.start(rng=np.random.default_rng(2), weight_gain=0.3, method="reference")
    for obs in y:
        a, b = fast.step(obs), ref.step(obs)
        assert a.phase == pytest.approx(b.phase, abs=1e-10)
        np.testing.assert_allclose(a.prediction, b.prediction, rtol=1e-8, atol=1e-10)
    with pytest.raises(EnBIPError, match="update must be"):
        model.start(update="square-root")  # type: ignore[arg-type]


def test_a_mean_reverting_velocity_pulls_each_member_back_to_its_own_speed() -> None:
    task = SyntheticTask.create(np.random.default_rng(11))
    model = EnBIP.fit(task.warped_demos(np.random.default_rng(12), 20, 200, 260))
    y, _ = task.warped_demo(np.random.default_rng(13), 200)
    kw = {"velocity_reversion": 0.05, "process_noise": 1e-9}
    fast = model.start(rng=np.random.default_rng(2), **kw)  # type: ignore[arg-type]
    ref = model.start(rng=np.random.default_rng(2), method="reference", **kw)  # type: ignore[arg-type]
    by_hand = model.start(rng=np.random.default_rng(2), process_noise=1e-9)
    plain = model.start(rng=np.random.default_rng(2), process_noise=1e-9)
    v0 = by_hand.ensemble[1].copy()  # the members' own 1/T_i
    apart = 0.0
    for obs in y:
        a, b, c = fast.step(obs), ref.step(obs), by_hand.step(obs)
        assert a.phase == pytest.approx(b.phase, abs=1e-10)
        np.testing.assert_allclose(a.prediction, b.prediction, rtol=1e-8, atol=1e-10)
        # the same as the constant-velocity filter with φ̇ pulled back by hand after each step
        assert a.phase == pytest.approx(c.phase, abs=1e-10)
        by_hand._XT[:, 1] += 0.05 * (v0 - by_hand._XT[:, 1])
        apart = max(apart, abs(a.phase - plain.step(obs).phase))
    assert apart > 1e-3  # and not the constant-velocity filter itself
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(EnBIPError, match="velocity_reversion"):
            model.start(velocity_reversion=bad)


def test_paper_filter_reproduces_the_numbers_before_issue_13() -> None:
    # Recorded with commit 503f658 (the paper's q = 1e-8 was then the only filter).
    task = SyntheticTask.create(np.random.default_rng(7))
    model = EnBIP.fit(task.demos(np.random.default_rng(8), 50, 250, 350), n_basis=15)
    y, _ = task.demo(np.random.default_rng(21), 300)
    run = model.start(rng=np.random.default_rng(5), filter="paper")
    phase = [run.step(obs).phase for obs in y]
    assert phase[99] == pytest.approx(0.331012122552437, rel=1e-9)
    assert phase[199] == pytest.approx(0.6651103451769272, rel=1e-9)
    assert sum(phase) == pytest.approx(150.00312257512672, rel=1e-12)
    explicit = model.start(
        rng=np.random.default_rng(5),
        process_noise=PAPER_PROCESS_NOISE,
        noise_scale=1.0,
        update="stochastic",
        phase_mean=PAPER_PHASE_MEAN,
        phase_var=PAPER_PHASE_VAR,
        representation_noise=0.0,
    )
    assert [explicit.step(obs).phase for obs in y] == phase


def test_robust_process_noise_comes_from_the_demos_duration_spread() -> None:
    task = SyntheticTask.create(np.random.default_rng(3))
    rng = np.random.default_rng(4)
    equal = EnBIP.fit([task.demo(rng, 200)[0] for _ in range(5)])
    assert equal.velocity_process_noise() == 0.0  # one speed: nothing to wander
    lengths = [150, 200, 250, 300]
    model = EnBIP.fit([task.demo(rng, T)[0] for T in lengths])
    speeds = 1.0 / np.array(lengths)
    assert model.velocity_process_noise(1.0) == pytest.approx(np.var(speeds) / np.mean(lengths))
    with pytest.raises(EnBIPError, match="filter must be 'paper' or 'robust'"):
        model.start(filter="kalman")  # type: ignore[arg-type]


def test_warped_demos_keep_their_ends_and_hold() -> None:
    task = SyntheticTask.create(np.random.default_rng(0))
    clean_end = task.clean(np.array([0.0, 1.0]), np.zeros(3))
    y, phase = task.warped_demo(
        np.random.default_rng(1), 200, warp=0.4, hold=0.25, style=np.zeros(3)
    )
    np.testing.assert_allclose(phase, np.linspace(0, 1, 200))
    np.testing.assert_allclose(y[[0, -1]], clean_end, atol=5 * task.noise)
    tail = y[int(0.8 * 200) :]
    assert np.all(tail.std(axis=0) < 2 * task.noise)  # the held end does not move


def test_leave_one_out_runs_every_fold() -> None:
    task = SyntheticTask.create(np.random.default_rng(2))
    demos = task.warped_demos(np.random.default_rng(3), 9, 120, 160)
    acc = leave_one_out_accuracy(demos, strategies=("A", "B"), max_folds=3)
    assert acc.runs == 6 and acc.phase_mae_runs.shape == (6,)
    assert acc.phase_mae < 0.1 and np.isfinite(acc.pred_observed + acc.pred_unobserved)
    # the tenths of normalised time: the same errors, split by where in the runs they fell
    dec = np.asarray(acc.phase_mae_by_decile)
    assert dec.shape == (10,) and np.all(dec >= 0)
    assert dec.min() < acc.phase_mae < dec.max()
    assert acc.as_dict("x_")["x_phase_mae_by_decile"] == [round(v, 5) for v in dec]


def test_few_demos_robust_filter_beats_the_paper_filter_and_the_weight_gain_helps() -> None:
    def accuracy(**start: object) -> Accuracy:
        return synthetic_accuracy(
            problems=2, filter_seeds=1, tests=2, n_demos=8, hold=0.2, start_options=start
        )

    paper = accuracy(filter="paper")
    robust = accuracy(filter="robust")
    damped = accuracy(filter="robust", weight_gain=0.3)  # the scan's
    # measured: paper 0.088, robust 0.034, robust with weight gain 0.3 0.035 (with the paper's
    # start phase N(0.01, 1e-4): robust 0.046, its unobserved prediction 2.64)
    assert paper.phase_mae > 0.07 > 0.04 > max(robust.phase_mae, damped.phase_mae)
    assert robust.pred_observed < 0.6 * paper.pred_observed  # measured 0.51 vs 1.45
    assert robust.pred_unobserved < 0.6 * paper.pred_unobserved  # 0.96 vs 2.16
    # the damped weight update predicts better again: 0.28 vs 0.51, 0.68 vs 0.96
    assert damped.pred_observed < 0.7 * robust.pred_observed
    assert damped.pred_unobserved < 0.8 * robust.pred_unobserved


def test_the_robust_filter_starts_at_phase_zero_and_that_helps_few_demos() -> None:
    task = SyntheticTask.create(np.random.default_rng(3))
    model = EnBIP.fit(task.demos(np.random.default_rng(4), 8, 250, 350), n_basis=15)
    phases = model.start(rng=np.random.default_rng(0)).ensemble[0]
    assert abs(phases.mean()) < 0.01 and phases.std() < 0.005  # N(0, 1e-5), reflected at 0
    paper = model.start(rng=np.random.default_rng(0), filter="paper").ensemble[0]
    assert paper.mean() > 0.005  # the paper's N(0.01, 1e-4)

    def accuracy(**start: object) -> Accuracy:
        return synthetic_accuracy(
            problems=2, filter_seeds=1, tests=2, n_demos=8, hold=0.2, start_options=start
        )

    # measured: 0.034 from phase 0, 0.046 from the paper's start phase
    new = accuracy(filter="robust")
    old = accuracy(filter="robust", phase_mean=PAPER_PHASE_MEAN, phase_var=PAPER_PHASE_VAR)
    assert new.phase_mae < old.phase_mae - 0.006
    assert new.phase_mae_by_decile[0] < old.phase_mae_by_decile[0]


def test_the_representation_error_is_what_the_others_span_cannot_express() -> None:
    task = SyntheticTask.create(np.random.default_rng(11))
    demos = task.demos(np.random.default_rng(12), 30, 250, 350)
    many = EnBIP.fit(demos, n_basis=15)
    few = EnBIP.fit(demos[:8], n_basis=15)
    assert np.all(few.representation_error() > many.representation_error())
    assert np.all(many.representation_error() > 0)
    # demos that are combinations of three shapes: any one is a combination of the others
    rng = np.random.default_rng(13)
    base = [d[:260] for d in demos[:3]]
    mixed = [
        sum(c * b for c, b in zip(rng.dirichlet(np.ones(3)), base, strict=True)) for _ in range(8)
    ]
    spanned = EnBIP.fit(mixed, n_basis=15)
    assert np.all(spanned.representation_error() < 1e-9 * few.representation_error())
    # the robust filter's observed variance is noise_scale·(R_obs + c·R_rep); the paper's is R_obs
    mask = np.ones(12, dtype=bool)
    mask[6:] = False
    run = few.start(observed=mask, noise_scale=300.0, representation_noise=0.03)
    want = 300.0 * (few.R_obs + 0.03 * few.representation_error())
    np.testing.assert_allclose(run._R[mask], want[mask], rtol=1e-12)
    assert np.all(few.start(filter="paper")._R == few.R_obs)
    with pytest.raises(EnBIPError, match="representation_noise"):
        few.start(representation_noise=-1.0)


def test_the_representation_error_of_many_demos_leaves_out_an_even_sample(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    task = SyntheticTask.create(np.random.default_rng(14))
    demos = task.demos(np.random.default_rng(15), 12, 250, 300)
    full = EnBIP.fit(demos, n_basis=15).representation_error()
    monkeypatch.setattr("learner.enbip.REPRESENTATION_LEAVE_OUTS", 4)
    sampled = EnBIP.fit(demos, n_basis=15)
    W = sampled.weights
    r = leave_out_residuals(W, [0, 4, 7, 11])  # np.linspace(0, 11, 4), rounded
    # each residual is orthogonal to the others' deviations and is what the span cannot reach
    for k, j in enumerate((0, 4, 7, 11)):
        others = np.delete(W.reshape(12, -1), j, axis=0)
        A = others - others.mean(axis=0)
        assert np.abs(A @ r[k].ravel()).max() < 1e-9 * np.linalg.norm(A) * np.linalg.norm(r[k])
        assert np.linalg.norm(r[k]) > 0
    Psi = sampled.basis(np.linspace(0.0, 1.0, 101))
    want = np.mean(np.einsum("gb,jdb->jgd", Psi, r) ** 2, axis=(0, 1))
    np.testing.assert_allclose(sampled.representation_error(), want, rtol=1e-9)
    assert not np.allclose(want, full, rtol=1e-3)  # a sample, not every demo


def test_prior_members_fill_the_ensemble_and_the_fast_step_equals_the_reference() -> None:
    task = SyntheticTask.create(np.random.default_rng(5))
    model = EnBIP.fit(task.warped_demos(np.random.default_rng(6), 8, 200, 260))
    y, _ = task.warped_demo(np.random.default_rng(7), 150)
    kw = {"min_members": PRIOR_MEMBERS, "weight_gain": 0.3}
    fast = model.start(rng=np.random.default_rng(1), **kw)  # type: ignore[arg-type]
    ref = model.start(rng=np.random.default_rng(1), method="reference", **kw)  # type: ignore[arg-type]
    X0 = fast.ensemble
    assert X0.shape == (182, 50)
    demo_w = model.weights.reshape(8, -1)
    np.testing.assert_array_equal(X0[2:, :8].T, demo_w)  # the demos first, as they are
    assert np.all(X0[1] > 0)
    # the drawn members share the demos' mean and spread, entry by entry
    np.testing.assert_allclose(X0[2:, 8:].mean(axis=1), demo_w.mean(axis=0), atol=0.5)
    for obs in y:
        a, b = fast.step(obs), ref.step(obs)
        assert a.phase == pytest.approx(b.phase, abs=1e-10)
        np.testing.assert_allclose(a.prediction, b.prediction, rtol=1e-8, atol=1e-10)
    assert model.start(rng=0).ensemble.shape == (182, 8)
    assert model.start(rng=0, ensemble_size=4, min_members=6).ensemble.shape == (182, 6)
    with pytest.raises(EnBIPError, match="min_members"):
        model.start(min_members=-1)
    with pytest.raises(EnBIPError, match="weight_gain"):
        model.start(weight_gain=-0.5)
