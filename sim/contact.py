"""Compliant skin contact of the convex probe face, and the noisy F/T sensor (DESIGN.md §3).

The probe face is sampled by points on its convex arc. Each point that lies below the skin
surface is pushed out along the local skin normal by a spring–damper on its indentation
depth delta (penetration along the normal),

    f_n = k * delta + c * d(delta)/dt,  f_n >= 0,

and held back by regularised Coulomb friction, f_t = -mu * f_n * tanh(|v_t| / v_s) * v_t/|v_t|.
k and c are shared out evenly, so `stiffness_n_per_m` is the stiffness with the whole face in
contact (2 N/mm). A convex face touches with its centre first, so the force grows faster than
linearly with depth until the whole face is in contact: on the phantom 14 N takes ≈11 mm.
`pressed_depth_m` inverts the static law: the depth along the probe axis at which the probe
presses with a given force (the standard plane and the scripted demos are defined with it).

Wrench convention (the F/T reading of `learner.rig`): the force and torque the probe exerts on
the tissue, about and in the probe frame P, so f_z > 0 when the probe presses into the body.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim.linalg import cross3
from sim.probe_geometry import PROBE_FACE_ELEVATION_M, PROBE_FACE_RADIUS_M, PROBE_FACE_WIDTH_M

SkinSurface = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # (N,2) -> (N,), (N,3)


@dataclass(frozen=True)
class SkinContactConfig:
    """Spring–damper skin with friction."""

    stiffness_n_per_m: float = 2000.0  # whole face in contact; ≈1.3 N/mm secant at 14 N
    damping_ns_per_m: float = 40.0
    friction_coeff: float = 0.3  # gel-coated skin
    slip_speed_m_s: float = 5e-3  # tanh regularisation of the Coulomb law
    n_lateral: int = 9  # face samples along the array (probe x)
    n_elevation: int = 3  # face samples across it (probe y)
    coupled_depth_m: float = 5e-4  # a face sample couples when indented at least this much


@dataclass(frozen=True)
class ContactState:
    """The skin's reaction on the probe at one instant."""

    wrench_probe: np.ndarray  # (6,) force/torque the probe exerts on the tissue, in P
    force_base: np.ndarray  # (3,) force of the skin on the probe, base frame
    point_base: np.ndarray  # (3,) where that force acts (force-weighted centre of contact)
    max_indentation_m: float
    coupled_fraction: float  # share of face samples indented by >= coupled_depth_m
    in_contact: bool


def probe_face_points(config: SkinContactConfig = SkinContactConfig()) -> np.ndarray:
    """(N, 3) sample points of the convex face in P (z into the body; the apex is P)."""
    x = np.linspace(-PROBE_FACE_WIDTH_M / 2, PROBE_FACE_WIDTH_M / 2, config.n_lateral)
    y = np.linspace(-PROBE_FACE_ELEVATION_M / 2, PROBE_FACE_ELEVATION_M / 2, config.n_elevation)
    X, Y = np.meshgrid(x, y, indexing="ij")
    R = PROBE_FACE_RADIUS_M
    Z = -(R - np.sqrt(R * R - X * X))  # the arc curves back towards the flange
    return np.stack([X, Y, Z], axis=-1).reshape(-1, 3)


