"""A baseline's S2: the time-indexed phase and the planned pose, as enBIP's `Imitation` does it.

The phase advances at the demos' mean speed, ``φ_n = n / T̄`` after n steps, whatever the probe
does (the baselines do not observe the scan). Each tick the target is the plan at
``φ_n + Δφ``, the same look-ahead ``Δφ = lookahead / T̄`` (`ScanConfig.lookahead_steps`) as
enBIP's Eq. (13), mapped to the base frame exactly as enBIP's prediction is (Eqs. 14, 18): the
same frame W from S1, the same q_r, the same flange → probe offset. The plan is made once, at the
first S2 tick, from the pose the probe has there. Done when φ ≥ `DONE_PHASE` (0.98, enBIP's).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from learner.baselines.data import FloatArray
from learner.baselines.plan import PosePlan, PosePrimitive
from learner.enbip import Estimate
from learner.frames import invert_pose
from learner.scan.imitation import ImitationFactory
from learner.scan.s2 import ScanModel, Strategy
from learner.system_state import live_system_state, probe_target

DONE_PHASE = 0.98


class TimeIndexedRun:
    """The phase clock of one S2 run and the plan it follows."""

    def __init__(self, mean_length: float) -> None:
        self.mean_length = float(mean_length)
        self.plan: PosePlan | None = None
        self._n = 0

    @property
    def phase(self) -> float:
        """``n / T̄``, clipped to [0, 1]."""
        return min(self._n / self.mean_length, 1.0)

    @property
    def phase_velocity(self) -> float:
        """``1 / T̄`` per step."""
        return 1.0 / self.mean_length

    @property
    def n_steps(self) -> int:
        return self._n

    @property
    def done(self) -> bool:
        return self.phase >= DONE_PHASE

    def advance(self) -> None:
        self._n += 1

    def predict(self, phase: ArrayLike) -> FloatArray:
        """The planned state ``[ξ̄, p, ζ]`` at phases ``(...)`` -> ``(..., 12)``."""
        if self.plan is None:
            raise RuntimeError("no plan before the first S2 step")
        return self.plan.state(phase)


class BaselineImitation:
    """One scan's S2 by a fitted baseline (satisfies `learner.scan.imitation.S2Imitation`).

    Args:
        model: the scan model (q_r, ξ_r and T̄ shared with enBIP).
        primitive: the fitted baseline.
        strategy: kept for the report; the baselines observe only the start pose.
        T_base_W: (4, 4) frame W estimated in S1.
        T_body_probe: (4, 4) probe pose relative to the tracked body.
        lookahead: Δφ in demo steps (as enBIP's).
    """

    def __init__(
        self,
        model: ScanModel,
        primitive: PosePrimitive,
        *,
        strategy: Strategy | str,
        T_base_W: np.ndarray,
        T_body_probe: np.ndarray,
        lookahead: float = 3.0,
    ) -> None:
        self.model = model
        self.primitive = primitive
        self.strategy = Strategy(str(strategy).upper())
        self.T_base_W = np.asarray(T_base_W, dtype=float)
        self.T_body_probe = np.asarray(T_body_probe, dtype=float)
        self.T_probe_body = invert_pose(self.T_body_probe)
        self.run = TimeIndexedRun(primitive.mean_length)
        self.lookahead = float(lookahead) / primitive.mean_length
        self.commanded_phase = -np.inf
        self.step_s: list[float] = []
        self.last: Estimate | None = None

    @property
    def method(self) -> str:
        return self.primitive.method

    def state(self, xi: np.ndarray, T_base_probe: np.ndarray) -> FloatArray:
        """The live system state y (12,) from the image state and the probe pose."""
        return live_system_state(xi, T_base_probe, self.T_probe_body, self.T_base_W, self.model.q_r)

    def step(self, xi: np.ndarray, T_base_probe: np.ndarray) -> tuple[Estimate, FloatArray]:
        """Advance the phase one step and return the target at ``φ + Δφ``."""
        t0 = time.perf_counter()
        if self.run.plan is None:
            self.run.plan = self.primitive.plan(self.state(xi, T_base_probe)[6:12])
        self.run.advance()
        phase = self.run.phase
        self.commanded_phase = min(phase + self.lookahead, 1.0)
        y_cmd = self.run.predict(self.commanded_phase)
        target = probe_target(y_cmd, self.T_base_W, self.model.q_r, self.T_body_probe)
        self.step_s.append(time.perf_counter() - t0)
        est = Estimate(
            phase=phase,
            phase_velocity=self.run.phase_velocity,
            prediction=y_cmd,
            done=self.run.done,
            step=self.run.n_steps,
        )
        self.last = est
        return est, target


def imitation_factory(primitive: PosePrimitive) -> ImitationFactory:
    """The `ScanPolicy(imitation_factory=...)` that runs `primitive` in S2."""

    def make(
        model: Any,
        *,
        strategy: str,
        T_base_W: np.ndarray,
        T_body_probe: np.ndarray,
        rng: np.random.Generator,
        lookahead: float,
        min_progress: float,
    ) -> BaselineImitation:
        return BaselineImitation(
            model,
            primitive,
            strategy=strategy,
            T_base_W=T_base_W,
            T_body_probe=T_body_probe,
            lookahead=lookahead,
        )

    factory: Callable[..., BaselineImitation] = make
    return factory
