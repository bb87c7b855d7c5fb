"""A tiny kinematic rig for testing the scan policy without a simulator.

Flat skin at base z = 0 over a rectangle (the bed 20 cm lower elsewhere), three ArUco landmarks
on it, a camera straight above, a probe that moves at most 5 mm per tick towards its target, an
admittance law along the probe axis like the simulator's (target base z ignored while it is on),
a linear skin spring, and an "ultrasound" frame in which the liver is a bright ellipse that
appears and grows as the probe moves cranially (base +x). Faults can be injected.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from learner.enbip import EnBIP
from learner.frames import phantom_frame, to_phantom_frame
from learner.image_state import image_state
from learner.manifold import log_map, quat_from_matrix, riemannian_mean
from learner.scan import ScanModel

NAVEL = np.array([0.0, 0.0, 0.0])
LEFT = np.array([0.27, 0.10, 0.0])
RIGHT = np.array([0.27, -0.10, 0.0])
SKIN_X = (-0.06, 0.36)
SKIN_Y = (-0.16, 0.16)
BED_Z = -0.20
STIFFNESS = 1500.0  # N/m
R_DOWN = np.diag([1.0, -1.0, -1.0])  # probe z pointing down
EYE = np.array([0.13, 0.0, 0.7])
R_BASE_CAM = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
K_CAM = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
LIVER_START_X = 0.10


def T_base_camera() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_BASE_CAM
    T[:3, 3] = EYE
    return T


def liver_mask(T_base_probe: np.ndarray) -> np.ndarray:
    """The liver as the probe sees it: an ellipse growing with base x, moving with base y."""
    x, y = T_base_probe[0, 3], T_base_probe[1, 3]
    r = float(np.clip((x - LIVER_START_X) * 1500.0, 0.0, 90.0))
    mask = np.zeros((256, 256), np.uint8)
    if r >= 2.0:
        yaw = float(np.degrees(np.arctan2(T_base_probe[1, 0], T_base_probe[0, 0])))
        centre = (round(128 - 2000 * y), 100)
        cv2.ellipse(mask, centre, (round(r), round(0.6 * r)), 3 * yaw, 0, 360, 1, -1)
    return mask.astype(bool)


@dataclass
class Obs:
    t_s: float
    T_base_probe: np.ndarray
    T_base_flange: np.ndarray
    wrench_raw: np.ndarray
    wrench_filtered: np.ndarray
    joint_positions: np.ndarray = field(default_factory=lambda: np.zeros(6))
    joint_velocities: np.ndarray = field(default_factory=lambda: np.zeros(6))
    ultrasound: np.ndarray = field(default_factory=lambda: np.zeros((256, 256), np.uint8))
    in_contact: bool = False


@dataclass
class Frame:
    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray


def _marker_image(marker_id: int) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img = cv2.aruco.generateImageMarker(d, marker_id, 120)
    return cv2.copyMakeBorder(img, 30, 30, 30, 30, cv2.BORDER_CONSTANT, value=255)


def project(p_base: np.ndarray) -> np.ndarray:
    pc = R_BASE_CAM.T @ (np.asarray(p_base) - EYE)
    return np.array([K_CAM[0, 0] * pc[0] / pc[2] + K_CAM[0, 2], K_CAM[1, 1] * pc[1] / pc[2] + 240])


class FakeRig:
    """Satisfies `learner.rig.Rig`; faults are switched on with the attributes below."""

    def __init__(self, *, seed: int = 0, hidden_markers: tuple[int, ...] = ()) -> None:
        self.rng = np.random.default_rng(seed)
        self.hidden_markers = hidden_markers
        self.T = np.eye(4)
        self.T[:3, :3] = R_DOWN
        self.T[:3, 3] = [0.05, 0.0, 0.15]
        self.target = self.T.copy()
        self.admittance = False
        self.force_d = 14.0
        self.v = 0.0
        self.t = 0.0
        self.force = 0.0
        self.skin_drop_m = 0.0  # lower the skin (lost contact)
        self.extra_force_n = 0.0  # added to the force while in contact (a hard obstacle)
        self.depth_hole_x: tuple[float, float] | None = None  # no depth over this base-x band
        self.reach_max_x = 1.0  # targets beyond this base x are "unreachable"
        self.commands: list[np.ndarray] = []
        self._obs = self._make_obs()

    # -- world -----------------------------------------------------------------------------
    def surface_z(self, x: float, y: float) -> float:
        on = SKIN_X[0] <= x <= SKIN_X[1] and SKIN_Y[0] <= y <= SKIN_Y[1]
        return (0.0 - self.skin_drop_m) if on else BED_Z

    def _make_obs(self) -> Obs:
        z_s = self.surface_z(self.T[0, 3], self.T[1, 3])
        depth = z_s - self.T[2, 3]
        in_contact = depth > 1e-4
        self.force = STIFFNESS * max(depth, 0.0) + (self.extra_force_n if in_contact else 0.0)
        us = np.zeros((256, 256), np.uint8)
        if in_contact:
            us[:] = 60
            us[liver_mask(self.T)] = 200
        w = np.array([0.0, 0.0, self.force, 0.0, 0.0, 0.0])
        return Obs(
            t_s=self.t,
            T_base_probe=self.T.copy(),
            T_base_flange=self.T.copy(),
            wrench_raw=w + self.rng.normal(0, 0.2, 6),
            wrench_filtered=w,
            ultrasound=us,
            in_contact=in_contact,
        )

    # -- Protocol --------------------------------------------------------------------------
    def observe(self) -> Obs:
        return self._obs

    def tick(self) -> Obs:
        dt = 1 / 125
        for _ in range(6):
            d = self.target[:3, 3] - self.T[:3, 3]
            if self.admittance:
                d[2] = 0.0
            n = np.linalg.norm(d)
            step = 0.1 * dt
            self.T[:3, 3] += d if n <= step else d * step / n
            self.T[:3, :3] = self.target[:3, :3]
            if self.admittance:
                z_s = self.surface_z(self.T[0, 3], self.T[1, 3])
                pen = z_s - self.T[2, 3]
                f = STIFFNESS * max(pen, 0.0) + (self.extra_force_n if pen > 1e-4 else 0.0)
                self.v += dt / 2.5 * (self.force_d - f - 500.0 * self.v)
                self.v = float(np.clip(self.v, -0.05, 0.05))
                self.T[:3, 3] += self.T[:3, 2] * self.v * dt
        self.t += 0.05
        self._obs = self._make_obs()
        return self._obs

    def rgbd(self) -> Frame:
        h, w = 480, 640
        v, u = np.mgrid[0:h, 0:w]
        xb = EYE[0] + (u - 320) / 600.0 * EYE[2]
        yb = EYE[1] - (v - 240) / 600.0 * EYE[2]
        on = (xb >= SKIN_X[0]) & (xb <= SKIN_X[1]) & (yb >= SKIN_Y[0]) & (yb <= SKIN_Y[1])
        depth = np.where(on, EYE[2] - 0.0, EYE[2] - BED_Z).astype(np.float32)
        depth += self.rng.normal(0, 0.001, depth.shape).astype(np.float32)
        if self.depth_hole_x is not None:
            depth[(xb > self.depth_hole_x[0]) & (xb < self.depth_hole_x[1])] = np.nan
        rgb = np.where(on[..., None], np.uint8(210), np.uint8(120)).astype(np.uint8)
        rgb = np.repeat(rgb[..., :1], 3, axis=2).copy()
        for mid, centre in ((0, NAVEL), (1, LEFT), (2, RIGHT)):
            if mid in self.hidden_markers:
                continue
            img = _marker_image(mid)
            half = 0.02 * 180 / 120  # printed label including the white border
            # marker x along base +x (image right), marker y along base +y (image up)
            offsets = np.array(
                [[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]]
            )
            corners = centre + offsets
            dst = np.array([project(c) for c in corners], np.float32)
            src = np.array([[0, 0], [180, 0], [180, 180], [0, 180]], np.float32)
            M = cv2.getPerspectiveTransform(src, dst)
            warped = cv2.warpPerspective(img, M, (w, h), borderValue=0)
            cover = cv2.warpPerspective(np.full_like(img, 255), M, (w, h), borderValue=0) > 0
            rgb[cover] = warped[cover][:, None]
        return Frame(rgb=rgb, depth_m=depth, K=K_CAM.copy())

    def command_pose(self, T_base_probe: np.ndarray) -> None:
        T = np.asarray(T_base_probe, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("malformed pose")
        if T[0, 3] > self.reach_max_x:
            raise RuntimeError(f"target x {T[0, 3]:.3f} beyond reach")
        self.commands.append(T.copy())
        self.target = T.copy()

    def set_admittance(self, enabled: bool, *, force_n: float = 14.0) -> None:
        if enabled and not self.admittance:
            self.v = 0.0
        self.admittance = enabled
        self.force_d = force_n

    def stop(self) -> None:
        self.target = self.T.copy()
        self.admittance = False
        self.v = 0.0


def T_base_W() -> np.ndarray:
    return phantom_frame(NAVEL, LEFT, RIGHT)


def make_demos(n: int = 8, *, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Scripted demos in W: (list of (T_i, 12) states, q_r (4,), xi_r (6,))."""
    rng = np.random.default_rng(seed)
    TW = T_base_W()
    depth = 14.0 / STIFFNESS
    raw = []
    for _ in range(n):
        T_len = int(rng.integers(60, 80))
        s = np.linspace(0, 1, T_len)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5  # minimum jerk
        x0 = 0.112 + rng.normal(0, 0.001)
        poses = np.tile(np.eye(4), (T_len, 1, 1))
        for k, sk in enumerate(s):
            yaw = np.radians(8.0) * sk
            c, sn = np.cos(yaw), np.sin(yaw)
            Rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
            poses[k, :3, :3] = Rz @ R_DOWN
            poses[k, :3, 3] = [x0 + 0.05 * sk, -0.01 * sk, -depth]
        xi = np.array([image_state(liver_mask(P)) for P in poses])
        raw.append((xi, to_phantom_frame(poses, TW)))
    q0 = np.array([quat_from_matrix(TWp[0, :3, :3]) for _, TWp in raw])
    q_r = riemannian_mean(q0)
    xi_r = np.mean([xi[0] for xi, _ in raw], axis=0)
    demos = []
    for xi, TWp in raw:
        zeta = log_map(quat_from_matrix(TWp[:, :3, :3]), q_r)
        demos.append(np.concatenate([xi, TWp[:, :3, 3], zeta], axis=1))
    return demos, q_r, xi_r


def make_model(n: int = 8, *, seed: int = 0) -> ScanModel:
    demos, q_r, xi_r = make_demos(n, seed=seed)
    enbip = EnBIP.fit(
        demos,
        n_basis=10,
        metadata={"q_r_wxyz": q_r.tolist(), "xi_r": xi_r.tolist(), "body": "flange"},
    )
    return ScanModel.from_enbip(enbip)


def segment(frame: np.ndarray) -> np.ndarray:
    return np.asarray(frame) > 128
