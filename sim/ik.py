"""Inverse kinematics of the UR3 probe frame P: seeded damped least squares with a rest pose.

The solver works on the official DH kinematics (`sim.ur3.dh_forward_kinematics`, which the
tests check against the pybullet model) and its geometric Jacobian, so it never disturbs the
pybullet state. Each iteration is a damped least-squares step on the 6-D pose error plus a
null-space pull towards the rest pose; joints are kept within their limits. When the seed does
not converge the solver restarts from the rest pose and then from seeded random configurations;
when nothing converges it raises `UnreachableError` and nothing moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.errors import UnreachableError
from sim.linalg import cross3, norm
from sim.ur3 import (
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    REST_JOINTS_RAD,
    T_flange_probe,
    dh_frames,
)


@dataclass(frozen=True)
class IKConfig:
    """Tolerances and effort of the IK solver."""

    pos_tol_m: float = 1e-4
    rot_tol_rad: float = math.radians(0.05)
    max_iters: int = 60
    damping: float = 1e-3  # lambda^2 of the damped pseudo-inverse
    null_gain: float = 0.05  # pull towards the rest pose per iteration
    max_step_rad: float = 0.4  # per-iteration joint step bound
    restarts: int = 12


def so3_log(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector of a rotation matrix (axis * angle), robust near 0 and pi."""
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(angle) axis
    # atan2(sin, cos), not acos(cos): acos is ill-conditioned near 0 and near pi
    angle = math.atan2(0.5 * norm(v), (float(np.trace(R)) - 1.0) / 2.0)
    if angle < 1e-7:
        return v / 2.0
    if angle > math.pi - 1e-4:
        # axis from the symmetric part: R = 2 a a^T - I at angle pi
        A = (R + np.eye(3)) / 2.0
        axis = A[:, int(np.argmax(np.diag(A)))]
        axis = axis / norm(axis)
        if axis @ v < 0:
            axis = -axis
        return axis * angle
    return v * (angle / (2.0 * math.sin(angle)))


def pose_error(T_target: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """Position error (m) and rotation angle error (rad) between two poses."""
    dp = norm(T_target[:3, 3] - T[:3, 3])
    dr = norm(so3_log(T_target[:3, :3] @ T[:3, :3].T))
    return dp, dr


def fk_frames(q: np.ndarray) -> list[np.ndarray]:
    """The 7 DH frames T_0 (base) ... T_6 (flange) for joints q (6,)."""
    return dh_frames(q)


def probe_pose(q: np.ndarray) -> np.ndarray:
    """(4, 4) T_base_probe for joints q (6,)."""
    return fk_frames(np.asarray(q, dtype=float))[-1] @ T_flange_probe


def probe_jacobian(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_base_probe and its (6, 6) geometric Jacobian [v; omega] in the base frame."""
    frames = fk_frames(np.asarray(q, dtype=float))
    T = frames[-1] @ T_flange_probe
    p = T[:3, 3]
    F = np.stack(frames[:6])  # (6, 4, 4)
    z, r = F[:, :3, 2], p - F[:, :3, 3]  # joint axes and lever arms, (6, 3) each
    J = np.empty((6, 6))
    J[:3] = cross3(z, r).T
    J[3:] = z.T
    return T, J


def wrap_near(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Shift each joint by multiples of 2 pi to lie nearest q_ref, staying within limits."""
    out = q_ref + (np.asarray(q) - q_ref + math.pi) % (2 * math.pi) - math.pi
    out = np.where(out > JOINT_UPPER_RAD, out - 2 * math.pi, out)
    return np.where(out < JOINT_LOWER_RAD, out + 2 * math.pi, out)


class IKSolver:
    """Seeded IK for the probe frame P with joint limits, rest pose and null-space preference.

    Args:
        seed: seed of the Generator that draws restart configurations.
        rest_pose: (6,) preferred joints (the null-space attractor).
        config: tolerances and effort.
    """

    def __init__(
        self,
        *,
        seed: int | np.random.Generator = 0,
        rest_pose: np.ndarray = REST_JOINTS_RAD,
        config: IKConfig = IKConfig(),
    ) -> None:
        self.rng = np.random.default_rng(seed)
        self.rest_pose = np.asarray(rest_pose, dtype=float).copy()
        self.config = config

    def refine(self, T_target: np.ndarray, q_seed: np.ndarray, *, iters: int) -> np.ndarray:
        """Run up to `iters` DLS iterations from q_seed; returns the last joints (6,)."""
        cfg = self.config
        q = np.asarray(q_seed, dtype=float).copy()
        for _ in range(iters):
            T, J = probe_jacobian(q)
            e = np.concatenate(
                [T_target[:3, 3] - T[:3, 3], so3_log(T_target[:3, :3] @ T[:3, :3].T)]
            )
            if norm(e[:3]) < cfg.pos_tol_m * 0.1 and norm(e[3:]) < (cfg.rot_tol_rad * 0.1):
                break
            JJt = J @ J.T + cfg.damping * np.eye(6)
            J_pinv = J.T @ np.linalg.solve(JJt, np.eye(6))
            dq = J_pinv @ e
            # exact projector: a damped one would leak the rest-pose pull into the task
            null = np.eye(6) - np.linalg.pinv(J, rcond=1e-3) @ J
            dq += null @ (cfg.null_gain * (self.rest_pose - q))
            step = np.max(np.abs(dq))
            if step > cfg.max_step_rad:
                dq *= cfg.max_step_rad / step
            q = np.clip(q + dq, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        return q

    def converged(self, T_target: np.ndarray, q: np.ndarray) -> bool:
        """Whether joints q put P on T_target within the configured tolerances."""
        dp, dr = pose_error(T_target, probe_pose(q))
        return dp <= self.config.pos_tol_m and dr <= self.config.rot_tol_rad

    def solve(self, T_base_probe: np.ndarray, *, q_seed: np.ndarray) -> np.ndarray:
        """Joints (6,) that put the probe frame P on T_base_probe.

        Tries the seed first, then the rest pose, then seeded random restarts; of the converged
        solutions the first one found is returned, wrapped to lie nearest the seed.

        Raises:
            UnreachableError: no configuration within the joint limits reaches the pose.
        """
        T_target = np.asarray(T_base_probe, dtype=float)
        q_seed = np.asarray(q_seed, dtype=float)
        cfg = self.config
        seeds = [q_seed, self.rest_pose]
        for _ in range(cfg.restarts):
            seeds.append(self.rest_pose + self.rng.uniform(-1.2, 1.2, size=6))
        best_err = (math.inf, math.inf)
        for start in seeds:
            q = self.refine(T_target, start, iters=cfg.max_iters)
            if self.converged(T_target, q):
                return wrap_near(q, q_seed)
            err = pose_error(T_target, probe_pose(q))
            if err[0] < best_err[0]:
                best_err = err
        p = np.round(T_target[:3, 3], 3).tolist()
        raise UnreachableError(
            f"probe pose at {p} m is beyond the UR3's reach (best IK residual "
            f"{best_err[0] * 1e3:.1f} mm, {math.degrees(best_err[1]):.1f}°); the arm did not "
            "move — command a pose closer to the base or with a less extreme tilt"
        )