class SkinContact:
    """Stateful contact model (it differentiates indentation between calls).

    Args:
        surface: base-frame skin height and outward normal below (N, 2) base-frame points,
            e.g. `Phantom.skin_surface_base`.
        config: skin parameters.
    """

    def __init__(
        self,
        surface: SkinSurface,
        *,
        config: SkinContactConfig = SkinContactConfig(),
    ) -> None:
        self.surface = surface
        self.config = config
        self.face_probe = probe_face_points(config)  # (N, 3)
        self._prev_points: np.ndarray | None = None
        self._prev_depth: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous call (no velocity estimate on the next one)."""
        self._prev_points = None
        self._prev_depth = None

    def evaluate(self, T_base_probe: np.ndarray, *, dt_s: float) -> ContactState:
        """The skin reaction for the probe at T_base_probe, `dt_s` after the previous call."""
        cfg = self.config
        n_pts = len(self.face_probe)
        R, p = T_base_probe[:3, :3], T_base_probe[:3, 3]
        pts = self.face_probe @ R.T + p  # (N, 3)
        z_skin, normal = self.surface(pts[:, :2])
        depth = np.maximum((z_skin - pts[:, 2]) * normal[:, 2], 0.0)  # (N,)
        if self._prev_points is None or self._prev_depth is None or dt_s <= 0:
            vel = np.zeros_like(pts)
            depth_rate = np.zeros(n_pts)
        else:
            vel = (pts - self._prev_points) / dt_s
            depth_rate = (depth - self._prev_depth) / dt_s
        self._prev_points, self._prev_depth = pts, depth
        touching = depth > 0.0
        k, c = cfg.stiffness_n_per_m / n_pts, cfg.damping_ns_per_m / n_pts
        f_n = np.where(touching, np.maximum(k * depth + c * depth_rate, 0.0), 0.0)
        # np.sum and np.linalg.norm by their own arithmetic (add.reduce, sqrt of the sum of
        # squares) without their wrappers: this runs at every physics substep (250 Hz)
        v_t = vel - np.add.reduce(vel * normal, axis=1, keepdims=True) * normal
        speed = np.sqrt(np.add.reduce(v_t * v_t, axis=1, keepdims=True))
        t_dir = np.divide(v_t, speed, out=np.zeros_like(v_t), where=speed > 1e-9)
        slip = np.tanh(speed / cfg.slip_speed_m_s)
        f_pts = f_n[:, None] * normal - cfg.friction_coeff * (f_n[:, None] * slip) * t_dir
        force = np.add.reduce(f_pts, axis=0)
        torque = np.add.reduce(cross3(pts - p, f_pts), axis=0)
        total = np.add.reduce(f_n)
        centre = (f_n @ pts) / total if total > 0 else p.copy()
        wrench = -np.concatenate([R.T @ force, R.T @ torque])
        return ContactState(
            wrench_probe=wrench,
            force_base=force,
            point_base=centre,
            max_indentation_m=float(depth.max()),
            coupled_fraction=float(np.mean(depth >= cfg.coupled_depth_m)),
            in_contact=bool(touching.any()),
        )


def static_force_z(
    surface: SkinSurface,
    T_base_probe: np.ndarray,
    *,
    config: SkinContactConfig = SkinContactConfig(),
) -> np.ndarray:
    """Compressive force along z_P of probes at rest at (..., 4, 4) poses; returns (...,).

    The spring part of :meth:`SkinContact.evaluate` (no damping, no friction: nothing moves),
    for many poses in one call of the surface.
    """
    T = np.asarray(T_base_probe, dtype=float)
    face = probe_face_points(config)  # (P, 3)
    R, p = T[..., :3, :3], T[..., :3, 3]
    pts = np.einsum("...ij,kj->...ki", R, face) + p[..., None, :]  # (..., P, 3)
    z_skin, normal = surface(pts[..., :2])
    depth = np.maximum((z_skin - pts[..., 2]) * normal[..., 2], 0.0)  # (..., P)
    k = config.stiffness_n_per_m / len(face)
    force = np.einsum("...k,...ki->...i", k * depth, normal)  # (..., 3) skin on probe, base
    return -np.einsum("...i,...i->...", force, R[..., :, 2])


def pressed_depth_m(
    surface: SkinSurface,
    T_base_probe: np.ndarray,
    force_n: float,
    *,
    config: SkinContactConfig = SkinContactConfig(),
    max_depth_m: float = 0.04,
    tol_m: float = 1e-7,
) -> np.ndarray:
    """Depth along z_P at which a probe at rest presses on the skin with `force_n`.

    The static force along the probe axis of the pose moved by d along z_P
    (:func:`static_force_z`) grows monotonically with d; it is inverted by bisection, for all
    poses at once.

    Args:
        surface: the skin (`Phantom.skin_surface_base`).
        T_base_probe: (..., 4, 4) probe poses, each with its face centre on the undeformed skin.
        force_n: the compressive force along z_P (e.g. F_d = 14 N).
        config: the skin model (the rig's).
        max_depth_m: the deepest depth searched.
        tol_m: bisection tolerance.

    Returns:
        (...,) depths (m); a float array of shape () for one pose.

    Raises:
        SimError: a negative force, or one the skin does not reach within `max_depth_m`.
    """
    from sim.errors import SimError

    T = np.asarray(T_base_probe, dtype=float)
    if not (math.isfinite(force_n) and force_n >= 0.0):
        raise SimError(f"pressing force {force_n} N must be finite and >= 0")

    def f_z(d: np.ndarray) -> np.ndarray:
        Td = T.copy()
        Td[..., :3, 3] = T[..., :3, 3] + d[..., None] * T[..., :3, 2]
        return static_force_z(surface, Td, config=config)

    lo = np.full(T.shape[:-2], -0.01)
    hi = np.full(T.shape[:-2], max_depth_m)
    if np.any(f_z(hi) < force_n):
        raise SimError(
            f"the skin does not push back with {force_n} N within {1e3 * max_depth_m:.0f} mm "
            "of a pose: is its face centre on the skin?"
        )
    while float(np.max(hi - lo)) > tol_m:
        mid = 0.5 * (lo + hi)
        below = f_z(mid) < force_n
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return np.asarray(0.5 * (lo + hi))


@dataclass(frozen=True)
class FTSensorConfig:
    """White noise of the 6-axis F/T sensor (ATI Mini40-like)."""

    force_sigma_n: float = 0.2
    torque_sigma_nm: float = 0.004


class FTSensor:
    """Adds seeded Gaussian noise to the true wrench.

    Args:
        rng: the noise source.
        config: noise levels.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        config: FTSensorConfig = FTSensorConfig(),
    ) -> None:
        self.rng = rng
        self.sigma = np.array([config.force_sigma_n] * 3 + [config.torque_sigma_nm] * 3)

    def read(self, wrench_true: np.ndarray) -> np.ndarray:
        """(6,) noisy reading of a (6,) true wrench."""
        return np.asarray(wrench_true, dtype=float) + self.rng.normal(0.0, 1.0, 6) * self.sigma
