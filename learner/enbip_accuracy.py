"""How well an enBIP run estimates the phase: the phase accuracy benchmark.

Two problems, one measure:

* :func:`synthetic_accuracy`: seeded synthetic problems of the paper's sizes (N = 50 time-warped
  demos of 250–350 steps, D = 12, B = 15, :meth:`learner.synthetic.SyntheticTask.warped_demo`),
  each filtered on held-out warped demos under every observation strategy A–D and several
  filter seeds (one filter draw alone varies the error about 2×);
* :func:`leave_one_out_accuracy`: recorded demos, fit on N-1, filter the held-out demo's own
  observations.

Both compare the estimated phase φ̄_t with the held-out demo's normalised time ``t/(T-1)`` (the
phase the model is fitted with, Sec. 2.2.2) and the one-step prediction ``Ψ(φ̄_t + φ̇_t)ᵀ w̄``
(Eq. 13) with the next observation ``y_{t+1}``, separately over observed and unobserved
dimensions (RMS divided by each dimension's spread over the demos, so that dimensions of
different units weigh alike).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.enbip import EnBIP
from learner.synthetic import SyntheticTask
from learner.system_state import observation_mask

FloatArray = NDArray[np.float64]

STRATEGIES = ("A", "B", "C", "D")

#: Fits a model to demos (so a benchmark can vary the basis and its regularisation).
Fitter = Callable[[Sequence[FloatArray]], EnBIP]


@dataclass(frozen=True)
class Accuracy:
    """Phase and prediction errors averaged over runs.

    Attributes:
        phase_mae: mean |φ̄_t − t/(T−1)| over all steps of all runs.
        phase_mae_final: mean |φ̄ − 1| at the last step of each run.
        phase_mae_runs: ``(R,)`` phase MAE of each run.
        pred_observed: normalised RMS one-step prediction error, observed dimensions.
        pred_unobserved: the same over unobserved dimensions (NaN if every run observes all).
        runs: number of runs R.
        phase_mae_by_decile: ``(10,)`` mean |φ̄_t − t/(T−1)| over the steps whose normalised
            time lies in each tenth of the run (where along the demos the error is made).
    """

    phase_mae: float
    phase_mae_final: float
    phase_mae_runs: FloatArray
    pred_observed: float
    pred_unobserved: float
    runs: int
    phase_mae_by_decile: tuple[float, ...] = ()

    def as_dict(self, prefix: str = "") -> dict[str, Any]:
        """The figures as a flat JSON-ready dict, keys prefixed."""
        runs = self.phase_mae_runs
        return {
            f"{prefix}phase_mae_by_decile": [round(v, 5) for v in self.phase_mae_by_decile],
            f"{prefix}phase_mae": self.phase_mae,
            f"{prefix}phase_mae_final": self.phase_mae_final,
            f"{prefix}phase_mae_run_std": float(runs.std()) if runs.size else float("nan"),
            f"{prefix}pred_observed_rms": self.pred_observed,
            f"{prefix}pred_unobserved_rms": self.pred_unobserved,
            f"{prefix}runs": float(self.runs),
        }


@dataclass
class _Tally:
    phase: list[float]
    final: list[float]
    obs_sq: list[float]
    obs_n: list[int]
    hid_sq: list[float]
    hid_n: list[int]
    decile_sum: NDArray[np.float64]
    decile_n: NDArray[np.float64]

    @classmethod
    def empty(cls) -> _Tally:
        return cls([], [], [], [], [], [], np.zeros(10), np.zeros(10))

    def add(
        self, model: EnBIP, y: FloatArray, mask: NDArray[np.bool_], rng: Any, **kw: Any
    ) -> None:
        T = y.shape[0]
        truth = np.linspace(0.0, 1.0, T)
        run = model.start(observed=mask, rng=rng, **kw)
        obs = np.where(mask, y, 0.0)
        phase = np.empty(T)
        pred = np.empty_like(y)
        for t in range(T):
            est = run.step(obs[t])
            phase[t] = est.phase
            pred[t] = est.prediction
        _, spread = model.distribution(truth)
        scale = np.maximum(spread.mean(axis=0), 1e-12)
        err = ((pred[:-1] - y[1:]) / scale) ** 2  # (T-1, D)
        decile = np.minimum((truth * 10).astype(int), 9)
        self.decile_sum += np.bincount(decile, weights=np.abs(phase - truth), minlength=10)
        self.decile_n += np.bincount(decile, minlength=10)
        self.phase.append(float(np.mean(np.abs(phase - truth))))
        self.final.append(abs(float(phase[-1]) - 1.0))
        self.obs_sq.append(float(err[:, mask].sum()))
        self.obs_n.append(int(err[:, mask].size))
        self.hid_sq.append(float(err[:, ~mask].sum()))
        self.hid_n.append(int(err[:, ~mask].size))

    def result(self) -> Accuracy:
        hid_n = sum(self.hid_n)
        return Accuracy(
            phase_mae=float(np.mean(self.phase)),
            phase_mae_final=float(np.mean(self.final)),
            phase_mae_runs=np.asarray(self.phase),
            pred_observed=float(np.sqrt(sum(self.obs_sq) / max(sum(self.obs_n), 1))),
            pred_unobserved=float(np.sqrt(sum(self.hid_sq) / hid_n)) if hid_n else float("nan"),
            runs=len(self.phase),
            phase_mae_by_decile=tuple(
                float(v) for v in self.decile_sum / np.maximum(self.decile_n, 1)
            ),
        )


def default_fitter(n_basis: int = 15, **fit_options: Any) -> Fitter:
    """A :data:`Fitter` calling ``EnBIP.fit(demos, n_basis, **fit_options)``."""

    def fit(demos: Sequence[FloatArray]) -> EnBIP:
        return EnBIP.fit(demos, n_basis=n_basis, **fit_options)

    return fit


def synthetic_accuracy(
    *,
    problems: int = 3,
    filter_seeds: int = 3,
    tests: int = 2,
    n_demos: int = 50,
    n_dims: int = 12,
    warp: float = 0.3,
    hold: float = 0.0,
    strategies: Sequence[str] = STRATEGIES,
    fitter: Fitter | None = None,
    start_options: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> Accuracy:
    """Phase MAE on seeded synthetic problems with time-warped demos (the issue's part a).

    Problem k draws a task and ``n_demos`` warped demos of 250–350 steps from seed
    ``seed + k``, then ``tests`` held-out warped demos; each is filtered under every strategy
    with filter seeds ``0 … filter_seeds-1``.
    """
    fit = fitter or default_fitter()
    tally = _Tally.empty()
    for k in range(problems):
        rng = np.random.default_rng(seed + k)
        task = SyntheticTask.create(rng, n_dims=n_dims)
        model = fit(task.warped_demos(rng, n_demos, 250, 350, warp=warp, hold=hold))
        held = [
            task.warped_demo(rng, int(rng.integers(250, 351)), warp=warp, hold=hold)[0]
            for _ in range(tests)
        ]
        for y in held:
            for strategy in strategies:
                mask = observation_mask(strategy)  # type: ignore[arg-type]
                for s in range(filter_seeds):
                    tally.add(model, y, mask, np.random.default_rng(s), **dict(start_options or {}))
    return tally.result()


def leave_one_out_accuracy(
    demos: Sequence[ArrayLike],
    *,
    strategies: Sequence[str] = ("A",),
    filter_seeds: int = 1,
    fitter: Fitter | None = None,
    start_options: Mapping[str, Any] | None = None,
    max_folds: int | None = None,
) -> Accuracy:
    """Leave-one-out on recorded demos (the issue's part b): fit on N-1, filter the one left out.

    Args:
        demos: N arrays ``(T_i, D)`` (D = 12 for the strategies to apply).
        strategies: observation strategies to filter under.
        filter_seeds: filter seeds per fold and strategy.
        fitter: how to fit (default: ``EnBIP.fit(demos, 15)``).
        start_options: keyword options of :meth:`EnBIP.start`.
        max_folds: leave out only the first this many demos (all by default).
    """
    arrays = [np.asarray(d, dtype=float) for d in demos]
    fit = fitter or default_fitter()
    tally = _Tally.empty()
    folds = len(arrays) if max_folds is None else min(max_folds, len(arrays))
    for i in range(folds):
        model = fit(arrays[:i] + arrays[i + 1 :])
        for strategy in strategies:
            mask = observation_mask(strategy)  # type: ignore[arg-type]
            for s in range(filter_seeds):
                tally.add(
                    model, arrays[i], mask, np.random.default_rng(s), **dict(start_options or {})
                )
    return tally.result()
