"""What one autonomous scan is asked to do, and on what: the configuration of `run_scan`, its
hooks, the rig it needs and its errors (`server.pipelines.scan_runner` runs it)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from learner.rig import Rig, RigObservation
from learner.scan import ScanConfig, ScanPolicy, Strategy, TickReport
from server.dataroot import DataRoot
from server.errors import BadArgument, Cancelled, Unavailable

if TYPE_CHECKING:
    from sim.phantom import Phantom

CLEAR_VIEW_M = (0.02, 0.14, 0.06)  # probe parking spot that keeps the arm out of the camera's view
TRUTH_MASKS = "truth"  # the segmentation "model" that is the simulator's ground truth
STRATEGIES = tuple(s.value for s in Strategy)

Segment = Callable[[np.ndarray], np.ndarray]


class ScanSetupError(Unavailable):
    """A model or calibration the scan needs is missing or cannot be loaded."""


class ScanInterrupted(Cancelled):
    """Raised by `ScanHooks.on_tick` (or `on_setup_tick`) to end the scan at once, without
    retracting (the studio's emergency stop); `run_scan` keeps the recording, finished with this
    outcome.

    Args:
        outcome: the reported outcome, e.g. `emergency_stop`.
        message: why, in plain words.
    """

    def __init__(self, outcome: str, message: str) -> None:
        super().__init__(message)
        self.outcome = outcome
        self.message = message


# ---- the rig a simulated scan needs ------------------------------------------------------------


class ScanObservation(RigObservation, Protocol):
    """A rig observation plus the simulator's ground-truth liver mask (`truth_masks` only)."""

    @property
    def liver_mask_truth(self) -> np.ndarray:
        """(256, 256) bool mask of the liver in the current frame."""
        ...


class ScanRig(Rig, Protocol):
    """The `learner.rig.Rig` Protocol plus what only a simulated lab has: the phantom (its
    placement and ground-truth standard plane) and the true camera pose. The policy sees the
    `Rig` part only; the truth goes into the report's figures."""

    @property
    def phantom(self) -> Phantom: ...

    @property
    def T_base_camera_truth(self) -> np.ndarray:
        """(4, 4) the camera's true pose in the base frame."""
        ...

    def observe(self) -> ScanObservation: ...

    def tick(self) -> ScanObservation: ...

    def close(self) -> None: ...


# ---- what one scan is asked to do ----------------------------------------------------------------


# Force controllers a scan can run with (`ScanRunConfig.admittance`).
ADMITTANCE_CHOICES = ("ours", "paper")


@dataclass(frozen=True)
class ScanRunConfig:
    """The options of one scan, validated once on construction.

    Attributes:
        model: enBIP model id, folder or `latest`.
        strategy: observation strategy A–D (Sec. 3.3.2); any case.
        placement: phantom placement `A`, `B` or `x_m,y_m,yaw_deg`.
        breathing_mm: respiratory motion amplitude; `breathing_period_s` its period.
        seed: seeds every noise source: the rig (F/T, camera, speckle, IK), the start pose and
            the enBIP ensemble.
        record: record the scan as a session.
        recalibrate: run the hand-eye calibration even if one is stored.
        seg_model: segmentation model id/folder (None: the one the enBIP model was trained
            with, else the newest; `truth`: the simulator's ground-truth masks, an oracle).
        seg_threads: torch threads of the segmentation network (see
            `scan_runner.load_segmenter`).
        keep_trace: keep per-tick series in the report (for figures).
        admittance: the force controller of a fresh rig: `ours` (S1's point-cloud heights as
            feed-forward, from the S1 -> S2 switch on the skin's slope from recent contact
            heights, integral term, force-rate limit) or `paper`
            (Eqs. 19-20 as printed, for comparison); see `sim.admittance.AdmittanceConfig`.
        policy: scan parameters (default: the paper's, with `strategy`).
        method: the S2 policy: `enbip` (the paper's) or a baseline fitted on the model's demos,
            `promp`, `dmp`, `gmr` or `replay` (`server.pipelines.baselines`).
        e_fallback: S1's way back to its best waypoint when the search path ends without
            meeting Eq. (1) (`learner.scan.ScanConfig.e_fallback`); None keeps the policy's
            (0.08), 0 is the paper's Algorithm 1 (the scan fails there).

    Raises:
        BadArgument: an option out of range, naming it.
    """

    model: str = "latest"
    strategy: str = "A"
    placement: str = "A"
    breathing_mm: float = 0.0
    breathing_period_s: float = 4.0
    seed: int = 0
    record: bool = True
    recalibrate: bool = False
    seg_model: str | None = None
    seg_threads: int = 1
    keep_trace: bool = False
    admittance: str = "ours"
    policy: ScanConfig | None = field(default=None, compare=False)
    method: str = "enbip"
    e_fallback: float | None = None

    def __post_init__(self) -> None:
        from server.pipelines.baselines import check_method

        object.__setattr__(self, "method", check_method(self.method))
        strategy = str(self.strategy).strip().upper()
        if strategy not in STRATEGIES:
            raise BadArgument(f"strategy must be one of A, B, C or D, got {self.strategy!r}")
        object.__setattr__(self, "strategy", strategy)
        check_placement(self.placement)
        # the phantom's own bounds (`sim.phantom.Phantom`), checked before a rig is built
        if not (math.isfinite(self.breathing_mm) and 0.0 <= self.breathing_mm <= 40.0):
            raise BadArgument(
                f"breathing amplitude must lie in [0, 40] mm, got {self.breathing_mm}"
            )
        if not (math.isfinite(self.breathing_period_s) and self.breathing_period_s >= 1.0):
            raise BadArgument(
                f"breathing period must be at least 1 s, got {self.breathing_period_s}"
            )
        if not 0 <= self.seed < 2**31:
            raise BadArgument(f"seed must lie in [0, 2^31), got {self.seed}")
        if self.seg_threads < 1:
            raise BadArgument(f"segmentation threads must be at least 1, got {self.seg_threads}")
        if self.e_fallback is not None and not (
            math.isfinite(self.e_fallback) and 0.0 <= self.e_fallback <= 1.0
        ):
            raise BadArgument(f"S1 fallback must lie in [0, 1], got {self.e_fallback}")
        if self.admittance not in ADMITTANCE_CHOICES:
            raise BadArgument(
                f"force controller must be one of {', '.join(ADMITTANCE_CHOICES)}, "
                f"got {self.admittance!r}"
            )

    def admittance_config(self) -> Any:
        """The rig's `sim.admittance.AdmittanceConfig` for `admittance`."""
        from sim.admittance import AdmittanceConfig

        return AdmittanceConfig.paper() if self.admittance == "paper" else AdmittanceConfig()

    def scan_config(self) -> ScanConfig:
        """The policy's parameters, with this run's strategy."""
        strategy = Strategy(self.strategy)
        cfg = self.policy or ScanConfig(strategy=strategy, clear_view_position_m=CLEAR_VIEW_M)
        fallback = cfg.e_fallback if self.e_fallback is None else self.e_fallback
        if cfg.strategy is strategy and cfg.e_fallback == fallback:
            return cfg
        return replace(cfg, strategy=strategy, e_fallback=fallback)


def check_placement(placement: str) -> None:
    """Raise BadArgument (in the simulator's words) unless `placement` names a placement."""
    from sim.errors import PlacementError
    from sim.phantom import parse_placement

    try:
        parse_placement(placement)
    except PlacementError as exc:
        raise BadArgument(str(exc)) from None


@dataclass(frozen=True)
class ScanHooks:
    """What a caller watching a scan live (the studio) or standing in for a part (tests) plugs
    into `run_scan`; every hook is optional.

    Attributes:
        on_tick: called with each observation and its report; it may raise `ScanInterrupted`
            to end the scan at once (the recording is kept).
        on_policy: called once with the policy before its first step (the studio reads the
            planned S1 path and the enBIP prediction from it, read-only).
        on_setup_tick: called with each observation of the rig's ticks before the policy's
            first step (the seeded move to the start pose), so that a live caller paces and
            publishes them like the others; it may raise `ScanInterrupted` too (the policy then
            never commands the arm, and nothing is recorded).
        segmenter_factory: builds the segmentation function from the rig instead of loading
            a stored model (tests use a stand-in; the commands never pass one).
    """

    on_tick: Callable[[ScanObservation, TickReport], None] | None = None
    on_policy: Callable[[ScanPolicy], None] | None = None
    on_setup_tick: Callable[[ScanObservation], None] | None = None
    segmenter_factory: Callable[[ScanRig], Segment] | None = None


def as_root(root: DataRoot | str | Path) -> DataRoot:
    """`root` as a DataRoot (callers may pass the folder)."""
    return root if isinstance(root, DataRoot) else DataRoot(root)
