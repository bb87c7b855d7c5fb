"""The abdominal phantom: placements, skin surface and landmarks (DESIGN.md §3).

Phantom frame F: origin on the bed top directly beneath the navel, x cranial (towards the
head), y towards the patient's left, z anterior (up). The patient lies supine.

The internal anatomy (tissue label volumes) lives in `sim.anatomy` in the *unit* frame (scale
1); a `Phantom` scales it about the origin, places it on the bed and adds respiratory motion of the
organs. The ground-truth left-lobe longitudinal standard plane is `Phantom.standard_plane_base()`:
the probe on the plane pressed in by the depth at which the skin contact model (`sim.contact`)
pushes back with the working force, so a probe held there by the admittance controller at
F_d = 14 N is exactly on it (a fixed 9 mm left every scan 2.2 mm "off" along the axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.anatomy import (
    STANDARD_PLANE_TILT_DEG,
    STANDARD_PLANE_X_M,
    STANDARD_PLANE_Y_M,
    Anatomy,
    SkinShape,
    Tissue,
    load_anatomy,
)
from sim.contact import SkinContactConfig, pressed_depth_m
from sim.errors import PlacementError, SimError

__all__ = [
    "BED_TOP_Z_BASE_M",
    "CONTACT_INDENTATION_M",
    "MARKER_IDS",
    "MARKER_SIDE_M",
    "PLACEMENTS",
    "WORKING_FORCE_N",
    "Phantom",
    "Placement",
    "SkinShape",
    "Tissue",
    "parse_placement",
]

BED_TOP_Z_BASE_M = -0.25  # bed top in the robot base frame (the UR3 stands on a pedestal)
MARKER_IDS: dict[str, int] = {"navel": 0, "left_nipple": 1, "right_nipple": 2}
MARKER_SIDE_M = 0.04  # printed ArUco side, cv2.aruco.DICT_4X4_50
WORKING_FORCE_N = 14.0  # F_d of the paper (Sec. 3.4): the force the plane is defined at
# A nominal depth for poses that need no exactness (snapshots, datasets): the contact model's
# depth at 14 N on the standard plane, rounded (tests/sim/test_phantom.py keeps them together).
# Poses that must be where the admittance holds the probe use `Phantom.pressed_pose_base`.
CONTACT_INDENTATION_M = 0.0112
SKIN_NORMAL_STEP_M = 1e-4  # central-difference step of the skin normal (phantom frame, m)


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


class Phantom:
    """The phantom placed on the bed, scaled about its origin, optionally breathing.

    Respiration moves the cavity contents (liver, vessels, gallbladder, bowel, stomach) caudally
    and slightly anteriorly by `amplitude * (1 - cos(2 pi t / period)) / 2`: at rest (end
    expiration) at t = 0, deepest inspiration at t = period / 2. Skin, wall, ribs, spine and
    aorta stay put.

    Args:
        placement: `A`, `B`, `x_m,y_m,yaw_deg` or a Placement.
        scale: patient scale factor (1 = standard adult), applied about the phantom origin.
        breathing_amplitude_mm: cranio-caudal organ excursion (0 = no breathing).
        breathing_period_s: respiratory period.

    Raises:
        PlacementError: for an unknown placement, a scale outside [0.7, 1.3] or bad breathing.
    """

    def __init__(
        self,
        placement: str | Placement = "A",
        *,
        scale: float = 1.0,
        breathing_amplitude_mm: float = 0.0,
        breathing_period_s: float = 4.0,
    ) -> None:
        if not (0.7 <= scale <= 1.3):
            raise PlacementError(f"patient scale {scale} outside [0.7, 1.3]")
        if not (0.0 <= breathing_amplitude_mm <= 40.0):
            raise PlacementError(
                f"breathing amplitude {breathing_amplitude_mm} mm outside [0, 40] mm"
            )
        if not (math.isfinite(breathing_period_s) and breathing_period_s >= 1.0):
            raise PlacementError(f"breathing period {breathing_period_s} s must be >= 1 s")
        self.placement = parse_placement(placement)
        self.scale = float(scale)
        self.breathing_amplitude_mm = float(breathing_amplitude_mm)
        self.breathing_period_s = float(breathing_period_s)
        self.shape = SkinShape()
        self.T_base_phantom = self.placement.T_base_phantom()
        self.T_phantom_base = np.linalg.inv(self.T_base_phantom)
        self._anatomy: Anatomy | None = None
        self.contact_config = SkinContactConfig()  # the rig's skin (pressed poses are its)
        self._plane_cache: dict[float, np.ndarray] = {}

    # ---- internal anatomy ----------------------------------------------------------------
    @property
    def anatomy(self) -> Anatomy:
        """The voxelised anatomy (unit frame), loaded on first use and shared by all phantoms."""
        if self._anatomy is None:
            self._anatomy = load_anatomy(None, self.shape)
        return self._anatomy

    def organ_shift_unit(self, t_s: float) -> np.ndarray:
        """(3,) displacement of the breathing organs at time t_s, in the unit frame (m)."""
        a = self.breathing_amplitude_mm * 1e-3 / self.scale
        if a == 0.0:
            return np.zeros(3)
        s = 0.5 * (1.0 - math.cos(2.0 * math.pi * float(t_s) / self.breathing_period_s))
        return np.array([-a * s, 0.0, 0.2 * a * s])

    def unit_from_base(self, points_base: np.ndarray) -> np.ndarray:
        """(..., 3) base-frame points in the unit (scale 1) phantom frame."""
        p = np.asarray(points_base, dtype=float)
        R, t = self.T_phantom_base[:3, :3], self.T_phantom_base[:3, 3]
        return (p @ R.T + t) / self.scale

    def sample_unit(
        self, points_unit: np.ndarray, t_s: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Labels (N,) and tissue coordinates (N, 3) of (N, 3) unit-frame points at time t_s.

        Tissue coordinates are where the tissue at each point sits at rest: the point itself in
        the fixed wall, the point minus the breathing shift in the moving organs. Texture that is
        sampled there (speckle) moves with the tissue.
        """
        shift = self.organ_shift_unit(t_s)
        labels, moving = self.anatomy.sample(points_unit, shift)
        if not shift.any():
            return labels, points_unit
        return labels, np.where(moving[:, None], points_unit - shift, points_unit)

    def sample_unit_axes(
        self, x: np.ndarray, y: np.ndarray, z: np.ndarray, t_s: float = 0.0
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """`sample_unit` for points given as coordinate arrays of one shape (faster)."""
        shift = self.organ_shift_unit(t_s)
        labels, moving = self.anatomy.sample_axes(x, y, z, shift)
        if not shift.any():
            return labels, (x, y, z)
        tissue = tuple(np.where(moving, c - d, c) for c, d in zip((x, y, z), shift, strict=True))
        return labels, (tissue[0], tissue[1], tissue[2])

    def labels_at_base(self, points_base: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Tissue labels (`Tissue` values, uint8) at base-frame points, breathing included.

        Args:
            points_base: (..., 3) points in the base frame.
            t_s: time for the respiratory phase.

        Returns:
            (...,) uint8 labels; AIR outside the body.
        """
        p = np.asarray(points_base, dtype=float)
        if p.shape[-1] != 3:
            raise SimError(f"points must have shape (..., 3), got {p.shape}")
        unit = self.unit_from_base(p.reshape(-1, 3))
        labels, _ = self.anatomy.sample(unit, self.organ_shift_unit(t_s))
        return labels.reshape(p.shape[:-1])

    # ---- probe poses on the skin ---------------------------------------------------------
    def probe_on_skin_base(
        self,
        x_ph: float,
        y_ph: float,
        R_base_probe: np.ndarray,
        *,
        indentation_m: float = CONTACT_INDENTATION_M,
    ) -> np.ndarray:
        """(4, 4) T_base_probe with the face centre at the skin above phantom (x, y), pressed in.

        The face centre is placed on the undeformed skin and then pushed `indentation_m` along
        the probe z axis (into the body), which is where the admittance controller holds it at
        the 14 N working force.
        """
        T = np.eye(4)
        T[:3, :3] = R_base_probe
        T[:3, 3] = self.skin_point_base(x_ph, y_ph) + indentation_m * R_base_probe[:, 2]
        return T

    def pressed_depth_m(
        self, T_on_skin: np.ndarray, *, force_n: float = WORKING_FORCE_N
    ) -> np.ndarray:
        """Depth along z_P where probe(s) (..., 4, 4) on the skin press with `force_n`.

        From the rig's skin contact model at rest (`sim.contact.pressed_depth_m`).
        """
        return pressed_depth_m(
            self.skin_surface_base, T_on_skin, force_n, config=self.contact_config
        )

    def pressed_pose_base(
        self,
        x_ph: float,
        y_ph: float,
        R_base_probe: np.ndarray,
        *,
        force_n: float = WORKING_FORCE_N,
    ) -> np.ndarray:
        """(4, 4) T_base_probe above phantom (x, y), pressed in until it pushes with `force_n`."""
        T = self.probe_on_skin_base(x_ph, y_ph, R_base_probe, indentation_m=0.0)
        T[:3, 3] += float(self.pressed_depth_m(T, force_n=force_n)) * R_base_probe[:, 2]
        return T

    def longitudinal_orientation_base(self, tilt_deg: float = 0.0) -> np.ndarray:
        """(3, 3) R_base_probe for a sagittal (longitudinal) scan, beam tilted cranially.

        x_P points cranially (+x of the phantom frame, so the head is at the right of the image,
        whose columns increase with +x_P), z_P straight down into the patient (-z), y_P = z_P x x_P
        towards the patient's right; then the probe is rocked about y_P by `tilt_deg`, which
        turns the beam towards the head.
        """
        R0 = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # columns x, y, z
        b = math.radians(tilt_deg)
        Ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
        return self.T_base_phantom[:3, :3] @ R0 @ Ry

    def standard_plane_base(
        self, *, indentation_m: float | None = None, force_n: float = WORKING_FORCE_N
    ) -> np.ndarray:
        """(4, 4) T_base_probe of the ground-truth left-lobe longitudinal standard plane.

        The probe lies sagittally just below the xiphoid, 2 cm left of the midline (through the
        left lobe and the aorta), its beam tilted 10° cranially under the xiphoid, pressed into
        the skin until it pushes back with `force_n` (the working force; ≈11.2 mm on the standard
        phantom), or by `indentation_m` when given. In the image the left lobe is the triangle
        under the abdominal wall with its sharp inferior edge towards the left (caudal) and the
        diaphragm and heart at the right (cranial); the aorta runs behind it. Orientation: see
        `longitudinal_orientation_base` (x_P cranial, z_P into the body).
        """
        s = self.scale
        R = self.longitudinal_orientation_base(STANDARD_PLANE_TILT_DEG)
        x, y = STANDARD_PLANE_X_M * s, STANDARD_PLANE_Y_M * s
        if indentation_m is not None:
            return self.probe_on_skin_base(x, y, R, indentation_m=indentation_m)
        key = float(force_n)
        if key not in self._plane_cache:
            self._plane_cache[key] = self.pressed_pose_base(x, y, R, force_n=key)
        return self._plane_cache[key].copy()

    # ---- skin in the phantom frame -------------------------------------------------------
    def skin_height_phantom(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Skin height z (m, phantom frame) above (x, y); 0 (the bed) outside the body."""
        xs = np.asarray(x, dtype=float) / self.scale
        ys = np.asarray(y, dtype=float) / self.scale
        return self.shape.height(xs, ys) * self.scale

    def skin_normal_phantom(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(..., 3) outward unit normal of the skin (phantom frame), by central differences."""
        return self._skin_height_normal_phantom(x, y)[1]

    def _skin_height_normal_phantom(
        self, x: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Skin height and outward unit normal (phantom frame) above (x, y).

        The height and the four central-difference samples of the normal are one call on the
        stacked points (the contact model asks for them at every physics substep, where
        numpy's per-call cost, not the arithmetic, is the price); each value is computed
        element by element exactly as five separate calls would.
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        h = SKIN_NORMAL_STEP_M
        z = self.skin_height_phantom(
            np.stack([x, x + h, x - h, x, x]), np.stack([y, y, y, y + h, y - h])
        )
        n = np.stack(
            [-(z[1] - z[2]) / (2 * h), -(z[3] - z[4]) / (2 * h), np.ones_like(z[0])], axis=-1
        )
        return z[0], n / np.sqrt(np.add.reduce(n * n, axis=-1, keepdims=True))  # np.linalg.norm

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
        z_ph, n_ph = self._skin_height_normal_phantom(xy_ph[..., 0], xy_ph[..., 1])
        return z_ph + self.T_base_phantom[2, 3], n_ph @ self.T_base_phantom[:3, :3].T

    def skin_point_base(self, x_ph: float, y_ph: float) -> np.ndarray:
        """(3,) base-frame skin point above phantom-frame (x, y)."""
        z = float(self.skin_height_phantom(np.array(x_ph), np.array(y_ph)))
        return (self.T_base_phantom @ np.array([x_ph, y_ph, z, 1.0]))[:3]

    def markers_phantom_xy(self) -> dict[str, tuple[float, float]]:
        """Landmark (x, y) in the phantom frame: navel, left and right nipple."""
        s = self.scale
        return {
            "navel": (0.0, 0.0),
            "left_nipple": (0.27 * s, 0.10 * s),
            "right_nipple": (0.27 * s, -0.10 * s),
        }

    def params(self) -> dict[str, float]:
        """Placement and patient parameters, as recorded in session metadata."""
        pl = self.placement
        return {
            "x_m": pl.x_m,
            "y_m": pl.y_m,
            "yaw_deg": pl.yaw_deg,
            "scale": self.scale,
            "breathing_amplitude_mm": self.breathing_amplitude_mm,
            "breathing_period_s": self.breathing_period_s,
        }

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
