"""The autonomous scan of Algorithm 1 as a tick-by-tick state machine with built-in safety.

:class:`ScanPolicy` reacts to one rig observation per 20 Hz tick and issues at most one pose
command; the caller owns the loop (:func:`run_policy` is the headless one), so the studio can
step it, show every :class:`TickReport` and stop it at any time.

Stages: CLEAR (optional: park the arm out of the camera's view) → DETECT (markers → W → S1
path) → MOVE_ABOVE → APPROACH (until contact) → SETTLE (admittance on) → S1 (walk the path,
Eq. 1 at each waypoint) → S2 (enBIP until φ ≥ 0.98) → RETRACT → DONE.

Safety is part of the policy, checked every tick:

* contact-force ceiling (default 25 N) → protective stop;
* every command is limited to a maximum translation and rotation per tick;
* targets in contact stages must lie in a workspace box around the phantom (in W);
* S1 → S2: a rig that supports it (`learner.rig.AdmittanceRebase`) carries its admittance
  offset over the change from S1's skin heights to S2's pressed demo heights (no force step);
* contact lost in S2: the target is held (the admittance controller presses back in) and the
  scan stops if contact is not re-established within ``lost_contact_ticks``;
* a target the rig refuses (IK failure, malformed) → stop.

Every stop, and any unexpected error, ends in RETRACT (admittance off, probe lifted straight up)
and a reported :class:`~learner.scan.outcome.Outcome`, never an exception that leaves the arm
pressing.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from learner.frames import invert_pose
from learner.image_state import NOT_VISIBLE, image_state
from learner.manifold import quat_from_matrix
from learner.rig import AdmittanceRebase, RGBDFrame, Rig, RigObservation
from learner.rotations import angle_between_rad
from learner.scan.imitation import ImitationFactory, S2Imitation
from learner.scan.outcome import Outcome, ScanResult, Stage, TickReport
from learner.scan.s1 import (
    Landmarks,
    MarkerNotFound,
    PathOffPhantom,
    SearchPath,
    find_landmarks,
    plan_search_path,
    switch_condition,
)
from learner.scan.s2 import Imitation, ScanModel, Strategy

FloatArray = NDArray[np.float64]
Segmenter = Callable[[np.ndarray], np.ndarray]  # (256, 256) uint8 frame -> bool mask


@dataclass(frozen=True)
class ScanConfig:
    """Parameters of the scan (paper values where the paper gives one).

    Attributes:
        strategy: enBIP observation strategy A–D (Sec. 3.3.2).
        e_c: switching threshold of Eq. (1). The paper's 0.025 belongs to its own scaling of ξ;
            with ours (`learner.image_state`) the probe pressed at F_d on the search path sees the
            liver ≈ 0.02 away from the demos' first frames (c_y and θ, from the different tissue
            compression), so 0.025 left no margin: measured minima along the path were
            0.018–0.024 and some scans never switched. 0.04 is about two waypoints (2 mm) early.
        e_fallback: when the search path ends without meeting Eq. (1) (the paper's scan fails
            there), but its best waypoint came within this of ξ_r, the probe goes back along
            the path to that waypoint and S2 starts there (Eq. (1) met on the way back starts
            it at once). At a phantom placed 4 cm across, 5 cm down and −11° from A the path
            crosses the liver at another angle: its best waypoint was 0.045 from ξ_r with the
            simulator's masks and every such scan ended `path_end_without_switch`. 0.08 is
            twice e_c; a path that never shows the liver stays ≈ 0.5 away. 0: never go back.
            Scans that meet Eq. (1) on the way out are not changed by it.
        omega: diagonal of Ω (paper: identity).
        force_n: desired contact force F_d of the admittance controller (paper: 14 N). The
            rig regulates it (`sim.admittance`); at the S1 → S2 switch the policy asks a rig
            that can (`learner.rig.AdmittanceRebase`) to carry its admittance offset over,
            because S1's waypoints carry the point cloud's skin heights and S2's targets the
            demos' pressed heights, ≈ 11 mm deeper: with target heights as feed-forward and no
            rebase the force hit the ceiling within three ticks of the switch.
        force_ceiling_n: protective stop above this contact force.
        max_step_m: largest translation commanded per tick (80 mm/s at 20 Hz).
        max_rot_step_deg: largest rotation commanded per tick.
        s1_spacing_m: waypoint spacing on the skin (one waypoint per tick: 20 mm/s).
        s1_height_window_m: moving-average window of the waypoint heights along the path. The
            rig follows them as feed-forward, so their noise is force: with 9 mm the point
            cloud's height error, after the admittance's slow correction, was ±0.25 mm and S1's
            force 14.0 ± 0.55 N (dips to 13.0 N); 3 cm leaves ±0.09 mm, and the skin's
            curvature along the path costs < 0.1 mm of bias.
        approach_height_m: start of the approach above the first waypoint.
        approach_step_m: descent per tick while approaching (30 mm/s).
        approach_max_depth_m: give up (no contact) this far below the planned skin point.
        settle_ticks: ticks with the force near F_d before S1 starts.
        settle_max_ticks: budget for settling.
        retract_height_m: lift this far above the pose where the retract began.
        retract_step_m: lift per tick.
        retract_max_ticks: budget for the retract.
        lost_contact_ticks: S2 stops when contact is lost for this many ticks in a row.
        move_max_ticks: budget for the free motion above the first waypoint.
        s2_max_ticks: budget for S2 (0: four times the mean demo length).
        workspace_lo_W: lower corner of the workspace box in W (m).
        workspace_hi_W: upper corner of the workspace box in W (m).
        marker_attempts: frames tried before "markers not found".
        clear_view_position_m: where (base frame) to park the probe, keeping its orientation,
            so that the arm does not hide the skin from the camera before DETECT; None skips.
        observation_noise_scale: multiplies R_obs (`EnBIP.start(noise_scale=...)`). R_obs comes
            from the fit residuals of smooth demos and is far below the live sensor and
            segmentation noise; with it the update chases every deviation of the robot's own
            pose and the loop runs away. Scaled, the update corrects the phase gently. The
            robust filter scales R_obs together with its representation error (how far a new
            demo lies outside the ensemble's span, `EnBIP.representation_error`), which is
            what grows when the model has few demos.
        phase_spread_floor: the ensemble's phase spread is kept at least this (std), see
            `EnBIP.start`: without it the phase of some scans froze at a pause in the demos
            (φ̄ ≈ 0.2 while the probe went on to the end), 2–4 of 10 runs.
        lookahead_steps: Δφ of Eq. (13) in mean demo steps (the scan speed). The probe reaches
            a commanded pose a tick or two later, so with one step the observed pose always
            lags the phase, the update slows φ̇ down and 2 of 10 scans ended with φ̄ < 0.98;
            three steps keep φ̇ ≈ 1/T̄ (10 of 10 at A and B, 225 ± 22 steps).
        min_progress_steps: the commanded phase advances by at least this per tick.
        end_hold_ticks: S2 ends with END_REACHED when the commanded phase is 1 and the probe
            has held the final target for this many ticks while φ̄ < 0.98.
        weight_gain: the weights' part of the enBIP update is scaled by this (`EnBIP.start`).
            In closed loop the pose the filter observes is the pose it commanded: with the full
            update every member's weights bend to the current pose, the phase stalls where the
            demos pause (φ̄ ≈ 0.28 for 300 ticks while the probe moved 30 mm on to the plane,
            `end_reached`, 8-demo model, breathing 10 mm, seed 200). With 0.3 (robust filter,
            `--seg-model truth`): breathing seeds 200–206 7 of 7 (1.0: 6 of 7), 50-demo model
            seeds 30, 0–2 4 of 4 with the mean phase error against the true progress
            0.009–0.029 (1.0: 0.018–0.034).
        enbip_options: extra keyword options for `EnBIP.start`. S2 runs its default, the robust
            filter (`learner/NOTATION.md`, "Phase estimation beyond the paper"); the paper's filter
            for an ablation is ``{"filter": "paper", "weight_gain": 1.0}``.
        image_latency_ticks: 1: S1 and S2 act on the image state of the previous tick's frame
            while this tick's frame is segmented beside the rig's next tick (by a segmenter with
            `submit`, e.g. the network in its own process, see `ScanPolicy`); the pose is always
            this tick's.
            0: segment this tick's frame before acting on it (the behaviour before #16). On
            this 2-core machine the network (~20 ms) and the rig's servo and B-mode (~25 ms) in
            series took the whole 50 ms tick: the studio's loop missed 61 % of its ticks during
            a scan with no watcher (`liverscan bench studio --clients 0 --headless-clients`).
            Real ultrasound pipelines have at least this latency.
    """

    strategy: Strategy = Strategy.A
    e_c: float = 0.04
    e_fallback: float = 0.08
    omega: tuple[float, ...] | None = None
    force_n: float = 14.0
    force_ceiling_n: float = 25.0
    max_step_m: float = 0.004
    max_rot_step_deg: float = 2.0
    s1_spacing_m: float = 0.001
    s1_height_window_m: float = 0.03
    approach_height_m: float = 0.03
    approach_step_m: float = 0.0015
    approach_max_depth_m: float = 0.03
    settle_ticks: int = 10
    settle_max_ticks: int = 100
    retract_height_m: float = 0.05
    retract_step_m: float = 0.004
    retract_max_ticks: int = 60
    lost_contact_ticks: int = 20
    move_max_ticks: int = 300
    s2_max_ticks: int = 0
    workspace_lo_W: tuple[float, float, float] = (-0.20, -0.12, -0.08)
    workspace_hi_W: tuple[float, float, float] = (0.20, 0.42, 0.25)
    marker_attempts: int = 3
    clear_view_position_m: tuple[float, float, float] | None = None
    observation_noise_scale: float = 300.0
    phase_spread_floor: float = 0.03
    lookahead_steps: float = 3.0
    min_progress_steps: float = 0.5
    end_hold_ticks: int = 60
    weight_gain: float = 0.3
    enbip_options: dict[str, Any] = field(default_factory=dict)
    image_latency_ticks: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.e_fallback) and self.e_fallback >= 0.0):
            raise ValueError(f"e_fallback must be finite and >= 0, got {self.e_fallback!r}")
        if self.image_latency_ticks not in (0, 1):
            raise ValueError(
                f"image_latency_ticks must be 0 or 1, got {self.image_latency_ticks!r}"
            )


def contact_force(obs: RigObservation) -> float:
    """Filtered compressive force along the probe z axis (N, + pressing into the body)."""
    return float(obs.wrench_filtered[2])


def limit_step(
    T_from: np.ndarray,
    T_to: np.ndarray,
    *,
    max_step_m: float,
    max_rot_rad: float,
    free_axis: np.ndarray | None = None,
) -> FloatArray:
    """A pose at most `max_step_m` and `max_rot_rad` from `T_from` towards `T_to`.

    Args:
        T_from: (4, 4) current pose.
        T_to: (4, 4) wanted pose.
        max_step_m: translation bound.
        max_rot_rad: rotation bound (geodesic, by slerp).
        free_axis: (3,) unit axis whose translation component is left unlimited (base z
            while the admittance controller owns it).
    """
    out = np.eye(4)
    d = np.asarray(T_to[:3, 3] - T_from[:3, 3], dtype=float)
    along = np.zeros(3)
    if free_axis is not None:
        along = (d @ free_axis) * free_axis
        d = d - along
    n = float(np.linalg.norm(d))
    if n > max_step_m:
        d *= max_step_m / n
    out[:3, 3] = T_from[:3, 3] + d + along
    rv = Rotation.from_matrix(T_from[:3, :3].T @ T_to[:3, :3]).as_rotvec()
    angle = float(np.linalg.norm(rv))
    if angle > max_rot_rad:  # slerp part of the way, about the relative axis
        rv *= max_rot_rad / angle
    out[:3, :3] = T_from[:3, :3] @ Rotation.from_rotvec(rv).as_matrix()
    return out


class _Stop(Exception):
    """Internal: end the current stage with an outcome (never leaves the policy)."""

    def __init__(self, outcome: Outcome, message: str) -> None:
        super().__init__(message)
        self.outcome = outcome
        self.message = message


class _Result(Protocol):
    def result(self) -> tuple[FloatArray, NDArray[np.bool_]]: ...


class _Done:
    """A segmentation result (or its error) known already."""

    def __init__(
        self, value: tuple[FloatArray, NDArray[np.bool_]] | None, error: Exception | None = None
    ) -> None:
        self._value, self._error = value, error

    def result(self) -> tuple[FloatArray, NDArray[np.bool_]]:
        if self._error is not None:
            raise self._error
        assert self._value is not None
        return self._value


class _Segmenting:
    """A frame a pipelined segmenter is working on; `result()` waits for its (ξ, mask)."""

    def __init__(self, pending: Any) -> None:
        self._pending = pending

    def result(self) -> tuple[FloatArray, NDArray[np.bool_]]:
        mask = np.asarray(self._pending.result(), dtype=bool)
        return image_state(mask), mask


class ScanPolicy:
    """Algorithm 1 as a state machine; call :meth:`step` once per tick.

    Args:
        rig: the hardware (only its Protocol methods are used).
        model: the trained scan model (enBIP + q_r + ξ_r).
        segment: liver segmentation, frame → bool mask.
        T_base_camera: (4, 4) camera pose from hand-eye calibration.
        config: scan parameters.
        rng: random generator for the enBIP ensemble.
        imitation_factory: builds the S2 policy at the switch in place of enBIP's `Imitation`
            (a baseline of `learner.baselines`); S1, safety and the admittance stay the same.

    With ``config.image_latency_ticks == 1`` a `segment` that also has ``submit(frame)``
    (returning something whose ``result()`` is the mask, e.g. `learner.seg.worker.SegWorker`,
    the network in a process of its own) gets each frame as soon as the policy has acted, and
    the mask is collected on the next tick: the network runs while the rig advances. A plain
    function (e.g. the simulator's truth masks, which read the rig) runs at once and its result
    is held back a tick, so the scan sees the same latency either way.
    """

    def __init__(
        self,
        rig: Rig,
        model: ScanModel,
        segment: Segmenter,
        T_base_camera: np.ndarray,
        *,
        config: ScanConfig | None = None,
        rng: np.random.Generator,
        imitation_factory: ImitationFactory | None = None,
    ) -> None:
        self.rig = rig
        # (tick, its (ξ, mask)) of the newest frame handed to segmentation
        self._pending: tuple[int, _Result] | None = None
        self.image_tick = -1  # tick whose frame the last ξ came from
        self.imitation_factory = imitation_factory
        self.model = model
        self.segment = segment
        self.T_base_camera = np.asarray(T_base_camera, dtype=float)
        self.config = config or ScanConfig()
        self.rng = rng
        self.stage = Stage.DETECT if self.config.clear_view_position_m is None else Stage.CLEAR
        self.tick = 0
        self._stage_tick = 0
        self.landmarks: Landmarks | None = None
        self.detect_frame: RGBDFrame | None = None  # the RGB-D frame DETECT looked at last
        self.path: SearchPath | None = None
        self.imitation: S2Imitation | None = None
        self.waypoint = -1
        self.stage_switch_tick = -1
        self.switch_waypoint = -1
        self.switch_fallback = False  # S2 started at the best waypoint after the path's end
        self._best_e = math.inf  # S1's best image-state error on the way out, and where
        self._best_m = -1
        self._going_back = False  # S1 goes back to `_best_m` (e_fallback)
        self._outcome: Outcome | None = None
        self._message = ""
        self._stop_request: str | None = None
        self._marker_failures = 0
        self._settled = 0
        self._lost = 0
        self._hold: FloatArray | None = None
        self._park = np.eye(4)
        self._end_hold = 0
        self._tick_stage = self.stage
        self._retract_start_z = 0.0
        self._final_pose: FloatArray | None = None
        self._retracted = False
        self._last_phase = float("nan")
        self._admittance_on = False
        self._ever_contact = False
        self._T_body_probe: FloatArray | None = None
        self.result: ScanResult | None = None
        self._s2_budget = self.config.s2_max_ticks or int(4 * model.mean_length)

    # -- public ----------------------------------------------------------------------------

    @property
    def admittance_on(self) -> bool:
        """Whether the policy has switched the rig's admittance control on."""
        return self._admittance_on

    @property
    def done(self) -> bool:
        """The scan has ended (outcome decided and probe retracted)."""
        return self.stage is Stage.DONE

    def request_stop(self, reason: str = "stopped by the operator") -> None:
        """Stop at the next tick: the probe is retracted, the outcome is STOPPED."""
        self._stop_request = reason

    def close(self) -> None:
        """Collect the frame still being segmented, if any (also done when the scan ends)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            with contextlib.suppress(Exception):  # the scan is over: its error no longer matters
                pending[1].result()

    def step(self, obs: RigObservation) -> TickReport:
        """React to one observation: at most one pose command, one report."""
        if self.stage is Stage.DONE:
            return TickReport(tick=self.tick, stage=Stage.DONE, message=self._message)
        try:
            report = self._step(obs)
        except _Stop as stop:
            report = self._begin_stop(obs, stop.outcome, stop.message)
        except Exception as exc:  # anything unexpected still ends with the probe retracted
            if self.stage is Stage.RETRACT:
                with contextlib.suppress(Exception):
                    self.rig.stop()
                report = self._finish(obs, contact_force(obs), retracted=not obs.in_contact)
            else:
                report = self._begin_stop(
                    obs, Outcome.ERROR, f"internal error: {type(exc).__name__}: {exc}"
                )
        self.tick += 1
        self._stage_tick += 1
        return report

    # -- the state machine -----------------------------------------------------------------

    def _step(self, obs: RigObservation) -> TickReport:
        cfg = self.config
        force = contact_force(obs)
        self._tick_stage = self.stage
        self._ever_contact |= bool(obs.in_contact)
        if self.stage is Stage.RETRACT:
            return self._retract(obs, force)
        if self._stop_request is not None:
            raise _Stop(Outcome.STOPPED, self._stop_request)
        if force > cfg.force_ceiling_n:
            raise _Stop(
                Outcome.FORCE_LIMIT,
                f"contact force {force:.1f} N above the {cfg.force_ceiling_n:.0f} N ceiling",
            )
        handler = {
            Stage.CLEAR: self._clear,
            Stage.DETECT: self._detect,
            Stage.MOVE_ABOVE: self._move_above,
            Stage.APPROACH: self._approach,
            Stage.SETTLE: self._settle,
            Stage.S1: self._s1,
            Stage.S2: self._s2,
        }[self.stage]
        return handler(obs, force)

    def _report(self, obs: RigObservation, force: float, **kw: Any) -> TickReport:
        """This tick's report, labelled with the stage the tick ran in."""
        return TickReport(tick=self.tick, stage=self._tick_stage, force_n=force, **kw)

    def _enter(self, stage: Stage) -> None:
        self.stage = stage
        self._stage_tick = -1  # incremented to 0 at the end of this tick

    def _clear(self, obs: RigObservation, force: float) -> TickReport:
        assert self.config.clear_view_position_m is not None
        target = np.asarray(obs.T_base_probe, dtype=float).copy()
        if self._stage_tick == 0:
            self._park = target
            self._park[:3, 3] = self.config.clear_view_position_m
        cmd = self._command(obs, self._park, check_box=False)
        err = float(np.linalg.norm(obs.T_base_probe[:3, 3] - self._park[:3, 3]))
        if err < 0.003:
            self._enter(Stage.DETECT)
        elif self._stage_tick >= self.config.move_max_ticks:
            raise _Stop(Outcome.TIMEOUT, f"did not reach the parking pose ({1e3 * err:.0f} mm)")
        return self._report(obs, force, command=cmd)

    def _detect(self, obs: RigObservation, force: float) -> TickReport:
        frame = self.rig.rgbd()
        self.detect_frame = frame
        try:
            self.landmarks = find_landmarks(frame, self.T_base_camera)
        except MarkerNotFound as exc:
            self._marker_failures += 1
            if self._marker_failures >= self.config.marker_attempts:
                raise _Stop(Outcome.MARKERS_NOT_FOUND, str(exc)) from None
            return self._report(obs, force, message=f"retrying marker detection: {exc}")
        T_body_probe = invert_pose(obs.T_base_flange) @ obs.T_base_probe
        self._T_body_probe = np.eye(4) if self.model.body == "probe" else T_body_probe
        R_W_probe = self.model.R_W_body @ self._T_body_probe[:3, :3]
        try:
            self.path = plan_search_path(
                frame,
                self.T_base_camera,
                self.landmarks,
                R_W_probe,
                spacing_m=self.config.s1_spacing_m,
                smooth=max(1, round(self.config.s1_height_window_m / self.config.s1_spacing_m)),
            )
        except PathOffPhantom as exc:
            raise _Stop(Outcome.PATH_OFF_PHANTOM, str(exc)) from None
        self._check_workspace(self.path.T_base_probe[0], "the first search waypoint")
        self._enter(Stage.MOVE_ABOVE)
        return self._report(obs, force, message=f"search path planned: {len(self.path)} waypoints")

    def _above_first(self) -> FloatArray:
        assert self.path is not None
        T = self.path.T_base_probe[0].copy()
        T[:3, 3] -= self.config.approach_height_m * T[:3, 2]  # back along the probe axis
        return T

    def _move_above(self, obs: RigObservation, force: float) -> TickReport:
        target = self._above_first()
        cmd = self._command(obs, target, check_box=False)
        err = float(np.linalg.norm(obs.T_base_probe[:3, 3] - target[:3, 3]))
        if err < 0.002 and _angle(obs.T_base_probe, target) < math.radians(1.0):
            self._enter(Stage.APPROACH)
        elif self._stage_tick >= self.config.move_max_ticks:
            raise _Stop(Outcome.TIMEOUT, f"did not reach the approach pose ({1e3 * err:.0f} mm)")
        return self._report(obs, force, command=cmd)

    def _approach(self, obs: RigObservation, force: float) -> TickReport:
        assert self.path is not None
        cfg = self.config
        if obs.in_contact and force > 0.5:
            self.rig.set_admittance(True, force_n=cfg.force_n)
            self._admittance_on = True
            self._enter(Stage.SETTLE)
            return self._report(obs, force, message="contact: admittance on")
        first = self.path.T_base_probe[0]
        axis = first[:3, 2]
        depth = float((obs.T_base_probe[:3, 3] - first[:3, 3]) @ axis)
        if depth > cfg.approach_max_depth_m:
            raise _Stop(Outcome.NO_CONTACT, f"no contact {1e3 * depth:.0f} mm below the skin point")
        target = first.copy()
        target[:3, 3] = obs.T_base_probe[:3, 3] + cfg.approach_step_m * axis
        cmd = self._command(obs, target, check_box=True)
        return self._report(obs, force, command=cmd)

    def _settle(self, obs: RigObservation, force: float) -> TickReport:
        assert self.path is not None
        cfg = self.config
        cmd = self._command(obs, self.path.T_base_probe[0], check_box=True)
        self._settled = self._settled + 1 if abs(force - cfg.force_n) < 1.5 else 0
        if self._settled >= cfg.settle_ticks:
            self.waypoint = 0
            self._enter(Stage.S1)
        elif self._stage_tick >= cfg.settle_max_ticks:
            raise _Stop(Outcome.NO_CONTACT, f"contact force did not settle ({force:.1f} N)")
        return self._report(obs, force, command=cmd)

    def _xi(self, obs: RigObservation) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Image state ξ and liver mask the policy acts on this tick (Sec. 2.1).

        With ``image_latency_ticks == 1`` they are those of the previous tick's frame, and this
        tick's frame is handed to segmentation for the next tick. When the previous tick
        segmented no frame (the first S1 tick, after lost contact) this tick's own frame is
        segmented at once. `image_tick` says which tick's frame the result belongs to.
        """
        frame = np.array(obs.ultrasound, copy=True)
        if not obs.in_contact:
            # off the skin no beam line is coupled: the frame holds only the receiver's noise
            # (`sim.ultrasound`), there is nothing to segment
            frame[...] = 0
        if self.config.image_latency_ticks == 0:
            self.image_tick = self.tick
            return self._segment_frame(frame)
        prev, self._pending = self._pending, None
        if prev is not None:
            result = prev[1].result()  # re-raises a segmentation error on this thread
            if prev[0] == self.tick - 1:
                self._pending = (self.tick, self._submit(frame))
                self.image_tick = prev[0]
                return result
        result = self._segment_frame(frame)
        self._pending = (self.tick, _Done(result))
        self.image_tick = self.tick
        return result

    def _submit(self, frame: np.ndarray) -> _Result:
        submit = getattr(self.segment, "submit", None)
        if not np.any(frame) or submit is None:
            try:
                return _Done(self._segment_frame(frame))
            except Exception as exc:  # raised on the next tick, as from the network
                return _Done(None, exc)
        return _Segmenting(submit(frame))

    def _segment_frame(self, frame: np.ndarray) -> tuple[FloatArray, NDArray[np.bool_]]:
        if not np.any(frame):  # not coupled: nothing to segment
            return NOT_VISIBLE.copy(), np.zeros(frame.shape, dtype=bool)
        mask = np.asarray(self.segment(frame), dtype=bool)
        return image_state(mask), mask

    def _s1(self, obs: RigObservation, force: float) -> TickReport:
        """Algorithm 1, lines 7–19: test the frame at waypoint m, else go to m + 1."""
        assert self.path is not None
        cfg = self.config
        xi, mask = self._xi(obs)
        omega = None if cfg.omega is None else np.asarray(cfg.omega, dtype=float)
        switch, e = switch_condition(xi, self.model.xi_r, e_c=cfg.e_c, omega=omega)
        m = self.waypoint
        fallback = False
        if not self._going_back:
            if e < self._best_e:
                self._best_e, self._best_m = e, m
        elif m == self._best_m and not switch:
            if not e <= cfg.e_fallback:  # NaN too
                raise self._no_switch(
                    f"; back at its best waypoint {m} e = {e:.3f} > {cfg.e_fallback}"
                )
            switch = fallback = True
        if switch:
            self.stage_switch_tick = self.tick
            self.switch_waypoint = m
            self.switch_fallback = fallback
            assert self.landmarks is not None and self._T_body_probe is not None
            self.imitation = Imitation(
                self.model,
                strategy=cfg.strategy,
                T_base_W=self.landmarks.T_base_W,
                T_body_probe=self._T_body_probe,
                rng=self.rng,
                enbip_options={
                    "noise_scale": cfg.observation_noise_scale,
                    "phase_spread_floor": cfg.phase_spread_floor,
                    "weight_gain": cfg.weight_gain,
                    **cfg.enbip_options,
                },
                lookahead=cfg.lookahead_steps,
                min_progress=cfg.min_progress_steps,
            )
            if self.imitation_factory is not None:  # a baseline in place of enBIP
                self.imitation = self.imitation_factory(
                    self.model,
                    strategy=cfg.strategy,
                    T_base_W=self.landmarks.T_base_W,
                    T_body_probe=self._T_body_probe,
                    rng=self.rng,
                    lookahead=cfg.lookahead_steps,
                    min_progress=cfg.min_progress_steps,
                )
            if isinstance(self.rig, AdmittanceRebase):
                # S2's targets carry the demos' pressed heights, S1's the point cloud's skin
                # heights: the rig's admittance offset is carried over, not added on top.
                self.rig.rebase_admittance()
            self._enter(Stage.S2)
            return self._report(
                obs,
                force,
                xi=xi,
                xi_error=e,
                waypoint=m,
                mask=mask,
                image_tick=self.image_tick,
                message=(
                    f"Eq. (1) not met on the path: S2 starts at its best waypoint {m} "
                    f"(e = {e:.3f} ≤ {cfg.e_fallback})"
                    if fallback
                    else f"Eq. (1) met at waypoint {m}"
                ),
            )
        message = ""
        if not self._going_back and m + 1 >= len(self.path):
            if not (0.0 < cfg.e_fallback and self._best_e <= cfg.e_fallback):
                raise self._no_switch(
                    f" (last e = {e:.3f} > {cfg.e_c}; best {self._best_e:.3f} at "
                    f"waypoint {self._best_m})"
                )
            self._going_back = True
        if self._going_back:  # back along the path, one waypoint per tick
            nxt = max(m - 1, self._best_m)
            message = (
                f"Eq. (1) not met on the path: back to its best waypoint {self._best_m} "
                f"(e = {self._best_e:.3f})"
            )
        else:
            nxt = m + 1
        self.waypoint = nxt
        cmd = self._command(obs, self.path.T_base_probe[nxt], check_box=True)
        return self._report(
            obs,
            force,
            xi=xi,
            xi_error=e,
            waypoint=m,
            command=cmd,
            mask=mask,
            image_tick=self.image_tick,
            message=message,
        )

    def _no_switch(self, detail: str) -> _Stop:
        """S1's end without the switch: the path's length, then `detail`."""
        assert self.path is not None
        return _Stop(
            Outcome.NO_SWITCH,
            f"end of the search path ({len(self.path)} waypoints) without meeting Eq. (1)" + detail,
        )

    def _s2(self, obs: RigObservation, force: float) -> TickReport:
        """Algorithm 1, lines 20–32."""
        assert self.imitation is not None
        cfg = self.config
        if not obs.in_contact:
            # Hold the pose: the admittance controller presses back in (Eq. 19 with F_z = 0).
            self._lost += 1
            if self._lost >= cfg.lost_contact_ticks:
                raise _Stop(Outcome.LOST_CONTACT, f"contact lost for {self._lost} ticks in S2")
            hold = self._hold if self._hold is not None else obs.T_base_probe
            cmd = self._command(obs, hold, check_box=True)
            return self._report(
                obs, force, phase=self._last_phase, command=cmd, message="contact lost: holding"
            )
        self._lost = 0
        xi, mask = self._xi(obs)
        est, target = self.imitation.step(xi, obs.T_base_probe)
        self._last_phase = est.phase
        self._hold = target
        e = float(np.linalg.norm(xi - self.model.xi_r))
        if est.done:
            self._final_pose = np.asarray(obs.T_base_probe, dtype=float).copy()
            raise _Stop(Outcome.COMPLETED, f"phase {est.phase:.3f} reached in {est.step} steps")
        at_end = self.imitation.commanded_phase >= 1.0 and (
            float(np.linalg.norm(obs.T_base_probe[:2, 3] - target[:2, 3])) < 1e-3
            and _angle(obs.T_base_probe, target) < math.radians(0.5)
        )
        self._end_hold = self._end_hold + 1 if at_end else 0
        if self._end_hold >= cfg.end_hold_ticks:
            self._final_pose = np.asarray(obs.T_base_probe, dtype=float).copy()
            raise _Stop(
                Outcome.END_REACHED,
                f"the motion ended and held {self._end_hold} ticks at phase {est.phase:.3f} < 0.98",
            )
        if self.imitation.run.n_steps >= self._s2_budget:
            raise _Stop(Outcome.TIMEOUT, f"S2 ran {self._s2_budget} steps, phase {est.phase:.3f}")
        cmd = self._command(obs, target, check_box=True)
        return self._report(
            obs,
            force,
            phase=est.phase,
            phase_velocity=est.phase_velocity,
            xi=xi,
            xi_error=e,
            command=cmd,
            prediction=est.prediction,
            mask=mask,
            image_tick=self.image_tick,
        )

    # -- commands and stops ----------------------------------------------------------------

    def _check_workspace(self, T_target: np.ndarray, what: str) -> None:
        if self.landmarks is None:
            return
        p_W = invert_pose(self.landmarks.T_base_W) @ np.append(T_target[:3, 3], 1.0)
        lo, hi = np.asarray(self.config.workspace_lo_W), np.asarray(self.config.workspace_hi_W)
        if np.any(p_W[:3] < lo) or np.any(p_W[:3] > hi):
            raise _Stop(
                Outcome.WORKSPACE,
                f"{what} at W ({p_W[0]:.3f}, {p_W[1]:.3f}, {p_W[2]:.3f}) m is outside the "
                "workspace box around the phantom",
            )

    def _command(self, obs: RigObservation, target: np.ndarray, *, check_box: bool) -> FloatArray:
        cfg = self.config
        if not np.all(np.isfinite(target)):
            raise _Stop(Outcome.IK_FAILURE, "non-finite target pose")
        if check_box:
            self._check_workspace(target, "target")
        # The admittance controller owns base z (Eq. 20): leave that component to the rig.
        free = np.array([0.0, 0.0, 1.0]) if self._admittance_on else None
        cmd = limit_step(
            obs.T_base_probe,
            target,
            max_step_m=cfg.max_step_m,
            max_rot_rad=math.radians(cfg.max_rot_step_deg),
            free_axis=free,
        )
        try:
            self.rig.command_pose(cmd)
        except Exception as exc:  # the rig refused: unreachable (IK) or malformed
            raise _Stop(Outcome.IK_FAILURE, f"{type(exc).__name__}: {exc}") from None
        return cmd

    def _begin_stop(self, obs: RigObservation, outcome: Outcome, message: str) -> TickReport:
        self._outcome = outcome
        self._message = message
        if self._final_pose is None:
            self._final_pose = np.asarray(obs.T_base_probe, dtype=float).copy()
        with contextlib.suppress(Exception):  # already off or rig unhappy: retract anyway
            self.rig.set_admittance(False)
        self._admittance_on = False
        self._retract_start_z = float(obs.T_base_probe[2, 3])
        self._enter(Stage.RETRACT)
        self._tick_stage = Stage.RETRACT
        return self._report(obs, contact_force(obs), phase=self._last_phase, message=message)

    def _retract(self, obs: RigObservation, force: float) -> TickReport:
        cfg = self.config
        lifted = float(obs.T_base_probe[2, 3]) - self._retract_start_z
        if not obs.in_contact and (lifted >= cfg.retract_height_m - 1e-3 or not self._ever_contact):
            return self._finish(obs, force, retracted=True)
        if self._stage_tick >= cfg.retract_max_ticks:
            return self._finish(obs, force, retracted=not obs.in_contact)
        target = np.asarray(obs.T_base_probe, dtype=float).copy()
        target[2, 3] += cfg.retract_step_m
        try:
            self.rig.command_pose(target)
        except Exception:  # cannot lift further: hold still
            self.rig.stop()
            return self._finish(obs, force, retracted=not obs.in_contact)
        return self._report(obs, force, command=target, message="retracting")

    def _finish(self, obs: RigObservation, force: float, *, retracted: bool) -> TickReport:
        assert self._outcome is not None
        self.close()
        self._retracted = retracted
        self._enter(Stage.DONE)
        self._tick_stage = Stage.DONE
        run = self.imitation.run if self.imitation is not None else None
        self.result = ScanResult(
            outcome=self._outcome,
            message=self._message,
            ticks=self.tick + 1,
            stage_switch_tick=self.stage_switch_tick,
            switch_waypoint=self.switch_waypoint,
            switch_fallback=self.switch_fallback,
            inference_steps=run.n_steps if run is not None else 0,
            final_phase=self._last_phase,
            T_base_probe_final=self._final_pose,
            enbip_step_s=tuple(self.imitation.step_s) if self.imitation is not None else (),
            retracted=retracted,
        )
        return self._report(obs, force, message=f"done: {self._outcome.value}")


def _angle(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(angle_between_rad(T_a[:3, :3], T_b[:3, :3]))


def run_policy(
    rig: Rig,
    policy: ScanPolicy,
    *,
    on_tick: Callable[[RigObservation, TickReport], None] | None = None,
    max_ticks: int = 20000,
) -> ScanResult:
    """The headless loop: step the policy on each observation, then advance the rig one tick.

    `on_tick` sees each observation with the report computed from it (record it there).
    """
    obs = rig.observe()
    for _ in range(max_ticks):
        report = policy.step(obs)
        if on_tick is not None:
            on_tick(obs, report)
        if policy.done:
            break
        obs = rig.tick()
    else:
        policy.request_stop(f"the loop ran {max_ticks} ticks")
        while not policy.done:
            policy.step(obs)
            obs = rig.tick()
    assert policy.result is not None
    return policy.result


def probe_quat(T: np.ndarray) -> FloatArray:
    """wxyz quaternion of a pose's rotation."""
    return np.asarray(quat_from_matrix(np.asarray(T, dtype=float)[:3, :3]), dtype=float)
