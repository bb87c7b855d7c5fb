"""`SimRig`: the simulated lab behind the rig Protocols of `learner.rig` (DESIGN.md §2, §3).

Rates: the application ticks at 20 Hz; each tick runs the 125 Hz servo steps whose time has
come (6 or 7, 6.25 on average, kept exact by counting servo steps in sim time); each servo step
reads the F/T sensor, filters it, runs the admittance law, moves the Cartesian reference a
bounded step towards the target, solves IK and rate-limits the joints, then runs two 250 Hz
physics substeps with the arm's position-controlled motors and the skin's reaction force.

pybullet is touched by the thread that built the rig only.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pybullet as pb

from sim.admittance import Admittance, AdmittanceConfig, SurfaceSlope, WrenchKalman, surface_step
from sim.camera import CameraConfig, RGBDCamera, SimRGBDFrame
from sim.contact import ContactState, FTSensor, SkinContact
from sim.errors import CommandError, SimError, UnreachableError
from sim.ik import IKSolver, probe_pose, so3_log
from sim.linalg import norm
from sim.phantom import BED_TOP_Z_BASE_M, Phantom
from sim.ur3 import (
    EFFORT_LIMITS_NM,
    HOME_JOINTS_RAD,
    SPEED_LIMITS_RAD_S,
    link_pose,
)
from sim.world import PHYSICS_RATE_HZ, build_world

US_SHAPE = (256, 256)
FEED_FORWARD_ARRIVED_M = 0.001  # the target is "reached" along the probe axis (offset presses)
SURFACE_SAMPLE_BAND_N = 2.0  # a tick's probe position is a skin sample when |F - F_ref| < this


@dataclass(frozen=True)
class ServoConfig:
    """Rates, speed limits and the workspace box of the simulated controller."""

    tick_rate_hz: float = 20.0
    servo_rate_hz: float = 125.0
    max_linear_speed_m_s: float = 0.10  # Cartesian reference speed towards a target
    max_angular_speed_rad_s: float = math.radians(60.0)
    joint_speed_fraction: float = 1.0  # of the data-sheet joint speeds
    workspace_min_m: tuple[float, float, float] = (-0.45, -0.30, BED_TOP_Z_BASE_M + 0.05)
    workspace_max_m: tuple[float, float, float] = (0.45, 0.65, 0.45)
    max_reach_m: float = 0.60  # probe face from the shoulder joint


@dataclass(frozen=True)
class SimObservation:
    """One 20 Hz observation (fields of `learner.rig.RigObservation` plus sim-only truth)."""

    t_s: float
    T_base_probe: np.ndarray  # (4, 4)
    T_base_flange: np.ndarray  # (4, 4)
    wrench_raw: np.ndarray  # (6,) in P, the probe pressing on the tissue is +f_z
    wrench_filtered: np.ndarray  # (6,)
    joint_positions: np.ndarray  # (6,)
    joint_velocities: np.ndarray  # (6,)
    ultrasound: np.ndarray = field(repr=False)  # (256, 256) uint8
    in_contact: bool = False
    liver_mask_truth: np.ndarray = field(
        default_factory=lambda: np.zeros(US_SHAPE, bool), repr=False
    )  # (256, 256) bool, ground truth
    coupled_fraction: float = 0.0


def _make_ultrasound(phantom: Phantom, seed: int) -> Any | None:
    """The B-mode simulator when `sim.ultrasound` is installed, else None (black frames)."""
    try:
        from sim.ultrasound import UltrasoundSim
    except ModuleNotFoundError as exc:
        if exc.name != "sim.ultrasound":
            raise
        return None
    return UltrasoundSim(phantom, seed=seed)


def check_pose(T: np.ndarray, what: str = "T_base_probe") -> np.ndarray:
    """A validated, re-orthonormalised (4, 4) pose.

    Raises:
        CommandError: wrong shape, non-finite entries, or not a rigid transform.
    """
    try:
        A = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        raise CommandError(f"{what} must be a (4, 4) array of numbers") from None
    if A.shape != (4, 4):
        raise CommandError(f"{what} must be a (4, 4) homogeneous matrix, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise CommandError(f"{what} contains NaN or inf; send a finite pose")
    R = A[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > 1e-4
        or np.linalg.det(R) < 0
        or np.abs(A[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9
    ):
        raise CommandError(
            f"{what} is not a rigid transform: its 3x3 block must be a rotation (orthonormal, "
            "det +1) and its last row [0, 0, 0, 1]"
        )
    U, _, Vt = np.linalg.svd(R)
    out = A.copy()
    out[:3, :3] = U @ Vt
    return out


def _rotation_step(R_from: np.ndarray, R_to: np.ndarray, max_angle: float) -> np.ndarray:
    """R_from turned towards R_to by at most max_angle (geodesic)."""
    w = so3_log(R_to @ R_from.T)
    angle = norm(w)
    if angle <= max_angle:
        return R_to.copy()
    k = w / angle * max_angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    th = max_angle
    Rk = np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / (th * th) * K @ K
    return Rk @ R_from


class SimRig:
    """The simulated UR3 + probe + phantom + camera; satisfies `learner.rig.Rig`.

    Args:
        placement: phantom placement `A`, `B` or `x_m,y_m,yaw_deg`.
        seed: seeds every random source (F/T noise, camera noise, IK restarts, ultrasound).
        realtime: pace ticks to wall-clock time (for the UI); headless runs as fast as it can.
        breathing_amplitude_mm: respiratory organ motion amplitude (0 = none).
        breathing_period_s: respiratory period.
        scale: patient scale factor.
        ultrasound: simulate B-mode frames (False: black frames, faster force-only runs).
        servo: rates, speed limits and workspace.
        admittance: Eq. (19) parameters.
        camera: RGB-D camera configuration.

    Raises:
        PlacementError: an unknown placement string, scale or breathing setting.
    """

    def __init__(
        self,
        placement: str = "A",
        *,
        seed: int = 0,
        realtime: bool = False,
        breathing_amplitude_mm: float = 0.0,
        breathing_period_s: float = 4.0,
        scale: float = 1.0,
        ultrasound: bool = True,
        servo: ServoConfig = ServoConfig(),
        admittance: AdmittanceConfig = AdmittanceConfig(),  # noqa: B008
        camera: CameraConfig = CameraConfig(),  # noqa: B008
    ) -> None:
        self.phantom = Phantom(
            placement,
            scale=scale,
            breathing_amplitude_mm=breathing_amplitude_mm,
            breathing_period_s=breathing_period_s,
        )
        self.seed = int(seed)
        self.realtime = bool(realtime)
        self.servo = servo
        self.breathing_amplitude_mm = float(breathing_amplitude_mm)
        self.breathing_period_s = float(breathing_period_s)
        root = np.random.SeedSequence(self.seed)
        s_ft, s_cam, s_ik, s_us = root.spawn(4)
        self._thread = threading.get_ident()
        self._world = build_world(self.phantom, q0=HOME_JOINTS_RAD)
        self._client = self._world.client
        self._robot = self._world.robot
        self._camera = RGBDCamera(self._client, np.random.default_rng(s_cam), config=camera)
        self._ik = IKSolver(seed=np.random.default_rng(s_ik))
        self._contact = SkinContact(self.phantom.skin_surface_base)
        self._ft = FTSensor(np.random.default_rng(s_ft))
        self._kalman = WrenchKalman()
        self._admittance = Admittance(config=admittance)
        self._admittance_on = False
        self._us = (
            _make_ultrasound(self.phantom, int(s_us.generate_state(1)[0])) if ultrasound else None
        )
        if ultrasound:
            # the voxel anatomy now (~0.2 s the first time in a process), not inside the first
            # tick in contact, where it made a 20 Hz loop miss its slot
            _ = self.phantom.anatomy
        self._dt_servo = 1.0 / servo.servo_rate_hz
        self._substeps = max(1, round(PHYSICS_RATE_HZ / servo.servo_rate_hz))
        self._joint_step_max = SPEED_LIMITS_RAD_S * servo.joint_speed_fraction * self._dt_servo
        self._n_servo = 0
        self._n_tick = 0
        self._q_cmd = HOME_JOINTS_RAD.copy()
        self._T_ref = probe_pose(self._q_cmd)
        self._T_target = self._T_ref.copy()
        self._p_nom = self._T_ref[:3, 3].copy()
        self._adm_offset_m = 0.0
        self._rebase_pending = False
        self._follow_surface = False  # after a rebase: heights from the skin, not the targets
        self._surface = SurfaceSlope()
        self._lin_step_m = math.inf  # bounded by the speed limits until the first command
        self._ang_step_rad = math.inf
        self._wrench_raw = np.zeros(6)
        self._wrench_filtered = np.zeros(6)
        self._kalman.reset(np.zeros(6))
        self._contact_state: ContactState = self._contact.evaluate(
            self._probe_pose_actual(), dt_s=0.0
        )
        self._wall_start: float | None = None
        self._obs = self._make_observation()

    # ---- the rig interface ---------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Sim time: servo steps taken / servo rate."""
        return self._n_servo * self._dt_servo

    def observe(self) -> SimObservation:
        """The latest observation without advancing time."""
        return self._obs

    def tick(self) -> SimObservation:
        """Advance to the next 20 Hz application tick and return its observation."""
        self._own_thread()
        t_tick = (self._n_tick + 1) / self.servo.tick_rate_hz
        for _ in range(self._servo_steps_in_next_tick()):
            self.servo_step()
        self._n_tick += 1
        self._obs = self._make_observation()
        adm = self._admittance
        if (
            self._admittance_on
            and self._obs.in_contact
            and abs(float(self._wrench_filtered[2]) - adm.force_ref_n) < SURFACE_SAMPLE_BAND_N
        ):
            self._surface.add(self.t_s, self._obs.T_base_probe[:3, 3])
        if self.realtime:
            now = time.perf_counter()
            if self._wall_start is None:
                self._wall_start = now - t_tick
            delay = self._wall_start + t_tick - now
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:  # fell behind (debugger, slow machine): do not race to catch up
                self._wall_start = now - t_tick
        return self._obs

    def rgbd(self) -> SimRGBDFrame:
        """One noisy RGB-D frame from the fixed camera (its pose is not part of the frame)."""
        self._own_thread()
        return self._camera.capture()

    def command_pose(self, T_base_probe: np.ndarray) -> None:
        """Set the target probe pose; the servo moves there at bounded speed.

        Raises:
            CommandError: malformed pose (shape, NaN, not a rotation).
            UnreachableError: outside the workspace box or beyond the arm's reach; the previous
                target is kept and the arm does not move towards the new one.
        """
        self._own_thread()
        T = check_pose(T_base_probe)
        p = T[:3, 3]
        lo, hi = np.array(self.servo.workspace_min_m), np.array(self.servo.workspace_max_m)
        if np.any(p < lo) or np.any(p > hi):
            raise UnreachableError(
                f"probe target {np.round(p, 3).tolist()} m is outside the workspace box "
                f"{lo.tolist()}..{hi.tolist()} m (base frame); the arm did not move"
            )
        shoulder = np.array([0.0, 0.0, 0.1519])
        if np.linalg.norm(p - shoulder) > self.servo.max_reach_m:
            raise UnreachableError(
                f"probe target {np.round(p, 3).tolist()} m is "
                f"{np.linalg.norm(p - shoulder):.3f} m from the shoulder, beyond the UR3's "
                f"{self.servo.max_reach_m} m reach with the probe; the arm did not move"
            )
        self._ik.solve(T, q_seed=self._q_cmd)  # raises UnreachableError; nothing changes
        # a target streamed at the tick rate is spread evenly over the tick (like servoj with
        # t = 1/20 s) instead of being reached in the first servo step and then waited at
        per_tick = max(1, self._servo_steps_in_next_tick())
        adm_cfg = self._admittance.config
        feed_forward = self._admittance_on and adm_cfg.z_reference == "target"
        if self._rebase_pending and feed_forward and adm_cfg.surface_slope:
            self._follow_surface = True
        elif self._rebase_pending and feed_forward:
            axis = self._T_ref[:3, 2]
            step = float((T[:3, 3] - self._p_nom) @ axis)
            self._p_nom = self._p_nom + step * axis
            self._adm_offset_m -= step
        self._rebase_pending = False
        if self._follow_surface and feed_forward:
            # the target's height is not the skin's: keep its move across the probe axis and
            # take the move along it from the skin's tangent plane (`sim.admittance`)
            T = T.copy()
            d = surface_step(T[:3, 3] - self._p_nom, self._T_ref[:3, 2], self._surface.gradient())
            T[:3, 3] = self._p_nom + d
        d = T[:3, 3] - self._p_nom
        if self._admittance_on and self._admittance.config.z_reference == "held":
            d[2] = 0.0
        self._lin_step_m = norm(d) / per_tick
        self._ang_step_rad = norm(so3_log(T[:3, :3] @ self._T_ref[:3, :3].T))
        self._ang_step_rad /= per_tick
        self._T_target = T

    def set_admittance(self, enabled: bool, *, force_n: float = 14.0) -> None:
        """Switch admittance control along probe z (Eqs. 19–20) towards `force_n`.

        Raises:
            CommandError: a non-finite or negative force, or one above 40 N.
        """
        if not (math.isfinite(force_n) and 0.0 <= force_n <= 40.0):
            raise CommandError(f"admittance force {force_n} N must be finite and in [0, 40] N")
        self._admittance.force_n = float(force_n)
        if bool(enabled) != self._admittance_on:
            # F_ref ramps from the force now (the force-rate limit); no jump either way
            self._admittance.reset(float(self._wrench_filtered[2]) if enabled else None)
            self._adm_offset_m = 0.0
            self._rebase_pending = False
            self._follow_surface = False
            self._surface.reset()
            self._p_nom = self._T_ref[:3, 3].copy()
        self._admittance_on = bool(enabled)

    def rebase_admittance(self) -> None:
        """Stop following the targets' heights: they come from another source now.

        Called where the targets' height source changes (the S1 → S2 switch: S1's skin heights
        from the point cloud give way to S2's enBIP predictions of the demos' pressed heights,
        ≈ 11 mm deeper; pressing there at once hit the force ceiling within three ticks) and
        by hand guiding before every command (the gizmo's height is not the skin's). With
        `AdmittanceConfig.surface_slope` (default) every later command keeps only its move
        across the probe axis, and the move along it follows the skin's tangent plane fitted
        to the recent pressed positions (`sim.admittance.SurfaceSlope`), until admittance is
        switched off. Without it, the along-axis step to the *next* target is absorbed into
        the offset s once (the reference does not jump) and later targets' heights are
        feed-forward again. No effect when admittance is off or with the paper's `"held"`
        reading, which ignores target heights.
        """
        self._rebase_pending = True

    def stop(self) -> None:
        """Hold the current reference pose: drop the target and switch admittance off."""
        self._T_target = self._T_ref.copy()
        self._p_nom = self._T_ref[:3, 3].copy()
        self._admittance_on = False
        self._admittance.reset()
        self._adm_offset_m = 0.0
        self._rebase_pending = False
        self._follow_surface = False
        self._surface.reset()

    # ---- extras for the studio and for evaluation (not part of the Protocol) -------------
    @property
    def admittance_enabled(self) -> bool:
        """Whether admittance control is on."""
        return self._admittance_on

    @property
    def ultrasound_enabled(self) -> bool:
        """Whether ticks carry simulated B-mode frames (`sim.ultrasound` importable and on)."""
        return self._us is not None

    @property
    def target_pose(self) -> np.ndarray:
        """(4, 4) the current target T_base_probe."""
        return self._T_target.copy()

    @property
    def T_base_camera_truth(self) -> np.ndarray:
        """(4, 4) ground-truth camera pose (OpenCV axes); evaluation only, never the policy."""
        return self._camera.T_base_camera.copy()

    @property
    def contact(self) -> ContactState:
        """The true (noise-free) skin reaction at the last physics substep."""
        return self._contact_state

    @property
    def client(self) -> int:
        """The pybullet client id (for the thread that built the rig)."""
        return self._client

    def close(self) -> None:
        """Disconnect pybullet."""
        if self._client >= 0 and pb.isConnected(self._client):
            pb.disconnect(self._client)
        self._client = -1

    def __enter__(self) -> SimRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- internals -----------------------------------------------------------------------
    def _own_thread(self) -> None:
        if threading.get_ident() != self._thread:
            raise SimError(
                "SimRig is bound to the thread that built it (pybullet is not "
                "thread-safe); call it from that thread"
            )
        if self._client < 0:
            raise SimError("SimRig is closed; build a new one")

    def _servo_steps_in_next_tick(self) -> int:
        t_next = (self._n_tick + 1) / self.servo.tick_rate_hz
        return math.floor(t_next / self._dt_servo + 1e-9) - self._n_servo

    def _probe_pose_actual(self) -> np.ndarray:
        return link_pose(self._client, self._robot.body, self._robot.probe_link)

    def servo_step(self) -> None:
        """One 125 Hz servo step: sensor, Kalman filter, admittance, reference, IK, physics."""
        dt = self._dt_servo
        self._wrench_raw = self._ft.read(self._contact_state.wrench_probe)
        self._wrench_filtered = self._kalman.update(self._wrench_raw, dt_s=dt)
        # Cartesian reference: the nominal point steps towards the target at bounded speed
        R_ref = _rotation_step(
            self._T_ref[:3, :3],
            self._T_target[:3, :3],
            min(self.servo.max_angular_speed_rad_s * dt, max(self._ang_step_rad, 1e-6)),
        )
        held = self._admittance_on and self._admittance.config.z_reference == "held"
        if held:
            self._p_nom[2] = self._T_ref[2, 3]  # Eq. (20): z_t, the height reached so far
        d = self._T_target[:3, 3] - self._p_nom
        if held:
            d[2] = 0.0
        dist = norm(d)
        step_max = min(self.servo.max_linear_speed_m_s * dt, max(self._lin_step_m, 1e-6))
        self._p_nom = self._p_nom + (d if dist <= step_max else d * (step_max / dist))
        p = self._p_nom.copy()
        if self._admittance_on:
            v = self._admittance.step(float(self._wrench_filtered[2]), dt_s=dt)
            if held:
                p += R_ref[:, 2] * v * dt  # Eq. (20)
            else:
                # While the nominal point is itself still travelling into the body towards a
                # deeper target, the offset must not press in as well: both add up (the demo
                # recorder's approach from 4 cm above with admittance on peaked at 20.3 N
                # without this, 14.7 N with it).
                ahead = float((self._T_target[:3, 3] - self._p_nom) @ R_ref[:, 2])
                if v < 0.0 or ahead < FEED_FORWARD_ARRIVED_M:
                    self._adm_offset_m += v * dt
                p += R_ref[:, 2] * self._adm_offset_m
        # the admittance may push, but never out of the workspace box (e.g. through the bed)
        p = np.clip(p, self.servo.workspace_min_m, self.servo.workspace_max_m)
        T_ref = np.eye(4)
        T_ref[:3, :3] = R_ref
        T_ref[:3, 3] = p
        q_des = self._ik.refine(T_ref, self._q_cmd, iters=3)
        q_prev = self._q_cmd
        q_cmd = q_prev + np.clip(q_des - q_prev, -self._joint_step_max, self._joint_step_max)
        self._q_cmd = q_cmd
        self._T_ref = T_ref
        # physics substeps: motors track the interpolated command; the skin pushes back
        body, joints, client = self._robot.body, self._robot.joints, self._client
        dt_sub = dt / self._substeps
        q_dot = ((q_cmd - q_prev) / dt).tolist()
        for k in range(1, self._substeps + 1):
            q_k = q_prev + (q_cmd - q_prev) * (k / self._substeps)
            pb.setJointMotorControlArray(
                body,
                joints,
                pb.POSITION_CONTROL,
                targetPositions=q_k.tolist(),
                targetVelocities=q_dot,
                forces=EFFORT_LIMITS_NM.tolist(),
                positionGains=[0.5] * 6,
                velocityGains=[1.0] * 6,
                physicsClientId=client,
            )
            state = self._contact_state
            if state.in_contact:
                pb.applyExternalForce(
                    body,
                    self._robot.probe_link,
                    state.force_base.tolist(),
                    state.point_base.tolist(),
                    pb.WORLD_FRAME,
                    physicsClientId=client,
                )
            pb.stepSimulation(physicsClientId=client)
            self._contact_state = self._contact.evaluate(self._probe_pose_actual(), dt_s=dt_sub)
        self._n_servo += 1

    def _make_observation(self) -> SimObservation:
        client, body = self._client, self._robot.body
        states = pb.getJointStates(body, self._robot.joints, physicsClientId=client)
        q = np.array([s[0] for s in states])
        qd = np.array([s[1] for s in states])
        T_probe = self._probe_pose_actual()
        T_flange = link_pose(client, body, self._robot.flange_link)
        contact = self._contact_state
        image = np.zeros(US_SHAPE, np.uint8)
        mask = np.zeros(US_SHAPE, bool)
        coupled = contact.coupled_fraction
        if self._us is not None:
            frame = self._us.frame(T_probe, t_s=self.t_s)
            image, mask = np.asarray(frame.image), np.asarray(frame.liver_mask, dtype=bool)
            coupled = float(frame.coupled_fraction)
        return SimObservation(
            t_s=self.t_s,
            T_base_probe=T_probe,
            T_base_flange=T_flange,
            wrench_raw=self._wrench_raw.copy(),
            wrench_filtered=self._wrench_filtered.copy(),
            joint_positions=q,
            joint_velocities=qd,
            ultrasound=image,
            in_contact=contact.in_contact,
            liver_mask_truth=mask,
            coupled_fraction=coupled,
        )
