"""Stages, outcomes and per-tick reports of the autonomous scan (Algorithm 1).

Every way a scan can end is an :class:`Outcome`, never an exception: a protective stop, a marker
that cannot be found or an unreachable target all end with the probe retracted and a reported
outcome, so that nothing leaves the arm pressing on the patient.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class Stage(StrEnum):
    """Where the scan state machine is (DESIGN.md §4, Algorithm 1)."""

    CLEAR = "clear"  # move the arm out of the camera's view of the phantom (optional)
    DETECT = "detect"  # find the markers, build W, plan the S1 path
    MOVE_ABOVE = "move_above"  # free motion to a point above the first waypoint
    APPROACH = "approach"  # descend along the probe axis until contact
    SETTLE = "settle"  # admittance on, wait for the contact force to settle
    S1 = "s1"  # walk the search path, test Eq. (1) at each waypoint
    S2 = "s2"  # enBIP imitation until phi >= 0.98
    RETRACT = "retract"  # admittance off, lift the probe off the skin
    DONE = "done"


class Outcome(StrEnum):
    """How a scan ended. Only :attr:`COMPLETED` can be a success."""

    COMPLETED = "completed"  # phi >= 0.98 reached in S2
    END_REACHED = "end_reached"  # the commanded motion ended and held, but phi < 0.98
    MARKERS_NOT_FOUND = "markers_not_found"
    PATH_OFF_PHANTOM = "path_off_phantom"
    NO_SWITCH = "path_end_without_switch"  # end of the S1 path, Eq. (1) never met
    NO_CONTACT = "no_contact"  # the approach reached its depth limit without touching
    FORCE_LIMIT = "protective_stop_force"  # contact force above the ceiling
    WORKSPACE = "protective_stop_workspace"  # target outside the box around the phantom
    LOST_CONTACT = "lost_contact"  # contact lost in S2 and not re-established
    IK_FAILURE = "ik_failure"  # the rig refused a target (unreachable or malformed)
    TIMEOUT = "timeout"  # a stage ran past its tick budget
    STOPPED = "stopped"  # stopped by the operator
    ERROR = "error"  # an unexpected error inside the policy (probe retracted all the same)


PROTECTIVE_STOPS: frozenset[Outcome] = frozenset(
    {Outcome.FORCE_LIMIT, Outcome.WORKSPACE, Outcome.LOST_CONTACT, Outcome.IK_FAILURE}
)


@dataclass(frozen=True)
class TickReport:
    """What the policy did on one 20 Hz tick (recorded, shown live).

    Attributes:
        tick: policy tick index from 0.
        stage: stage during this tick.
        phase: enBIP phase estimate phi (NaN outside S2).
        phase_velocity: enBIP phase velocity (NaN outside S2).
        xi: (6,) image state the policy acted on (of frame `image_tick`; NaN when not computed).
        xi_error: Eq. (1) error to xi_r (NaN when not computed).
        waypoint: S1 waypoint index (-1 outside S1).
        force_n: filtered contact force along probe z.
        command: (4, 4) probe pose commanded this tick, or None.
        prediction: (D,) enBIP prediction y_pre in S2, or None.
        mask: (256, 256) bool liver mask the policy acted on this tick, or None.
        image_tick: the tick whose ultrasound frame `xi` and `mask` were segmented from (the
            previous one with `ScanConfig.image_latency_ticks` = 1), -1 without them.
        message: a short note (why a stage changed, why the scan stopped).
    """

    tick: int
    stage: Stage
    phase: float = float("nan")
    phase_velocity: float = float("nan")
    xi: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    xi_error: float = float("nan")
    waypoint: int = -1
    force_n: float = 0.0
    command: np.ndarray | None = None
    prediction: np.ndarray | None = None
    mask: np.ndarray | None = None
    image_tick: int = -1
    message: str = ""


@dataclass(frozen=True)
class ScanResult:
    """The end of one scan as the policy saw it (no simulator truth in here).

    Attributes:
        outcome: how the scan ended.
        message: human-readable reason.
        ticks: policy ticks run.
        stage_switch_tick: tick at which S1 handed over to S2 (-1 if never).
        switch_waypoint: S1 waypoint index at the switch (-1 if never).
        inference_steps: enBIP steps run in S2.
        final_phase: last phi (NaN if S2 never ran).
        T_base_probe_final: (4, 4) probe pose at the end of S2 (before retracting), or at the
            stop; None if the arm never moved.
        enbip_step_s: wall time of each enBIP step (for Table 3's per-step time).
        retracted: whether the probe ended off the skin.
        switch_fallback: S1 never met Eq. (1) on its path and S2 started at the path's best
            waypoint (`ScanConfig.e_fallback`).
    """

    outcome: Outcome
    message: str
    ticks: int
    stage_switch_tick: int
    switch_waypoint: int
    inference_steps: int
    final_phase: float
    T_base_probe_final: np.ndarray | None
    enbip_step_s: tuple[float, ...] = ()
    retracted: bool = True
    switch_fallback: bool = False

    @property
    def completed(self) -> bool:
        """phi >= 0.98 reached without a protective stop."""
        return self.outcome is Outcome.COMPLETED
