"""Stage S2, imitation by enBIP (Sec. 2.2.3–2.3, Algorithm 1 lines 20–32).

Every tick: the system state ``y = [ξ, p, ζ]`` (Sec. 2.2.1) is assembled from the live mask and
the probe pose expressed in frame W (Eq. 18), ``ζ = Log_{q_r}(q)`` (Eq. 2); one enBIP step
(propagate, update, predict, Eqs. 4–13) gives ``y_pre``; its pose part is mapped back to a
quaternion with ``q = Exp(ζ_pre) * q_r`` (Eq. 14) and to the base frame (inverse of Eq. 18). The
rig's admittance controller then corrects the target along the probe z axis (Eqs. 19–20).

Observation strategies (Sec. 3.3.2) only change which dimensions are observed; the matrices keep
their sizes (unobserved dimensions get a huge observation noise inside :mod:`learner.enbip`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from learner.enbip import EnBIP, EnBIPRun, Estimate
from learner.errors import LearnerError
from learner.frames import invert_pose
from learner.manifold import matrix_from_quat
from learner.system_state import live_system_state, observation_mask, probe_target

FloatArray = NDArray[np.float64]

STATE_DIM = 12  # [ξ (6), p (3), ζ (3)]
Body = Literal["probe", "flange"]


class ScanModelError(LearnerError, ValueError):
    """An enBIP model without the scan metadata (q_r, ξ_r) the policy needs."""


class Strategy(StrEnum):
    """Observation strategies of Sec. 3.3.2."""

    A = "A"  # everything: image state and probe pose
    B = "B"  # probe pose only
    C = "C"  # image state only
    D = "D"  # the first three image components (area, centroid)


def observed_mask(strategy: Strategy | str) -> NDArray[np.bool_]:
    """(12,) bool mask of the observed dimensions of ``y = [ξ, p, ζ]`` for a strategy."""
    return observation_mask(Strategy(str(strategy).upper()).value)  # type: ignore[arg-type]


@dataclass(frozen=True)
class ScanModel:
    """A trained enBIP model with what the scan needs to use it.

    Attributes:
        enbip: the fitted model (D = 12).
        q_r: (4,) wxyz reference orientation in W (Riemannian mean of the demos' initial
            orientations, Eqs. 16–17).
        xi_r: (6,) mean initial image state of the demos (Sec. 2.1).
        body: which pose the state's p and ζ describe: the probe face centre or the flange.
        mean_length: mean demo length in ticks.
    """

    enbip: EnBIP
    q_r: FloatArray
    xi_r: FloatArray
    body: Body = "flange"
    mean_length: float = 300.0

    @classmethod
    def from_enbip(cls, model: EnBIP) -> ScanModel:
        """Read q_r, ξ_r and the body from the model's metadata (written by training)."""
        meta: dict[str, Any] = model.metadata
        try:
            q_r = np.asarray(meta["q_r_wxyz"], dtype=float).reshape(4)
            xi_r = np.asarray(meta["xi_r"], dtype=float).reshape(6)
        except (KeyError, ValueError, TypeError) as exc:
            raise ScanModelError(
                f"the enBIP model has no scan metadata ({exc}); train it with "
                "`liverscan train enbip`"
            ) from None
        if model.n_dims != STATE_DIM:
            raise ScanModelError(f"the enBIP model has D = {model.n_dims}, the scan needs 12")
        body = meta.get("body", "flange")
        if body not in ("probe", "flange"):
            raise ScanModelError(f"unknown body {body!r} in the model metadata")
        model.representation_error()  # computed once, here rather than at S2's first tick
        return cls(
            enbip=model,
            q_r=q_r / np.linalg.norm(q_r),
            xi_r=xi_r,
            body=body,
            mean_length=float(np.mean(model.lengths)),
        )

    @property
    def R_W_body(self) -> FloatArray:
        """(3, 3) the reference orientation q_r as a matrix."""
        return np.asarray(matrix_from_quat(self.q_r), dtype=float)


class Imitation:
    """The S2 loop for one scan: one enBIP step per tick, prediction → probe target.

    Args:
        model: the trained scan model.
        strategy: observation strategy A–D.
        T_base_W: (4, 4) frame W estimated in S1.
        T_body_probe: (4, 4) constant probe pose relative to the tracked body (identity when the
            model's body is the probe).
        rng: the random generator for the ensemble (initial phases, perturbations).
        enbip_options: extra keyword options for :meth:`EnBIP.start`.
        lookahead: Δφ of Eq. (13) in demo steps (the paper's "phase advance step" that sets the
            scan speed): the target is the prediction at ``φ̄ + lookahead / T̄``.
        min_progress: the commanded phase never goes back and advances by at least this many
            demo steps per tick (0 disables the guard). Closing the loop on the robot's own pose
            can otherwise stall the phase where the demos move slowly: the robot waits for the
            phase, the phase waits for the robot.
    """

    def __init__(
        self,
        model: ScanModel,
        *,
        strategy: Strategy | str,
        T_base_W: np.ndarray,
        T_body_probe: np.ndarray,
        rng: np.random.Generator,
        enbip_options: dict[str, Any] | None = None,
        lookahead: float = 1.0,
        min_progress: float = 0.5,
    ) -> None:
        self.model = model
        self.strategy = Strategy(str(strategy).upper())
        self.T_base_W = np.asarray(T_base_W, dtype=float)
        self.T_body_probe = np.asarray(T_body_probe, dtype=float)
        self.T_probe_body = invert_pose(self.T_body_probe)
        self.observed = observed_mask(self.strategy)
        self.run: EnBIPRun = model.enbip.start(
            observed=self.observed, rng=rng, **(enbip_options or {})
        )
        self.step_s: list[float] = []
        self.last: Estimate | None = None
        self.lookahead = float(lookahead) / model.mean_length
        self.min_progress = float(min_progress) / model.mean_length
        self.commanded_phase = -np.inf

    def state(self, xi: np.ndarray, T_base_probe: np.ndarray) -> FloatArray:
        """The live system state y (12,) from the image state and the probe pose."""
        return live_system_state(xi, T_base_probe, self.T_probe_body, self.T_base_W, self.model.q_r)

    def step(self, xi: np.ndarray, T_base_probe: np.ndarray) -> tuple[Estimate, FloatArray]:
        """One enBIP step (Eqs. 4–13) and the probe target it predicts (Eqs. 14, 18).

        Returns:
            The estimate and the target ``T_base_probe`` (4, 4).
        """
        y = self.state(xi, T_base_probe)
        y[~self.observed] = 0.0
        t0 = time.perf_counter()
        est = self.run.step(y)
        self.step_s.append(time.perf_counter() - t0)
        self.last = est
        phase = max(est.phase + self.lookahead, self.commanded_phase + self.min_progress)
        if not self.min_progress > 0:
            phase = est.phase + self.lookahead
        self.commanded_phase = min(phase, 1.0)
        y_cmd = self.run.predict(self.commanded_phase)
        return est, probe_target(y_cmd, self.T_base_W, self.model.q_r, self.T_body_probe)
