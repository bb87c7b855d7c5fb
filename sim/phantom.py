"""The abdominal phantom: placements, skin surface and landmarks (DESIGN.md §3).

Phantom frame F: origin on the bed top directly beneath the navel, x cranial (towards the
head), y towards the patient's left, z anterior (up). The patient lies supine.

This first version holds the skin and the three ArUco landmarks; the internal anatomy
(label fields, standard plane) is added by `sim.anatomy`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.errors import PlacementError

BED_TOP_Z_BASE_M = -0.25  # bed top in the robot base frame (the UR3 stands on a pedestal)
MARKER_IDS: dict[str, int] = {"navel": 0, "left_nipple": 1, "right_nipple": 2}
MARKER_SIDE_M = 0.04  # printed ArUco side, cv2.aruco.DICT_4X4_50


@dataclass(frozen=True)
class Placement:
    """Where the phantom lies on the bed: its origin and yaw in the robot base frame."""

    x_m: float
    y_m: float
    yaw_deg: float
    name: str = "custom"

    def T_base_phantom(self) -> np.ndarray:
        """(4, 4) pose of the phantom frame in the base frame."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = [self.x_m, self.y_m, BED_TOP_Z_BASE_M]
        return T


# A: where demonstrations are recorded (the arm beside the patient's right flank).
# B: untaught, shifted 5.7 cm and rotated 12 degrees.
PLACEMENTS: dict[str, Placement] = {
    "A": Placement(-0.12, 0.30, 0.0, "A"),
    "B": Placement(-0.08, 0.34, 12.0, "B"),
}


def parse_placement(text: str | Placement) -> Placement:
    """`A`, `B` or explicit `x_m,y_m,yaw_deg` (phantom origin in the base frame).

    Raises:
        PlacementError: for anything else, naming what is accepted.
    """
    if isinstance(text, Placement):
        return text
    key = str(text).strip()
    if key.upper() in PLACEMENTS:
        return PLACEMENTS[key.upper()]
    parts = key.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        x_m, y_m, yaw_deg = (float(p) for p in parts)
    except ValueError:
        raise PlacementError(
            f"unknown phantom placement {text!r}: use 'A', 'B' or 'x_m,y_m,yaw_deg' "
            "(e.g. '-0.10,0.32,8')"
        ) from None
    values = (x_m, y_m, yaw_deg)
    if not all(math.isfinite(v) for v in values):
        raise PlacementError(f"phantom placement {text!r} has a non-finite value")
    if math.hypot(x_m, y_m) > 0.8 or abs(yaw_deg) > 90.0:
        raise PlacementError(
            f"phantom placement {text!r} is off the bed: keep the origin within 0.8 m of the "
            "robot base and |yaw| <= 90 degrees"
        )
    return Placement(x_m, y_m, yaw_deg, key)


@dataclass(frozen=True)
class SkinShape:
    """Analytic skin: a flattened elliptic cylinder along x whose height grows cranially."""

    x_min_m: float = -0.16  # pubic end
    x_max_m: float = 0.36  # chest end
    half_width_m: float = 0.17
    height_navel_m: float = 0.19  # skin above the bed at the navel
    height_chest_m: float = 0.215
    exponent: float = 2.6  # > 2 flattens the anterior abdominal wall


