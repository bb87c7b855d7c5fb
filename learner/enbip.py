"""Ensemble Bayesian interaction primitives (Sec. 2.2.2–2.2.4, Eqs. 3–13).

Usage (the fixed public API)::

    model = EnBIP.fit(demos, n_basis=15)          # demos: sequence of (T_i, D) arrays
    run = model.start(observed=mask, rng=np.random.default_rng(0))
    est = run.step(y)                             # propagate (4) + update (5–11) + predict (12–13)
    est.phase, est.phase_velocity, est.prediction
    model.save(path); EnBIP.load(path)

The latent state of one ensemble member is ``x = [φ, φ̇, w]`` with ``w`` the ``B·D`` basis weights
(dimension-major: ``w[d·B + b]``); member i starts from demo i. Partial observation (strategies
A–D) keeps every matrix at full size and gives the unobserved dimensions a huge observation
variance (Sec. 2.2.3), so their values are ignored (they may be NaN).

Two implementations of one step share the same random draws:

* ``"fast"`` (default) is one compiled call (:mod:`learner.enbip_kernel`) that works in the
  observation space and never forms the ``(2+BD) × D`` gain K. With ``HA`` the centred predicted
  observations ``(N, D)`` and ``S' = HAᵀHA + (N-1) R``, the update of Eq. (5) is
  ``Xᵀ += (Ỹ - HX) S'⁻¹ (HAᵀ Xᵀ)`` (the ``1/(N-1)`` factors of Eqs. 8 and 10 cancel;
  ``HAᵀ A = HAᵀ X`` because ``HA`` is centred): a D×D Cholesky solve with N right-hand sides and
  two BLAS products, in preallocated buffers; the Gaussian basis costs one exponential per
  member instead of B.
* ``"reference"`` is a plain vectorised transcription of Eqs. (4)–(13) with an explicit K, kept
  to test the fast step against.

Guards against known traps of public implementations: the observation perturbation of Eq. (6)
uses the standard deviation ``sqrt(R)``; the phase is reflected at 0 and the basis is evaluated
at ``min(φ, 1)`` instead of clipping the state (clipping piles members onto the bound and freezes
the ensemble); no latent covariance is formed per step (:meth:`EnBIPRun.covariance` on request);
no caches (the random normals are drawn NOISE_BLOCK steps at a time into one fixed buffer);
results do not depend on the BLAS thread count beyond rounding.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.basis import BasisFit, GaussianBasis, fit_demos
from learner.enbip_run import (
    NOISE_BLOCK,
    EnBIPError,
    EnBIPRun,
    Estimate,
    StepMethod,
    UpdateName,
)
from learner.errors import LearnerError

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "NOISE_BLOCK",
    "EnBIP",
    "EnBIPError",
    "EnBIPRun",
    "Estimate",
    "FilterName",
    "ModelFileError",
    "StepMethod",
]

FloatArray = NDArray[np.float64]

#: ``"paper"``: the paper's constants (process noise q = 1e-8, perturbed observations, R_obs as
#: fitted); ``"robust"``: the deterministic update, no velocity random walk and R_obs × 3 (see
#: NOTATION.md, "Phase estimation beyond the paper").
FilterName = Literal["paper", "robust"]

#: q of the paper's filter (Eq. 4).
PAPER_PROCESS_NOISE = 1e-8
#: ρ of :meth:`EnBIP.velocity_process_noise`, the robust filter's q: over one mean demo length
#: the phase velocity's random walk has the variance ρ·Var(φ̇_i) of the demos' own speeds.
#: Synthetic phase MAE (deterministic update, R_obs × 3, 10 problems): ρ = 0 → 0.018,
#: 0.1 → 0.020; the paper's fixed q = 1e-8 is ρ ≈ 27. With the stochastic update (3 problems):
#: 0 → 0.018, 0.1 → 0.019, 1 → 0.022.
ROBUST_VELOCITY_WANDER = 0.0
#: The robust filter's default R_obs multiplier (``noise_scale``): the residuals of a smooth fit
#: to each demo are the sensor noise alone, not how a new demo differs from the ensemble, and
#: 300 sequential updates with errors that are correlated in time make the filter overconfident.
#: Synthetic phase MAE (3 problems, deterministic update, q = 0): × 1 → 0.0155, × 2 → 0.0145,
#: × 3 → 0.0144, × 5 → 0.0142, × 10 → 0.0145, × 30 → 0.0161. The scan sets its own (300).
ROBUST_NOISE_SCALE = 3.0
#: X₀'s phase distribution N(μ, σ²) of the paper's filter (Sec. 2.2.3).
PAPER_PHASE_MEAN = 0.01
PAPER_PHASE_VAR = 1e-4
#: The robust filter's: every demo's (and a scan's S2's) first tick is phase 0, and a start
#: offset is carried by the members' speeds while the probe is still: μ = 0.01 kept the phase
#: about 0.012 ahead over the first third. Leave-one-out (50 demos, A–C, R × 300) 0.0266 →
#: 0.0256; synthetic 0.0144 → 0.0139, unobserved prediction 0.111 → 0.098 (NOTATION.md).
ROBUST_PHASE_MEAN = 0.0
ROBUST_PHASE_VAR = 1e-5
#: c of the robust filter's observation variance ``noise_scale·(R_obs + c·R_rep)``, R_rep the
#: model's :meth:`EnBIP.representation_error` (NOTATION.md, "The representation error").
ROBUST_REPRESENTATION_NOISE = 0.03
#: :meth:`EnBIP.representation_error` leaves out at most this many demos (its cost grows as
#: N³: 0.1 s for 50 demos, 5 s for 200 if every one is left out).
REPRESENTATION_LEAVE_OUTS = 64

#: ``min_members`` that fills a few-demo ensemble to the paper's N = 50 with members drawn from the
#: demos' diagonal prior (see ``EnBIPRun``). Not a default: it helps the phase estimate in open
#: loop (leave-one-out on 8 demos 0.050 -> 0.037) but in the closed-loop scan its phase ran ahead
#: and scans stopped 4.7 mm short of the plane (8-demo model, 1 of 2 seeds; 30-demo model, 1 of 2).
PRIOR_MEMBERS = 50

FORMAT_NAME = "liverscan-enbip"
FORMAT_VERSION = 1


def leave_out_residuals(weights: FloatArray, left_out: Sequence[int]) -> FloatArray:
    """``(J, D, B)``: each left-out demo's weights minus their projection onto the others' span.

    Args:
        weights: ``(N, D, B)`` the demos' basis weights.
        left_out: the J demos to leave out, one at a time.

    The span is the others' mean plus combinations of their deviations from it (least squares,
    minimum norm), i.e. what an ensemble of the other demos can reach.
    """
    N, D, B = weights.shape
    flat = weights.reshape(N, D * B)
    out = np.empty((len(left_out), D, B))
    for k, j in enumerate(left_out):
        others = np.delete(flat, j, axis=0)
        mean = others.mean(axis=0)
        A = others - mean  # (N-1, D·B)
        x = flat[j] - mean
        coef, *_ = np.linalg.lstsq(A.T, x, rcond=None)
        out[k] = (x - A.T @ coef).reshape(D, B)
    return out


class ModelFileError(LearnerError, ValueError):
    """A file that is not an enBIP model, or one written by an incompatible version."""


class EnBIP:
    """An enBIP model: the basis model and the initial latent ensemble X₀ of Sec. 2.2.2.

    Build it with :meth:`fit` or :meth:`load`; start an inference run with :meth:`start`.
    """

    def __init__(
        self,
        basis: GaussianBasis,
        fit: BasisFit,
        *,
        ridge: float,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self._basis = basis
        self._fit = fit
        self._ridge = float(ridge)
        self._metadata: dict[str, Any] = dict(metadata or {})
        self._representation: FloatArray | None = None

    @classmethod
    def fit(
        cls,
        demos: Sequence[ArrayLike],
        n_basis: int = 15,
        *,
        basis_width: float | None = None,
        ridge: float = 1e-6,
        min_noise_var: float = 1e-10,
        metadata: Mapping[str, Any] | None = None,
    ) -> EnBIP:
        """Fit the basis model to N demos (Sec. 2.2.2).

        Args:
            demos: N >= 2 arrays ``(T_i, D)`` of system states, T_i >= n_basis.
            n_basis: B, Gaussian basis functions per dimension (paper: 15).
            basis_width: σ of each Gaussian in phase units (default: the centre spacing).
            ridge: relative ridge regularisation of the weight fit.
            min_noise_var: floor on the R_obs variances.
            metadata: JSON-serialisable extras saved with the model (e.g. q_r, ξ_r, names).
        """
        basis = GaussianBasis(n_basis=n_basis, width=basis_width)
        fit = fit_demos(demos, basis, ridge=ridge, min_noise_var=min_noise_var)
        if metadata is not None:
            try:
                json.dumps(dict(metadata))
            except TypeError as exc:
                raise EnBIPError(f"metadata must be JSON-serialisable: {exc}") from exc
        return cls(basis, fit, ridge=ridge, metadata=metadata)

    # -- properties -------------------------------------------------------------------------

    @property
    def basis(self) -> GaussianBasis:
        """The Gaussian basis model."""
        return self._basis

    @property
    def n_dims(self) -> int:
        """D, the dimension of the system state."""
        return int(self._fit.weights.shape[1])

    @property
    def n_basis(self) -> int:
        """B, basis functions per dimension."""
        return int(self._basis.n_basis)

    @property
    def n_demos(self) -> int:
        """N, the number of demos (the full ensemble size)."""
        return int(self._fit.weights.shape[0])

    @property
    def state_dim(self) -> int:
        """Latent dimension ``2 + B·D`` (182 for the paper's sizes)."""
        return 2 + self.n_basis * self.n_dims

    @property
    def weights(self) -> FloatArray:
        """``(N, D, B)`` basis weights of the demos (a copy)."""
        return self._fit.weights.copy()

    @property
    def phase_velocities(self) -> FloatArray:
        """``(N,)`` φ̇ = 1/T_i of the demos (a copy)."""
        return self._fit.phase_velocities.copy()

    @property
    def R_obs(self) -> FloatArray:
        """``(D,)`` diagonal of the observation-noise covariance R_obs (a copy)."""
        return self._fit.R_obs.copy()

    @property
    def lengths(self) -> NDArray[np.int64]:
        """``(N,)`` demo lengths in steps (a copy)."""
        return self._fit.lengths.copy()

    @property
    def metadata(self) -> dict[str, Any]:
        """The JSON metadata given to :meth:`fit` (a copy)."""
        return json.loads(json.dumps(self._metadata))

    def velocity_process_noise(self, wander: float = ROBUST_VELOCITY_WANDER) -> float:
        """q of Eq. (4) from the demos' duration spread: ``q = ρ · Var(φ̇_i) / T̄``.

        With ``Q = q [[1/3, 1/2], [1/2, 1]]`` per step, φ̇ random-walks with variance ``q`` per
        step, so over one mean demo length T̄ by ``ρ · Var(φ̇_i)``: the speed may drift within a
        run by a fraction ρ of how much the demos' speeds differ. The paper's constant 1e-8 lets
        it drift by about 27 times that on the synthetic problem (a third of the speed itself
        over one demo), so the phase follows every local deviation of the observations.
        """
        return (
            float(wander)
            * float(np.var(self._fit.phase_velocities))
            / float(np.mean(self._fit.lengths))
        )

    def representation_error(self) -> FloatArray:
        """``(D,)`` how far a new demo lies outside what the ensemble can express.

        The update moves the ensemble only within its own span: the mean weights plus
        combinations of the members' deviations from them (N − 1 directions of the B·D weights).
        A demo not among the members differs from the best such combination, and that
        difference is observation error the fit's residuals R_obs do not contain. Estimated by
        leaving each demo out in turn: project its weights onto the others' span (least squares),
        and average the remaining difference's square in each dimension over the demo's phase.
        It is large for few demos (8 demos: about 70 × R_obs on the default library) and small
        for many (50: about 8 ×). Computed once per model (0.1 s for 50 demos; beyond
        ``REPRESENTATION_LEAVE_OUTS`` demos, averaged over that many left out, evenly spaced),
        so a scan asks for it before its loop starts (`learner.scan.s2.ScanModel.from_enbip`).
        """
        if self._representation is None:
            N = self.n_demos
            left_out = np.unique(np.linspace(0, N - 1, min(N, REPRESENTATION_LEAVE_OUTS)).round())
            r = leave_out_residuals(self._fit.weights, left_out.astype(int).tolist())  # (J, D, B)
            Psi = self._basis(np.linspace(0.0, 1.0, 101))  # (G, B)
            traj = np.einsum("gb,jdb->jgd", Psi, r)
            self._representation = np.mean(traj**2, axis=(0, 1))
        return self._representation.copy()

    def distribution(self, phase: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Mean and standard deviation over the demos' fitted trajectories, each ``(T, D)``.

        Used for the paper's Fig. 7 (demo mean ± 3σ per dimension).
        """
        ph = np.clip(np.asarray(phase, dtype=float).reshape(-1), 0.0, 1.0)
        traj = np.einsum("tb,ndb->ntd", self._basis(ph), self._fit.weights)
        return traj.mean(axis=0), traj.std(axis=0, ddof=1)

    # -- inference --------------------------------------------------------------------------

    def start(
        self,
        observed: ArrayLike | None = None,
        rng: np.random.Generator | int | None = None,
        *,
        phase_mean: float | None = None,
        phase_var: float | None = None,
        process_noise: float | None = None,
        noise_scale: float | None = None,
        unobserved_noise: float = 1e8,
        phase_lookahead: float | None = None,
        ensemble_size: int | None = None,
        done_phase: float = 0.98,
        phase_spread_floor: float = 0.0,
        method: StepMethod = "fast",
        filter: FilterName = "robust",
        min_members: int = 0,
        weight_gain: float = 1.0,
        update: UpdateName | None = None,
        velocity_reversion: float = 0.0,
        representation_noise: float | None = None,
    ) -> EnBIPRun:
        """Start an inference run (Sec. 2.2.3): one ensemble member per demo.

        Args:
            observed: ``(D,)`` bool mask of the observed dimensions (default: all).
            rng: random generator or seed for the initial phases and all noise.
            phase_mean: mean of the initial phase distribution N(μ, σ²), reflected at 0; None
                takes the filter's: 0.01 (``"paper"``) or ``ROBUST_PHASE_MEAN`` = 0
                (``"robust"``: every demo's phase starts at 0).
            phase_var: its variance; None takes the filter's: 1e-4 (``"paper"``) or
                ``ROBUST_PHASE_VAR`` = 1e-5 (``"robust"``).
            process_noise: q of the constant-velocity process noise
                ``Q = q [[1/3, 1/2], [1/2, 1]]`` on (φ, φ̇), Eq. (4) with Δt = 1 step; None
                takes the filter's: 1e-8 (``"paper"``) or :meth:`velocity_process_noise`
                (``"robust"``).
            noise_scale: multiplies R_obs (the fit residual variances) plus the
                ``representation_noise`` term; None takes the filter's: 1 (``"paper"``) or
                ``ROBUST_NOISE_SCALE`` (``"robust"``).
            unobserved_noise: an unobserved dimension gets the observation variance
                ``unobserved_noise · (R_d + E[y_d²])``.
            phase_lookahead: Δφ of Eq. (13); None uses the ensemble-mean φ̇ of each step.
            ensemble_size: use a random subset of this many demos (default: all N).
            done_phase: the run is done once φ̄ reaches this (paper: 0.98).
            phase_spread_floor: after each update the members' phases are spread out about
                their mean to at least this standard deviation (ensemble inflation); 0, the
                paper's filter, lets the spread collapse, after which the update can no longer
                move the phase (see :class:`EnBIPRun`).
            method: ``"fast"`` or ``"reference"`` step implementation (same results).
            filter: ``"paper"`` (the paper's constants, for ablations) or ``"robust"``
                (default; see NOTATION.md, "Phase estimation beyond the paper").
            update: ``"stochastic"``, the perturbed observations of Eq. (6), or
                ``"deterministic"``, the deterministic EnKF (DEnKF, Sakov & Oke 2008: the
                mean gets the full Kalman update, the anomalies half of it, no sampling noise);
                None takes the filter's: stochastic (``"paper"``) or deterministic
                (``"robust"``).
            weight_gain: scales the weights' part of the update of Eq. (5), φ and φ̇ get all
                of theirs (1: the paper's update). Below 1 the update explains an observation
                more by moving φ than by bending every member's weights to it; the closed-loop
                scan uses 0.3 (`learner.scan.ScanConfig.weight_gain`).
            min_members: run at least this many members, the ones beyond the (chosen) demos
                drawn from the demos' diagonal prior (0: one member per demo, the paper's;
                ``PRIOR_MEMBERS`` fills a few-demo ensemble to 50, see NOTATION.md).
            velocity_reversion: each step first moves every member's φ̇ this fraction of the
                way back to its own demo's 1/T_i (a mean-reverting velocity in Eq. (4); 0, the
                paper's and the default, keeps it constant). An ablation only: it helps
                leave-one-out on the recorded demos and hurts the synthetic problem
                (NOTATION.md, "A mean-reverting phase velocity").
            representation_noise: c, adds ``c ·`` :meth:`representation_error` to R_obs before
                ``noise_scale`` multiplies it; None takes the filter's: 0 (``"paper"``) or
                ``ROBUST_REPRESENTATION_NOISE`` = 0.03 (``"robust"``).
        """
        if filter not in ("paper", "robust"):
            raise EnBIPError(f"filter must be 'paper' or 'robust', got {filter!r}")
        paper = filter == "paper"
        if process_noise is None:
            process_noise = PAPER_PROCESS_NOISE if paper else self.velocity_process_noise()
        if noise_scale is None:
            noise_scale = 1.0 if paper else ROBUST_NOISE_SCALE
        if phase_mean is None:
            phase_mean = PAPER_PHASE_MEAN if paper else ROBUST_PHASE_MEAN
        if phase_var is None:
            phase_var = PAPER_PHASE_VAR if paper else ROBUST_PHASE_VAR
        if representation_noise is None:
            representation_noise = 0.0 if paper else ROBUST_REPRESENTATION_NOISE
        if update is None:
            update = "stochastic" if paper else "deterministic"
        return EnBIPRun(
            self,
            observed=observed,
            rng=rng,
            phase_mean=phase_mean,
            phase_var=phase_var,
            process_noise=process_noise,
            noise_scale=noise_scale,
            unobserved_noise=unobserved_noise,
            phase_lookahead=phase_lookahead,
            ensemble_size=ensemble_size,
            done_phase=done_phase,
            phase_spread_floor=phase_spread_floor,
            method=method,
            min_members=min_members,
            weight_gain=weight_gain,
            update=update,
            velocity_reversion=velocity_reversion,
            representation_noise=representation_noise,
        )

    # -- persistence ------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the model as an ``.npz`` archive with a JSON header (no pickle)."""
        header = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "n_basis": self.n_basis,
            "basis_width": self._basis.width,
            "ridge": self._ridge,
            "metadata": self._metadata,
        }
        with open(Path(path), "wb") as fh:
            np.savez(
                fh,
                header=np.array(json.dumps(header)),
                weights=self._fit.weights,
                phase_velocities=self._fit.phase_velocities,
                R_obs=self._fit.R_obs,
                lengths=self._fit.lengths,
                second_moment=self._fit.second_moment,
            )

    @classmethod
    def load(cls, path: str | Path) -> EnBIP:
        """Read a model written by :meth:`save`; raises :class:`ModelFileError` otherwise."""
        p = Path(path)
        try:
            data = np.load(p, allow_pickle=False)
        except FileNotFoundError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise ModelFileError(f"{p}: not an enBIP model file ({exc})") from exc
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ModelFileError(f"{p}: not an enBIP model file (a single .npy array)")
        with data:
            arrays = {k: data[k] for k in data.files}
        try:
            header = json.loads(str(arrays["header"]))
        except (KeyError, ValueError) as exc:
            raise ModelFileError(f"{p}: not an enBIP model file (no JSON header)") from exc
        if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
            raise ModelFileError(f"{p}: not an enBIP model file (format is not {FORMAT_NAME!r})")
        if header.get("version") != FORMAT_VERSION:
            raise ModelFileError(
                f"{p}: enBIP model format version {header.get('version')!r} is incompatible with "
                f"this version ({FORMAT_VERSION}); retrain the model from its sessions"
            )
        try:
            basis = GaussianBasis(n_basis=int(header["n_basis"]), width=header["basis_width"])
            fit = BasisFit(
                weights=np.asarray(arrays["weights"], dtype=float),
                phase_velocities=np.asarray(arrays["phase_velocities"], dtype=float),
                R_obs=np.asarray(arrays["R_obs"], dtype=float),
                lengths=np.asarray(arrays["lengths"], dtype=np.int64),
                second_moment=np.asarray(arrays["second_moment"], dtype=float),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{p}: enBIP model file is incomplete ({exc})") from exc
        N, D, B = fit.weights.shape if fit.weights.ndim == 3 else (0, 0, 0)
        if (
            B != basis.n_basis
            or N < 2
            or fit.phase_velocities.shape != (N,)
            or fit.lengths.shape != (N,)
            or fit.R_obs.shape != (D,)
            or fit.second_moment.shape != (D,)
        ):
            raise ModelFileError(f"{p}: enBIP model file has inconsistent array shapes")
        return cls(basis, fit, ridge=float(header["ridge"]), metadata=header.get("metadata"))
