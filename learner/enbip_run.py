"""One enBIP inference run: the ensemble X_t and the recursion of Eqs. (4)–(13).

Created by :meth:`learner.enbip.EnBIP.start`; see :mod:`learner.enbip` for the method. Two step
implementations share the same random draws: ``"fast"`` (the compiled
:func:`learner.enbip_kernel.enkf_step`) and ``"reference"`` (a plain vectorised transcription
with an explicit Kalman gain, kept to test the fast one against).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.basis import reconstruct
from learner.enbip_kernel import enkf_step, work_size
from learner.errors import LearnerError

if TYPE_CHECKING:
    from learner.enbip import EnBIP

FloatArray = NDArray[np.float64]

StepMethod = Literal["fast", "reference"]
#: ``"stochastic"``: the paper's perturbed observations (Eq. 6); ``"deterministic"``: DEnKF.
UpdateName = Literal["stochastic", "deterministic"]

#: Steps of random normals drawn at once (bounded buffer; one generator call per block).
NOISE_BLOCK = 64


class EnBIPError(LearnerError, ValueError):
    """Bad options or observations given to an enBIP model or run."""


@dataclass(frozen=True, slots=True, eq=False)
class Estimate:
    """The result of one :meth:`EnBIPRun.step`.

    Attributes:
        phase: ensemble-mean phase φ̄ after the update, clipped to [0, 1].
        phase_velocity: ensemble-mean phase velocity (phase per step).
        prediction: ``(D,)`` predicted state ``y_pre = Ψ(φ̄ + Δφ)ᵀ w̄``, Eq. (13).
        done: φ̄ has reached the run's ``done_phase`` (paper: 0.98).
        step: number of steps taken so far, this one included.
    """

    phase: float
    phase_velocity: float
    prediction: FloatArray
    done: bool
    step: int


class EnBIPRun:
    """One inference run: the ensemble X_t and the recursion of Eqs. (4)–(13).

    Create it with :meth:`EnBIP.start`. Not thread-safe; one run per scan. Internally the
    ensemble is stored transposed, one member per row, with the weights basis-major
    (column ``2 + b·D + d``) so that the compiled step reads them contiguously;
    :attr:`ensemble` returns the paper's layout.
    """

    def __init__(
        self,
        model: EnBIP,
        *,
        observed: ArrayLike | None,
        rng: np.random.Generator | int | None,
        phase_mean: float,
        phase_var: float,
        process_noise: float,
        noise_scale: float,
        unobserved_noise: float,
        phase_lookahead: float | None,
        ensemble_size: int | None,
        done_phase: float,
        method: StepMethod,
        phase_spread_floor: float = 0.0,
        min_members: int = 0,
        weight_gain: float = 1.0,
        update: UpdateName = "stochastic",
        velocity_reversion: float = 0.0,
        representation_noise: float = 0.0,
    ) -> None:
        D, B, N_all = model.n_dims, model.n_basis, model.n_demos
        fit = model._fit
        if observed is None:
            mask = np.ones(D, dtype=bool)
        else:
            mask = np.asarray(observed)
            if mask.shape != (D,) or mask.dtype != bool:
                raise EnBIPError(
                    f"observed must be a ({D},) bool mask, got shape {mask.shape} "
                    f"dtype {mask.dtype}"
                )
        for name, value in (
            ("phase_mean", phase_mean),
            ("phase_var", phase_var),
            ("process_noise", process_noise),
            ("noise_scale", noise_scale),
            ("unobserved_noise", unobserved_noise),
            ("phase_spread_floor", phase_spread_floor),
            ("weight_gain", weight_gain),
            ("velocity_reversion", velocity_reversion),
            ("representation_noise", representation_noise),
        ):
            if not math.isfinite(value) or (name != "phase_mean" and value < 0.0):
                raise EnBIPError(f"{name} must be a finite number >= 0, got {value}")
        if velocity_reversion > 1.0:
            raise EnBIPError(f"velocity_reversion must lie in [0, 1], got {velocity_reversion}")
        if noise_scale <= 0 or unobserved_noise <= 0:
            raise EnBIPError("noise_scale and unobserved_noise must be > 0")
        if phase_lookahead is not None and not math.isfinite(phase_lookahead):
            raise EnBIPError(f"phase_lookahead must be finite or None, got {phase_lookahead}")
        if method not in ("fast", "reference"):
            raise EnBIPError(f"method must be 'fast' or 'reference', got {method!r}")
        if update not in ("stochastic", "deterministic"):
            raise EnBIPError(f"update must be 'stochastic' or 'deterministic', got {update!r}")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        if ensemble_size is None:
            members = np.arange(N_all)
        else:
            if int(ensemble_size) != ensemble_size or not 2 <= ensemble_size <= N_all:
                raise EnBIPError(f"ensemble_size must be an integer in [2, {N_all}]")
            members = np.sort(gen.choice(N_all, size=int(ensemble_size), replace=False))
        if int(min_members) != min_members or min_members < 0:
            raise EnBIPError(f"min_members must be an integer >= 0, got {min_members}")
        n_extra = max(int(min_members) - int(members.size), 0)
        N = int(members.size) + n_extra
        L = 2 + B * D

        self._basis = model.basis
        self._gen = gen
        self._mask = mask.copy()
        self._method: StepMethod = method
        self._lookahead = math.nan if phase_lookahead is None else float(phase_lookahead)
        self._done_phase = float(done_phase)
        self._spread_floor = float(phase_spread_floor)
        self._weight_gain = float(weight_gain)
        self._deterministic = update == "deterministic"
        self._reversion = float(velocity_reversion)
        self._n_steps = 0
        self.N, self.D, self.B, self.L = N, D, B, L

        # Observation noise (Eq. 6): observed R_obs, unobserved made huge (Sec. 2.2.3).
        R = fit.R_obs
        if representation_noise > 0.0:
            R = R + representation_noise * model.representation_error()
        R = R * noise_scale
        self._R = np.where(mask, R, unobserved_noise * (R + fit.second_moment))
        self._sqrtR = np.sqrt(self._R)
        # Eq. (4) with Δt = 1 step: white-noise-acceleration covariance of (φ, φ̇).
        Q = process_noise * np.array([[1.0 / 3.0, 0.5], [0.5, 1.0]])
        self._LqT = np.linalg.cholesky(Q).T if process_noise > 0 else np.zeros((2, 2))

        # X₀ (Sec. 2.2.3): φ_0,i ~ N(μ, σ²) (reflected at 0), φ̇_0,i = 1/T_i, w_i.
        XT = np.empty((N, L))
        XT[:, 0] = np.abs(phase_mean + math.sqrt(phase_var) * gen.standard_normal(N))
        n_demo = N - n_extra
        XT[:n_demo, 1] = fit.phase_velocities[members]
        XT[:n_demo, 2:] = fit.weights[members].transpose(0, 2, 1).reshape(n_demo, B * D)
        if n_extra:
            XT[n_demo:, 1:] = _prior_members(XT[:n_demo, 1:], n_extra, gen)
        self._XT = XT

        # Random normals, one (N, 2 + D) slab per step, drawn NOISE_BLOCK steps at a time.
        self._Zblock = np.empty((NOISE_BLOCK, N, 2 + D))
        self._zi = NOISE_BLOCK
        # Buffers of the compiled step.
        self._maskf = mask.astype(float)
        self._v0 = XT[:, 1].copy()  # the members' own phase velocities (velocity_reversion)
        self._const = np.concatenate(
            [self._sqrtR, (N - 1) * self._R, self._LqT.reshape(-1), self._v0]
        )
        self._work = np.zeros(work_size(N, D, B))
        self._ypre = self._work[-D:]
        self._kappa = 0.5 / ((B - 1) * self._basis.sigma) ** 2

    # -- state ------------------------------------------------------------------------------

    @property
    def observed(self) -> NDArray[np.bool_]:
        """``(D,)`` mask of the observed dimensions (a copy)."""
        return self._mask.copy()

    def _weights(self) -> FloatArray:
        """``(N, D, B)`` current member weights."""
        return self._XT[:, 2:].reshape(self.N, self.B, self.D).transpose(0, 2, 1)

    @property
    def ensemble(self) -> FloatArray:
        """``(2+BD, N)`` current ensemble X_t, columns ``[φ, φ̇, w]`` with ``w[d·B + b]``."""
        X = np.empty((self.N, self.L))
        X[:, :2] = self._XT[:, :2]
        X[:, 2:] = self._weights().reshape(self.N, -1)
        return X.T

    @property
    def phase(self) -> float:
        """Ensemble-mean phase, clipped to [0, 1]."""
        return min(max(float(self._XT[:, 0].mean()), 0.0), 1.0)

    @property
    def phase_velocity(self) -> float:
        """Ensemble-mean phase velocity (phase per step)."""
        return float(self._XT[:, 1].mean())

    @property
    def done(self) -> bool:
        """φ̄ has reached ``done_phase``."""
        return bool(self._XT[:, 0].mean() >= self._done_phase)

    @property
    def n_steps(self) -> int:
        """Steps taken so far."""
        return self._n_steps

    def covariance(self) -> FloatArray:
        """``(2+BD, 2+BD)`` sample covariance of :attr:`ensemble` (computed on request only)."""
        return np.cov(self.ensemble)

    def predict(self, phase: ArrayLike) -> FloatArray:
        """Mean-weight prediction ``Ψ(φ)ᵀ w̄`` at phases ``(...)`` -> ``(..., D)`` (Eq. 13)."""
        ph = np.clip(np.asarray(phase, dtype=float), 0.0, 1.0)
        w_bar = self._weights().mean(axis=0)
        return reconstruct(w_bar, self._basis, ph.reshape(-1)).reshape(*ph.shape, self.D)

    # -- one step ---------------------------------------------------------------------------

    def step(self, y: ArrayLike) -> Estimate:
        """One propagate (Eq. 4) + ensemble Kalman update (Eqs. 5–11) + prediction (12–13).

        Args:
            y: ``(D,)`` observed system state; entries of unobserved dimensions are ignored
                (they may be NaN).
        """
        yv = np.ascontiguousarray(y, dtype=float)  # one compiled signature for every input
        if yv.shape != self._sqrtR.shape:
            raise EnBIPError(
                f"observation must have shape ({self.D},), got {yv.shape}; pass every dimension "
                "(unobserved entries are ignored)"
            )
        if self._zi == NOISE_BLOCK:
            self._gen.standard_normal(out=self._Zblock)
            self._zi = 0
        Z = self._Zblock[self._zi]
        if self._method == "fast":
            ph, phd, info = enkf_step(
                self._XT,
                Z,
                yv,
                self._maskf,
                self._const,
                self._work,
                self._kappa,
                self._lookahead,
                self._weight_gain,
                self._deterministic,
                self._reversion,
            )
            if info == 2:
                raise EnBIPError("observation contains NaN or inf in an observed dimension")
            if info:
                raise EnBIPError("innovation covariance is not positive definite")
            prediction = self._ypre.copy()
        else:
            y_obs = np.where(self._mask, yv, 0.0)
            if not np.all(np.isfinite(y_obs)):
                raise EnBIPError("observation contains NaN or inf in an observed dimension")
            ph, phd, prediction = self._step_reference(y_obs, Z)
        self._zi += 1
        self._n_steps += 1
        if self._spread_floor > 0.0:
            self._inflate_phase()
        return Estimate(
            phase=min(max(ph, 0.0), 1.0),
            phase_velocity=phd,
            prediction=prediction,
            done=ph >= self._done_phase,
            step=self._n_steps,
        )

    def _inflate_phase(self) -> None:
        """Spread the members' phases about their mean to at least the floor's std.

        An ensemble Kalman filter corrects the phase through the ensemble's own spread: once
        every member sits at the same phase (a pause in the demos, where the observations say
        nothing about φ, is enough), the gain on φ is zero and later observations, however far
        off, cannot move it. Multiplicative inflation is the usual EnKF remedy; it leaves the
        mean, and so this step's estimate and prediction, unchanged.
        """
        phi = self._XT[:, 0]
        mean = float(phi.mean())
        std = float(phi.std())
        if std >= self._spread_floor:
            return
        if std > 1e-12:
            phi -= mean
            phi *= self._spread_floor / std
            phi += mean
        else:  # all equal: spread evenly (deterministic) about the mean
            phi += self._spread_floor * np.linspace(-1.0, 1.0, self.N) * math.sqrt(3.0)
        np.abs(phi, out=phi)

    def _step_reference(self, y: FloatArray, Z: FloatArray) -> tuple[float, float, FloatArray]:
        """Eqs. (4)–(13) transcribed with an explicit Kalman gain (for tests)."""
        N, D, B = self.N, self.D, self.B
        X = self._XT.T  # (L, N) view; columns are members
        # Eq. (4), φ̇ first pulled back toward its initial value (0: the paper's)
        if self._reversion != 0.0:
            X[1] += self._reversion * (self._v0 - X[1])
        X[0] += X[1]
        X[:2] += (Z[:, :2] @ self._LqT).T
        X[0] = np.abs(X[0])
        # Eq. (7)
        Phi = self._basis(np.minimum(X[0], 1.0))  # (N, B)
        HX = np.einsum("nbd,nb->dn", X[2:].T.reshape(N, B, D), Phi)  # (D, N)
        # Eqs. (9)–(11)
        A = X - X.mean(axis=1, keepdims=True)
        HA = HX - HX.mean(axis=1, keepdims=True)
        S = HA @ HA.T / (N - 1) + np.diag(self._R)
        # Eq. (8): K = A (HA)ᵀ S⁻¹ / (N-1)
        K = np.linalg.solve(S, (A @ HA.T / (N - 1)).T).T
        if self._deterministic:
            # DEnKF: the mean gets the full update, the anomalies half of it (no Eq. 6 noise)
            innovation = (y[:, None] - HX.mean(axis=1, keepdims=True)) - 0.5 * HA
        else:
            # Eq. (6)
            Y_tilde = y[:, None] + self._sqrtR[:, None] * Z[:, 2:].T
            innovation = Y_tilde - HX
        # Eq. (5), the weights' part scaled by the weight gain (1: the paper's)
        dX = K @ innovation
        dX[2:] *= self._weight_gain
        X += dX
        X[0] = np.abs(X[0])
        # Eqs. (12)–(13)
        xbar = X.mean(axis=1)
        w_bar = xbar[2:].reshape(B, D).T
        ahead = xbar[1] if math.isnan(self._lookahead) else self._lookahead
        y_pre = reconstruct(w_bar, self._basis, [min(max(xbar[0] + ahead, 0.0), 1.0)])[0]
        return float(xbar[0]), float(xbar[1]), y_pre


def _prior_members(demo_rows: FloatArray, n: int, gen: np.random.Generator) -> FloatArray:
    """``n`` extra members ``[φ̇, w]`` drawn from the demos' prior, one value at a time.

    Each entry is drawn from a normal with the demos' mean and variance of that entry
    (independently: a diagonal prior). An ensemble of a few demos spans only their few
    directions, and the Kalman update of Eq. (5) can only move the state within them, so a new
    scan that differs from every demo in a direction they share is explained by a wrong phase
    (leave-one-out on 8 demos, phase MAE 0.053 -> 0.033, one-step prediction error
    1.2 -> 0.36). Phase velocities are kept above a tenth of the slowest demo's.
    """
    mean = demo_rows.mean(axis=0)
    std = demo_rows.std(axis=0, ddof=1) if demo_rows.shape[0] > 1 else np.zeros_like(mean)
    extra = mean + std * gen.standard_normal((n, demo_rows.shape[1]))
    np.maximum(extra[:, 0], 0.1 * float(demo_rows[:, 0].min()), out=extra[:, 0])
    return extra
