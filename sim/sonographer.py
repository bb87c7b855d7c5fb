"""The scripted sonographer: an oracle that scans like a person (DESIGN.md §3; paper Sec. 3.1.3).

It knows the anatomy. Each demonstration starts where the liver first appears in the image on
the navel → nipple-midpoint skin path (the paper's S1 search path), with the reference
orientation q_r, and moves to the ground-truth left-lobe longitudinal standard plane through a few
via-poses, each segment a minimum-jerk profile, with pauses, varying speed and small hand tremor;
all from one seed. The poses are *targets* for the rig's 20 Hz pose command (the same interface as
the browser gizmo): each one sits on the skin pressed in by the depth at which the skin contact
model pushes back with the working force (`Phantom.pressed_depth_m`, ≈11 mm at 14 N), so the
poses are where the rig's admittance controller holds the probe, and the demo ends on
`Phantom.standard_plane_base()` as that defines it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, Slerp

from sim.anatomy import STANDARD_PLANE_X_M, STANDARD_PLANE_Y_M
from sim.errors import SimError
from sim.phantom import WORKING_FORCE_N, Phantom
from sim.ultrasound import UltrasoundSim

__all__ = [
    "LIVER_VISIBLE_MIN_PX",
    "MAX_ANGULAR_SPEED_RAD_S",
    "MAX_LINEAR_SPEED_M_S",
    "ScriptedDemo",
    "first_liver_index",
    "person_like_demo",
    "reference_orientation_base",
    "scripted_demo",
    "search_path_base",
]

LIVER_VISIBLE_MIN_PX = 500  # liver "appears": 0.8 % of the frame, clearly in view (not a sliver)
MAX_LINEAR_SPEED_M_S = 0.08  # demos stay well under the 0.1 m/s studio limit
MAX_ANGULAR_SPEED_RAD_S = 0.4  # and under 0.5 rad/s
PATH_STEP_M = 0.002


def reference_orientation_base(phantom: Phantom) -> np.ndarray:
    """(3, 3) R_base_probe of the reference orientation q_r (paper Sec. 2.1).

    z_P points straight into the body along -z of frame W (= -z of the base), x_P along the
    horizontal direction of the search path (navel → nipple midpoint, i.e. cranially), and
    y_P = z_P × x_P (towards the patient's right). The image is then sagittal with the head on
    the right of the image.
    """
    m = phantom.markers_base()
    d = 0.5 * (m["left_nipple"] + m["right_nipple"]) - m["navel"]
    d[2] = 0.0
    x = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _phantom_xy(phantom: Phantom, p_base: np.ndarray) -> np.ndarray:
    return (phantom.T_phantom_base[:3, :3] @ p_base + phantom.T_phantom_base[:3, 3])[:2]


def search_path_base(
    phantom: Phantom, *, step_m: float = PATH_STEP_M, force_n: float = WORKING_FORCE_N
) -> np.ndarray:
    """(K, 4, 4) probe poses along the navel → nipple-midpoint skin path, orientation q_r.

    The path is the straight line between the two marker points in the horizontal plane; each
    pose sits on the skin beneath it, pressed in until it pushes with `force_n`.
    """
    m = phantom.markers_base()
    a = _phantom_xy(phantom, m["navel"])
    b = _phantom_xy(phantom, 0.5 * (m["left_nipple"] + m["right_nipple"]))
    n = max(2, int(np.linalg.norm(b - a) / step_m) + 1)
    R = reference_orientation_base(phantom)
    return _pressed(phantom, a + (b - a) * np.linspace(0.0, 1.0, n)[:, None], [R] * n, force_n)


def _pressed(
    phantom: Phantom,
    xy: np.ndarray,
    rotations: list[np.ndarray],
    force_n: float,
    extra_depth_m: np.ndarray | None = None,
) -> np.ndarray:
    """(K, 4, 4) poses above phantom (x, y) (K, 2) pressed in to `force_n` (plus extra depth)."""
    T = np.stack(
        [
            phantom.probe_on_skin_base(float(x), float(y), R, indentation_m=0.0)
            for (x, y), R in zip(xy, rotations, strict=True)
        ]
    )
    depth = phantom.pressed_depth_m(T, force_n=force_n)
    if extra_depth_m is not None:
        depth = depth + extra_depth_m
    T[:, :3, 3] += depth[:, None] * T[:, :3, 2]
    return T


def first_liver_index(
    us: UltrasoundSim, path: np.ndarray, *, min_px: int = LIVER_VISIBLE_MIN_PX
) -> int:
    """Index of the first pose on `path` whose ground-truth liver mask has >= min_px pixels.

    Raises:
        SimError: if the liver never appears along the path.
    """
    for i, T in enumerate(path):
        if int(us.liver_mask(T).sum()) >= min_px:
            return i
    raise SimError("the liver never appears along the navel → nipple path; check the phantom")


@dataclass(frozen=True)
class ScriptedDemo:
    """One scripted demonstration: probe pose targets at a fixed rate."""

    t_s: np.ndarray  # (T,) from 0
    T_base_probe: np.ndarray  # (T, 4, 4) pose targets
    seed: int
    rate_hz: float
    start_index: int  # index on `path_base` where the demo starts (the liver first appears)
    path_base: np.ndarray = field(repr=False)  # (K, 4, 4) the search path poses
    T_base_standard: np.ndarray = field(repr=False)  # (4, 4) the goal (standard plane)
    segment_end_s: tuple[float, ...] = ()  # end time of each minimum-jerk segment

    @property
    def duration_s(self) -> float:
        """Time of the last pose."""
        return float(self.t_s[-1])


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk position profile s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on τ ∈ [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau * tau)


def scripted_demo(
    phantom: Phantom,
    *,
    seed: int,
    rate_hz: float = 20.0,
    us: UltrasoundSim | None = None,
) -> ScriptedDemo:
    """A human-like demonstration from the first liver view on the search path to the plane.

    Segments (each minimum-jerk, durations drawn from the seed, short pauses between them):
    slide cranially along the path while the left lobe comes into view; move left of the midline
    and start rocking the beam cranially; settle on the standard plane with small corrections;
    hold. Hand tremor (≈0.3 mm, ≈0.15°, band-limited to a few Hz) fades out in the final hold,
    so the demo ends exactly on `phantom.standard_plane_base()`.

    Args:
        phantom: the phantom (its placement decides the base-frame poses).
        seed: seed of everything random in the demo.
        rate_hz: pose rate (the application tick).
        us: an ultrasound simulator of this phantom (used to find where the liver appears).

    Raises:
        SimError: for a non-positive rate or if the liver never appears on the path.
    """
    if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 500.0):
        raise SimError(f"rate_hz must be in [1, 500], got {rate_hz}")
    rng = np.random.default_rng(seed)
    us = us or UltrasoundSim(phantom)
    path = search_path_base(phantom)
    k0 = first_liver_index(us, path)
    T_goal = phantom.standard_plane_base()
    R_ref = reference_orientation_base(phantom)
    s = phantom.scale
    xy0 = _phantom_xy(phantom, path[k0][:3, 3])  # z_P is vertical on the path: xy of the skin
    goal_xy = _goal_xy(phantom)
    R_goal = T_goal[:3, :3]

    def jitter_rot(deg: float) -> Rotation:
        return Rotation.from_rotvec(np.radians(deg) * rng.uniform(-1, 1, 3))

    # via poses: (xy in the phantom frame, orientation)
    f1 = rng.uniform(0.55, 0.85)
    xy1 = (
        xy0
        + f1 * (goal_xy - xy0) * np.array([1.0, 0.0])
        + s * np.array([0.0, rng.uniform(-0.006, 0.006)])
    )
    q1 = Rotation.from_matrix(R_ref) * jitter_rot(3.0)  # jitters in the probe frame
    xy2 = goal_xy + s * rng.uniform(-0.008, 0.008, 2)
    q2 = Rotation.from_matrix(R_ref).inv() * Rotation.from_matrix(R_goal)
    q2 = (
        Rotation.from_matrix(R_ref)
        * Rotation.from_rotvec(q2.as_rotvec() * rng.uniform(0.5, 0.9))
        * jitter_rot(2.5)
    )
    xy3 = goal_xy + s * rng.uniform(-0.002, 0.002, 2)
    q3 = Rotation.from_matrix(R_goal) * jitter_rot(1.0)
    vias = [
        (xy0, Rotation.from_matrix(R_ref)),
        (xy1, q1),
        (xy2, q2),
        (xy3, q3),
        (goal_xy, Rotation.from_matrix(R_goal)),
    ]
    total = rng.uniform(10.5, 17.5)
    hold = rng.uniform(0.8, 1.5)
    n_seg = len(vias) - 1
    pauses = rng.uniform(0.0, 0.6, n_seg - 1)
    weights = rng.uniform(0.7, 1.3, n_seg) * np.array(SEGMENT_WEIGHTS)
    move = total - hold - pauses.sum()
    durations = move * weights / weights.sum()
    durations = _respect_speed_limits(phantom, vias, durations)

    dt = 1.0 / rate_hz
    starts, t_cursor = [], 0.0
    for i, d in enumerate(durations):
        starts.append(t_cursor)
        t_cursor += d + (pauses[i] if i < n_seg - 1 else 0.0)
    t_end_motion = starts[-1] + durations[-1]
    n = round((t_end_motion + hold) * rate_hz) + 1
    t = np.arange(n) * dt
    xy = np.empty((n, 2))
    rots = []
    for j, tj in enumerate(t):
        i = int(np.searchsorted(np.asarray(starts), tj, side="right") - 1)
        i = min(max(i, 0), n_seg - 1)
        u = float(_min_jerk(np.asarray((tj - starts[i]) / durations[i])))
        (a_xy, a_q), (b_xy, b_q) = vias[i], vias[i + 1]
        xy[j] = a_xy + u * (b_xy - a_xy)
        key = Rotation.concatenate([a_q, b_q])
        rots.append(Slerp([0.0, 1.0], key)(u))
    # hand tremor: band-limited noise, faded in from the start and out in the final hold
    fade = np.clip(t / 0.5, 0, 1) * np.clip((t_end_motion + 0.5 * hold - t) / (0.5 * hold), 0, 1)
    sig = rate_hz / 8.0

    def tremor(shape: tuple[int, ...], rms: float) -> np.ndarray:
        w = gaussian_filter1d(rng.standard_normal(shape), sig, axis=0)
        return w / (w.std(axis=0) + 1e-12) * rms * fade.reshape((-1,) + (1,) * (len(shape) - 1))

    xy += tremor((n, 2), 0.0003)
    rot_trem = tremor((n, 3), math.radians(0.15))
    depth_tremor = tremor((n,), 0.0004)
    R_all = [(rots[j] * Rotation.from_rotvec(rot_trem[j])).as_matrix() for j in range(n)]
    poses = _pressed(phantom, xy, R_all, WORKING_FORCE_N, depth_tremor)
    poses[-1] = T_goal
    ends = tuple(float(starts[i] + durations[i]) for i in range(n_seg))
    return ScriptedDemo(t, poses, seed, float(rate_hz), k0, path, T_goal, ends)


@dataclass(frozen=True)
class ScriptedTiming:
    """The timing draws of one `scripted_demo` (s), before its speed limits stretch a segment.

    Attributes:
        total: drawn duration, U(10.5, 17.5).
        hold: the final hold, U(0.8, 1.5).
        pauses: (3,) the pauses between the segments, U(0, 0.6) each.
        weights: (4,) each segment's share of the motion time, U(0.7, 1.3) × (1.3, 1.2, 0.8, 0.6).
        durations: (4,) the segments' durations, ``(total - hold - Σ pauses) · w / Σ w``.
    """

    total: float
    hold: float
    pauses: np.ndarray
    weights: np.ndarray
    durations: np.ndarray


SEGMENT_WEIGHTS = (1.3, 1.2, 0.8, 0.6)  # scripted_demo's segment shares (before the draws)


def scripted_timing(seed: int) -> ScriptedTiming:
    """What `scripted_demo(..., seed=seed)` draws for its timing, without building the demo
    (the phase-estimation bound of `liverscan bench enbip --accuracy --loo` uses it). It makes
    the same draws in the same order: keep the two in step (a test compares them)."""
    rng = np.random.default_rng(seed)
    for size in (1, 1, 3, 2, 1, 3, 2, 3):  # the via poses' draws, as scripted_demo makes them
        rng.uniform(0.0, 1.0, size)
    total = float(rng.uniform(10.5, 17.5))
    hold = float(rng.uniform(0.8, 1.5))
    pauses = rng.uniform(0.0, 0.6, 3)
    weights = rng.uniform(0.7, 1.3, 4) * np.array(SEGMENT_WEIGHTS)
    move = total - hold - pauses.sum()
    return ScriptedTiming(total, hold, pauses, weights, move * weights / weights.sum())


def _goal_xy(phantom: Phantom) -> np.ndarray:
    return np.array([STANDARD_PLANE_X_M, STANDARD_PLANE_Y_M]) * phantom.scale


def _respect_speed_limits(
    phantom: Phantom, vias: list[tuple[np.ndarray, Rotation]], durations: np.ndarray
) -> np.ndarray:
    """Stretch segments whose minimum-jerk peak speed would exceed 80% of the demo limits.

    The peak speed of a minimum-jerk segment is 1.875 × distance / duration.
    """
    out = durations.copy()
    for i in range(len(out)):
        (a_xy, a_q), (b_xy, b_q) = vias[i], vias[i + 1]
        dist = float(np.linalg.norm(b_xy - a_xy)) * 1.1  # skin slope adds a little height
        ang = float((a_q.inv() * b_q).magnitude())
        need = 1.875 * max(
            dist / (0.8 * MAX_LINEAR_SPEED_M_S), ang / (0.8 * MAX_ANGULAR_SPEED_RAD_S)
        )
        out[i] = max(out[i], need)
    return out


def person_like_demo(
    phantom: Phantom,
    *,
    seed: int,
    rate_hz: float = 20.0,
    us: UltrasoundSim | None = None,
    speed_range: tuple[float, float] = (0.6, 1.6),
    max_pauses: int = 3,
) -> ScriptedDemo:
    """A scripted demo replayed as a person would record it in a browser session.

    The poses of :func:`scripted_demo` (same seed) are followed at a speed that wanders within
    the demo over ``speed_range`` times the scripted one (a smooth random profile, capped by the
    demo speed limits), stop for 1–``max_pauses`` pauses of 0.3–1.5 s anywhere in the motion, and
    start 0–2 s into the scripted motion (a different start each time). The final pose is still
    the standard plane.

    Raises:
        SimError: for a bad rate or speed range, or as :func:`scripted_demo`.
    """
    lo, hi = (float(v) for v in speed_range)
    if not (0.0 < lo <= hi and math.isfinite(hi)) or max_pauses < 1:
        raise SimError(
            f"speed_range must be 0 < lo <= hi, max_pauses >= 1; got {speed_range}, {max_pauses}"
        )
    base = scripted_demo(phantom, seed=seed, rate_hz=rate_hz, us=us)
    rng = np.random.default_rng([seed, 0x9E2])  # independent of the scripted demo's draws
    dt = 1.0 / base.rate_hz
    T_src = base.T_base_probe
    # speed of the scripted motion at each sample, to cap the replayed speed
    lin = np.linalg.norm(np.diff(T_src[:, :3, 3], axis=0), axis=1) / dt
    rel = np.einsum("tji,tjk->tik", T_src[:-1, :3, :3], T_src[1:, :3, :3])
    ang = Rotation.from_matrix(rel).magnitude() / dt
    cap = np.minimum(
        MAX_LINEAR_SPEED_M_S / np.maximum(lin, 1e-9),
        MAX_ANGULAR_SPEED_RAD_S / np.maximum(ang, 1e-9),
    )
    # a smooth speed profile: log-speed of a few random sinusoids over the demo
    n_knots = 3
    freqs = rng.uniform(0.05, 0.3, n_knots)  # Hz
    offsets = rng.uniform(0.0, 2 * np.pi, n_knots)
    mid, half = 0.5 * (math.log(lo) + math.log(hi)), 0.5 * (math.log(hi) - math.log(lo))
    start_s = rng.uniform(0.0, 2.0)
    motion_end = base.segment_end_s[-1] if base.segment_end_s else base.duration_s
    n_pauses = int(rng.integers(1, max_pauses + 1))
    pause_at = np.sort(rng.uniform(start_s, motion_end, n_pauses))
    pause_len = rng.uniform(0.3, 1.5, n_pauses)
    u = start_s  # time along the scripted demo
    t = 0.0
    times: list[float] = []
    k = 0
    paused_until = -1.0
    while True:
        times.append(u)
        if u >= base.duration_s:
            break
        if k < n_pauses and u >= pause_at[k]:
            paused_until = t + pause_len[k]
            k += 1
        t += dt
        if t < paused_until:
            continue
        wave = np.sin(2 * np.pi * freqs * t + offsets).sum() / n_knots
        speed = math.exp(mid + half * float(np.clip(wave * 1.5, -1.0, 1.0)))
        i = min(int(u / dt), cap.size - 1)
        u = min(u + dt * min(speed, float(cap[i])), base.duration_s)
    src = np.clip(np.asarray(times) / dt, 0, T_src.shape[0] - 1)
    i0 = np.floor(src).astype(int)
    i1 = np.minimum(i0 + 1, T_src.shape[0] - 1)
    a = (src - i0)[:, None]
    poses = np.repeat(np.eye(4)[None], src.size, axis=0)
    poses[:, :3, 3] = (1 - a) * T_src[i0, :3, 3] + a * T_src[i1, :3, 3]
    r0 = Rotation.from_matrix(T_src[i0, :3, :3])
    step = (r0.inv() * Rotation.from_matrix(T_src[i1, :3, :3])).as_rotvec()
    poses[:, :3, :3] = (r0 * Rotation.from_rotvec(step * a)).as_matrix()
    poses[-1] = base.T_base_standard
    return ScriptedDemo(
        np.arange(src.size) * dt,
        poses,
        seed,
        base.rate_hz,
        base.start_index,
        base.path_base,
        base.T_base_standard,
        (),
    )
