"""The RGB-D camera fixed above the bed (eye-to-hand), rendered by pybullet's TINY renderer.

Frames follow OpenCV: camera x right, y down, z along the optical axis; depth is the distance
along z. The camera pose is known only to the simulator; code outside `sim` estimates it by
hand-eye calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb


@dataclass(frozen=True)
class CameraConfig:
    """A RealSense-D435-like colour + aligned depth stream."""

    width: int = 640
    height: int = 480
    fov_y_deg: float = 45.0
    near_m: float = 0.1
    far_m: float = 2.5
    eye_base: tuple[float, float, float] = (0.02, 0.52, 0.62)
    target_base: tuple[float, float, float] = (0.02, 0.31, -0.06)
    up_base: tuple[float, float, float] = (1.0, 0.0, 0.0)  # image up = patient's head
    colour_sigma: float = 2.0  # uint8 levels
    depth_sigma_m: float = 0.001  # plus depth_sigma_quad * z^2
    depth_sigma_quad: float = 0.002


@dataclass(frozen=True)
class SimRGBDFrame:
    """One RGB-D frame (satisfies `learner.rig.RGBDFrame`)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, NaN where nothing is seen
    K: np.ndarray = field(repr=False)  # (3, 3)


def intrinsics(config: CameraConfig) -> np.ndarray:
    """(3, 3) pinhole K (square pixels, centred; OpenCV's pixel-centre-at-integer convention)."""
    f = config.height / 2.0 / math.tan(math.radians(config.fov_y_deg) / 2.0)
    cx, cy = (config.width - 1) / 2.0, (config.height - 1) / 2.0
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def camera_pose(config: CameraConfig) -> np.ndarray:
    """(4, 4) T_base_camera (OpenCV axes) of the configured camera."""
    eye, target, up = (
        np.asarray(v, dtype=float) for v in (config.eye_base, config.target_base, config.up_base)
    )
    z = target - eye
    z /= np.linalg.norm(z)
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    T[:3, 3] = eye
    return T


def point_cloud(
    depth_m: np.ndarray, K: np.ndarray, *, rgb: np.ndarray | None = None, stride: int = 1
) -> tuple[np.ndarray, np.ndarray | None]:
    """Back-project a depth image into camera-frame points.

    Args:
        depth_m: (H, W) depth along the optical axis, NaN where invalid.
        K: (3, 3) intrinsics.
        rgb: optional (H, W, 3) colours to carry along.
        stride: keep every stride-th pixel in each direction.

    Returns:
        points (N, 3) in the camera frame and colours (N, 3) uint8 or None.
    """
    d = np.asarray(depth_m)[::stride, ::stride]
    v, u = np.mgrid[0 : depth_m.shape[0] : stride, 0 : depth_m.shape[1] : stride]
    ok = np.isfinite(d)
    z = d[ok].astype(float)
    x = (u[ok] - K[0, 2]) * z / K[0, 0]
    y = (v[ok] - K[1, 2]) * z / K[1, 1]
    colours = None if rgb is None else np.asarray(rgb)[::stride, ::stride][ok]
    return np.stack([x, y, z], axis=-1), colours


class RGBDCamera:
    """Renders the world from the fixed camera and adds sensor noise.

    Args:
        client: pybullet client id.
        rng: noise source.
        config: intrinsics, pose and noise.
    """

    def __init__(
        self,
        client: int,
        rng: np.random.Generator,
        *,
        config: CameraConfig = CameraConfig(),
    ) -> None:
        self.client = client
        self.rng = rng
        self.config = config
        self.K = intrinsics(config)
        self.T_base_camera = camera_pose(config)
        self._view = pb.computeViewMatrix(config.eye_base, config.target_base, config.up_base)
        self._proj = pb.computeProjectionMatrixFOV(
            config.fov_y_deg, config.width / config.height, config.near_m, config.far_m
        )

    def capture(self) -> SimRGBDFrame:
        """One noisy RGB-D frame."""
        cfg = self.config
        _, _, rgba, depth_buf, _ = pb.getCameraImage(
            cfg.width,
            cfg.height,
            viewMatrix=self._view,
            projectionMatrix=self._proj,
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cfg.height, cfg.width, 4)[..., :3]
        buf = np.asarray(depth_buf, dtype=float).reshape(cfg.height, cfg.width)
        n, f = cfg.near_m, cfg.far_m
        depth = f * n / (f - (f - n) * buf)
        noisy = rgb.astype(np.float32) + self.rng.normal(0.0, cfg.colour_sigma, rgb.shape)
        sigma = cfg.depth_sigma_m + cfg.depth_sigma_quad * depth * depth
        depth = depth + self.rng.normal(0.0, 1.0, depth.shape) * sigma
        depth[buf >= 1.0 - 1e-6] = np.nan
        return SimRGBDFrame(
            rgb=np.clip(np.rint(noisy), 0, 255).astype(np.uint8),
            depth_m=depth.astype(np.float32),
            K=self.K.copy(),
        )