class Phantom:
    """The phantom placed on the bed, scaled about its origin.

    Args:
        placement: `A`, `B`, `x_m,y_m,yaw_deg` or a Placement.
        scale: patient scale factor (1 = standard adult).
    """

    def __init__(self, placement: str | Placement = "A", *, scale: float = 1.0) -> None:
        if not (0.7 <= scale <= 1.3):
            raise PlacementError(f"patient scale {scale} outside [0.7, 1.3]")
        self.placement = parse_placement(placement)
        self.scale = float(scale)
        self.shape = SkinShape()
        self.T_base_phantom = self.placement.T_base_phantom()
        self.T_phantom_base = np.linalg.inv(self.T_base_phantom)

    # ---- skin in the phantom frame -------------------------------------------------------
    def skin_height_phantom(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Skin height z (m, phantom frame) above (x, y); 0 (the bed) outside the body."""
        sh = self.shape
        xs = np.asarray(x, dtype=float) / self.scale
        ys = np.asarray(y, dtype=float) / self.scale
        u = np.clip((xs - 0.0) / 0.25, 0.0, 1.0)
        height = sh.height_navel_m + (sh.height_chest_m - sh.height_navel_m) * u * u * (3 - 2 * u)
        r = np.clip(np.abs(ys) / sh.half_width_m, 0.0, 1.0)
        profile = (1.0 - r**sh.exponent) ** (1.0 / sh.exponent)
        inside = (xs >= sh.x_min_m) & (xs <= sh.x_max_m)
        return np.where(inside, height * profile * self.scale, 0.0)

    def skin_normal_phantom(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(..., 3) outward unit normal of the skin (phantom frame), by central differences."""
        h = 1e-4
        dzdx = (self.skin_height_phantom(x + h, y) - self.skin_height_phantom(x - h, y)) / (2 * h)
        dzdy = (self.skin_height_phantom(x, y + h) - self.skin_height_phantom(x, y - h)) / (2 * h)
        n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    # ---- skin in the base frame ----------------------------------------------------------
    def skin_surface_base(self, xy_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Skin point height and outward normal beneath base-frame (x, y) points.

        Args:
            xy_base: (..., 2) points in the base frame.

        Returns:
            z_base (...,) and normal_base (..., 3).
        """
        xy = np.asarray(xy_base, dtype=float)
        R, t = self.T_phantom_base[:3, :3], self.T_phantom_base[:3, 3]
        xy_ph = xy @ R[:2, :2].T + t[:2]
        z_ph = self.skin_height_phantom(xy_ph[..., 0], xy_ph[..., 1])
        n_ph = self.skin_normal_phantom(xy_ph[..., 0], xy_ph[..., 1])
        return z_ph + self.T_base_phantom[2, 3], n_ph @ self.T_base_phantom[:3, :3].T

    def skin_point_base(self, x_ph: float, y_ph: float) -> np.ndarray:
        """(3,) base-frame skin point above phantom-frame (x, y)."""
        z = float(self.skin_height_phantom(np.array(x_ph), np.array(y_ph)))
        return (self.T_base_phantom @ np.array([x_ph, y_ph, z, 1.0]))[:3]

    def markers_phantom_xy(self) -> dict[str, tuple[float, float]]:
        """Landmark (x, y) in the phantom frame: navel, left and right nipple."""
        s = self.scale
        return {"navel": (0.0, 0.0), "left_nipple": (0.27 * s, 0.10 * s),
                "right_nipple": (0.27 * s, -0.10 * s)}

    def markers_base(self) -> dict[str, np.ndarray]:
        """(3,) base-frame marker centres on the skin, keyed navel/left_nipple/right_nipple."""
        return {k: self.skin_point_base(x, y) for k, (x, y) in self.markers_phantom_xy().items()}

    def skin_mesh_phantom(self, *, nx: int = 60, ny: int = 40) -> tuple[np.ndarray, np.ndarray]:
        """Closed triangle mesh of the body (phantom frame) for pybullet.

        Returns:
            vertices (V, 3) and faces (F, 3) int, counter-clockwise seen from outside.
        """
        sh = self.shape
        xs = np.linspace(sh.x_min_m, sh.x_max_m, nx) * self.scale
        ys = np.linspace(-sh.half_width_m, sh.half_width_m, ny) * self.scale
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        Z = self.skin_height_phantom(X, Y)
        top = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
        bottom = np.stack([X, Y, np.zeros_like(Z)], axis=-1).reshape(-1, 3)
        vertices = np.concatenate([top, bottom])
        n_top = nx * ny
        idx = np.arange(n_top).reshape(nx, ny)
        faces = []
        a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        faces.append(np.stack([a, b, c], -1).reshape(-1, 3))
        faces.append(np.stack([a, c, d], -1).reshape(-1, 3))
        faces.append(np.stack([a, c, b], -1).reshape(-1, 3) + n_top)
        faces.append(np.stack([a, d, c], -1).reshape(-1, 3) + n_top)
        # side walls along the boundary ring
        ring = np.concatenate([idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]])
        r0, r1 = ring, np.roll(ring, -1)
        faces.append(np.stack([r0, r0 + n_top, r1 + n_top], -1))
        faces.append(np.stack([r0, r1 + n_top, r1], -1))
        return vertices, np.concatenate(faces).astype(np.int32)
