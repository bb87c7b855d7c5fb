"""A pure-numpy stand-in for `sim.rig.SimRig`: kinematics without physics.

It satisfies `learner.rig.Rig` structurally, so the studio, its API tests and the studio
benchmark can run in milliseconds per tick without pybullet. Pose commands go through the same
numpy IK as the simulator (`sim.ik.IKSolver`), the probe moves towards its target at a bounded
speed, contact force follows the indentation of the analytic skin, and the "ultrasound" frame is
a cheap texture that changes with the probe position (not a B-mode simulation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.errors import CommandError
from sim.ik import IKSolver, probe_pose
from sim.phantom import Phantom
from sim.ur3 import HOME_JOINTS_RAD

TICK_DT_S = 0.05  # the 20 Hz application tick
MAX_SPEED_M_S = 0.05
SKIN_STIFFNESS_N_PER_M = 1500.0


@dataclass(frozen=True)
class FakeObservation:
    """One tick of the fake rig; field names follow `learner.rig.RigObservation`."""

    t_s: float
    T_base_probe: np.ndarray  # (4, 4)
    T_base_flange: np.ndarray  # (4, 4)
    wrench_raw: np.ndarray  # (6,)
    wrench_filtered: np.ndarray  # (6,)
    joint_positions: np.ndarray  # (6,)
    joint_velocities: np.ndarray  # (6,)
    ultrasound: np.ndarray  # (256, 256) uint8
    in_contact: bool
    liver_mask_truth: np.ndarray = field(default_factory=lambda: np.zeros((256, 256), np.uint8))
    coupled_fraction: float = 0.0


@dataclass(frozen=True)
class FakeRGBD:
    """A blank RGB-D frame."""

    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray


class FakeRig:
    """Kinematic rig: IK to a target, bounded probe speed, spring skin, texture "ultrasound".

    Args:
        placement: phantom placement (`A`, `B` or `x,y,yaw`).
        seed: seed of the IK restarts and the sensor noise.
        breathing_amplitude_mm: accepted for interface parity; ignored.
    """

    def __init__(
        self, placement: str = "A", *, seed: int = 0, breathing_amplitude_mm: float = 0.0
    ) -> None:
        self.phantom = Phantom(placement)
        self._rng = np.random.default_rng(seed)
        self._ik = IKSolver(seed=seed)
        self._q = HOME_JOINTS_RAD.copy()
        self._qd = np.zeros(6)
        self._target: np.ndarray | None = None
        self._t_s = 0.0
        self._admittance = False
        self._force_n = 14.0
        self._obs = self._observe()

    def observe(self) -> FakeObservation:
        """The latest observation without advancing time."""
        return self._obs

    def tick(self) -> FakeObservation:
        """Move one 20 Hz tick towards the target and return the new observation."""
        q_prev = self._q.copy()
        if self._target is not None:
            T_now = probe_pose(self._q)
            step = self._target[:3, 3] - T_now[:3, 3]
            dist = float(np.linalg.norm(step))
            limit = MAX_SPEED_M_S * TICK_DT_S
            T_goal = self._target.copy()
            if dist > limit:
                T_goal[:3, 3] = T_now[:3, 3] + step * (limit / dist)
            self._q = self._ik.refine(T_goal, self._q, iters=8)
        self._qd = (self._q - q_prev) / TICK_DT_S
        self._t_s += TICK_DT_S
        self._obs = self._observe()
        return self._obs

    def rgbd(self) -> FakeRGBD:
        """A grey frame with no depth (the fake rig has no camera)."""
        K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
        return FakeRGBD(
            np.full((240, 320, 3), 90, np.uint8), np.full((240, 320), np.nan, np.float32), K
        )

    def command_pose(self, T_base_probe: np.ndarray) -> None:
        """Set the target probe pose (raises on NaN or a bad shape; IK errors when unreachable)."""
        T = np.asarray(T_base_probe, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise CommandError("command_pose needs a finite (4, 4) pose")
        self._ik.solve(T, q_seed=self._q)  # raises UnreachableError; the arm does not move
        self._target = T.copy()

    def set_admittance(self, enabled: bool, *, force_n: float = 14.0) -> None:
        """Remember the admittance setting (the fake rig has no force loop)."""
        self._admittance = bool(enabled)
        self._force_n = float(force_n)

    def stop(self) -> None:
        """Hold the current pose and drop any pending target."""
        self._target = None
        self._qd = np.zeros(6)

    def _observe(self) -> FakeObservation:
        T_probe = probe_pose(self._q)
        tip = T_probe[:3, 3]
        z_skin, _ = self.phantom.skin_surface_base(tip[None, :2])
        depth_m = float(z_skin[0] - tip[2])
        in_contact = depth_m > 0.0
        force = SKIN_STIFFNESS_N_PER_M * max(depth_m, 0.0)
        wrench = np.zeros(6)
        wrench[2] = force
        noisy = wrench + self._rng.normal(0.0, 0.2, 6) * (1.0, 1.0, 1.0, 0.01, 0.01, 0.01)
        image, mask = self._image(tip, in_contact)
        T_flange = T_probe.copy()
        T_flange[:3, 3] -= T_probe[:3, 2] * 0.15
        return FakeObservation(
            t_s=self._t_s,
            T_base_probe=T_probe,
            T_base_flange=T_flange,
            wrench_raw=noisy,
            wrench_filtered=wrench,
            joint_positions=self._q.copy(),
            joint_velocities=self._qd.copy(),
            ultrasound=image,
            in_contact=in_contact,
            liver_mask_truth=mask,
            coupled_fraction=1.0 if in_contact else 0.0,
        )

    def _image(self, tip: np.ndarray, coupled: bool) -> tuple[np.ndarray, np.ndarray]:
        if not coupled:
            z = np.zeros((256, 256), np.uint8)
            return z, z
        yy, xx = np.mgrid[0:256, 0:256].astype(np.float32)
        cx = 128 + 400 * math.sin(tip[0] * 20)
        cy = 140 + 60 * math.cos(tip[1] * 20)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 40.0**2))
        image = (60 + 120 * blob + 20 * np.sin(xx * 0.3 + tip[1] * 200)).clip(0, 255)
        mask = (blob > 0.5).astype(np.uint8)
        return image.astype(np.uint8), mask
