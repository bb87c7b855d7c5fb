"""The system state ``y_t = [ξ_t, p_t, ζ_t] ∈ R^12`` of Sec. 2.2.1 and the way back to a pose.

* ξ (6): the image state of :mod:`learner.image_state` (not transformed, Sec. 2.3.1);
* p (3): the flange position in the phantom frame {W}, metres (Eq. 18);
* ζ (3): ``Log_{q_r}(q)`` of the flange orientation q in {W} (Eq. 2), q_r the Riemannian mean
  of the demos' initial orientations in {W} (Eqs. 16–17).

The flange stands in for the probe (they are rigidly attached, Sec. 2.2.1). Back from a
predicted state: ``q = Exp(ζ) * q_r`` (Eq. 14) and ``T_base_flange = T_base_W · T_W_flange``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.errors import LearnerError
from learner.frames import to_base_frame, to_phantom_frame
from learner.image_state import IMAGE_STATE_NAMES
from learner.manifold import exp_map, log_map, matrix_from_quat, quat_from_matrix, riemannian_mean

FloatArray = NDArray[np.float64]

SYSTEM_STATE_NAMES: tuple[str, ...] = (
    *IMAGE_STATE_NAMES,
    "p_x",
    "p_y",
    "p_z",
    "zeta_x",
    "zeta_y",
    "zeta_z",
)
SYSTEM_STATE_DIM = len(SYSTEM_STATE_NAMES)
XI = slice(0, 6)  #: image state ξ
P = slice(6, 9)  #: position p (metres, frame W)
ZETA = slice(9, 12)  #: orientation ζ = Log_{q_r}(q)

Strategy = Literal["A", "B", "C", "D"]

#: Observed dimensions of the paper's strategies (Sec. 3.3.2): A all; B pose only; C image only;
#: D the first three image components (area and centroid).
STRATEGY_DIMS: dict[str, tuple[int, ...]] = {
    "A": tuple(range(12)),
    "B": tuple(range(6, 12)),
    "C": tuple(range(0, 6)),
    "D": (0, 1, 2),
}


class SystemStateError(LearnerError, ValueError):
    """Demo data or states of inconsistent shapes."""


def observation_mask(strategy: Strategy) -> NDArray[np.bool_]:
    """``(12,)`` bool mask of the dimensions strategy A, B, C or D observes."""
    if strategy not in STRATEGY_DIMS:
        raise SystemStateError(f"strategy must be one of A, B, C, D, got {strategy!r}")
    mask = np.zeros(SYSTEM_STATE_DIM, dtype=bool)
    mask[list(STRATEGY_DIMS[strategy])] = True
    return mask


def reference_quaternion(
    T_base_flange_initial: ArrayLike, T_base_W: ArrayLike, *, tol: float = 1e-12
) -> FloatArray:
    """q_r: Riemannian mean (Eqs. 16–17) of the demos' initial flange orientations in {W}.

    Args:
        T_base_flange_initial: ``(N, 4, 4)`` first pose of each demo, base frame.
        T_base_W: ``(4, 4)`` phantom frame shared by all demos, or ``(N, 4, 4)`` one per demo.
        tol: convergence tolerance of the mean (radians).

    Returns:
        ``(4,)`` wxyz unit quaternion, orientation in {W}.
    """
    T0 = np.asarray(T_base_flange_initial, dtype=float)
    if T0.ndim != 3 or T0.shape[1:] != (4, 4) or T0.shape[0] < 1:
        raise SystemStateError(f"T_base_flange_initial must be (N, 4, 4), got {T0.shape}")
    T_W = to_phantom_frame(T0, T_base_W)
    return riemannian_mean(quat_from_matrix(T_W[:, :3, :3]), tol=tol)


def system_states(
    image_states: ArrayLike,
    T_base_flange: ArrayLike,
    T_base_W: ArrayLike,
    q_r: ArrayLike,
) -> FloatArray:
    """A demo's trajectory of system states ``y_t = [ξ, p, ζ]`` in frame {W} (Sec. 2.2.1).

    Args:
        image_states: ``(T, 6)`` ξ per step.
        T_base_flange: ``(T, 4, 4)`` flange poses in the base frame, metres.
        T_base_W: ``(4, 4)`` phantom frame of this demo (:func:`learner.frames.phantom_frame`).
        q_r: ``(4,)`` reference quaternion in {W} (:func:`reference_quaternion`).

    Returns:
        ``(T, 12)`` system states.
    """
    xi = np.asarray(image_states, dtype=float)
    T = np.asarray(T_base_flange, dtype=float)
    if xi.ndim != 2 or xi.shape[1] != 6:
        raise SystemStateError(f"image_states must be (T, 6), got {xi.shape}")
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] != xi.shape[0]:
        raise SystemStateError(
            f"T_base_flange must be (T, 4, 4) with T = {xi.shape[0]} like image_states, "
            f"got {T.shape}"
        )
    T_W = to_phantom_frame(T, T_base_W)
    zeta = log_map(quat_from_matrix(T_W[:, :3, :3]), q_r)
    return np.concatenate([xi, T_W[:, :3, 3], zeta], axis=1)


def demo_system_states(
    image_states_per_demo: Sequence[ArrayLike],
    T_base_flange_per_demo: Sequence[ArrayLike],
    T_base_W_per_demo: Sequence[ArrayLike],
) -> tuple[list[FloatArray], FloatArray]:
    """All demos' system-state trajectories and their common q_r (Algorithm 1, lines 1–4).

    Args:
        image_states_per_demo: N arrays ``(T_i, 6)``.
        T_base_flange_per_demo: N arrays ``(T_i, 4, 4)``, base frame.
        T_base_W_per_demo: N phantom frames ``(4, 4)`` (one per demo; they may be equal).

    Returns:
        The N ``(T_i, 12)`` trajectories and ``q_r`` ``(4,)`` in {W}.
    """
    n = len(image_states_per_demo)
    if not (n == len(T_base_flange_per_demo) == len(T_base_W_per_demo)) or n < 1:
        raise SystemStateError("give the same number (>= 1) of image, pose and frame entries")
    first = np.stack([np.asarray(T, dtype=float)[0] for T in T_base_flange_per_demo])
    frames = np.stack([np.asarray(T, dtype=float) for T in T_base_W_per_demo])
    q_r = reference_quaternion(first, frames)
    states = [
        system_states(xi, T, W, q_r)
        for xi, T, W in zip(
            image_states_per_demo, T_base_flange_per_demo, T_base_W_per_demo, strict=True
        )
    ]
    return states, q_r


def pose_from_system_state(y: ArrayLike, T_base_W: ArrayLike, q_r: ArrayLike) -> FloatArray:
    """Target flange pose ``T_base_flange`` from a (predicted) system state (Eqs. 14, 18).

    Args:
        y: ``(12,)`` system state (or ``(T, 12)``); only p and ζ are used.
        T_base_W: ``(4, 4)`` phantom frame of the current patient placement.
        q_r: ``(4,)`` reference quaternion in {W}.

    Returns:
        ``(4, 4)`` (or ``(T, 4, 4)``) pose in the base frame, metres.
    """
    arr = np.asarray(y, dtype=float)
    if arr.shape[-1:] != (SYSTEM_STATE_DIM,) or arr.ndim > 2:
        raise SystemStateError(f"y must be (12,) or (T, 12), got {arr.shape}")
    T_W = np.zeros((*arr.shape[:-1], 4, 4))
    T_W[..., :3, :3] = matrix_from_quat(exp_map(arr[..., ZETA], q_r))
    T_W[..., :3, 3] = arr[..., P]
    T_W[..., 3, 3] = 1.0
    return to_base_frame(T_W, T_base_W)


def live_system_state(
    xi: ArrayLike, T_base_probe: ArrayLike, T_probe_body: ArrayLike, T_base_W: ArrayLike,
    q_r: ArrayLike,
) -> FloatArray:  # fmt: skip
    """The system state y (12,) of one live tick: the image state ξ (6,) and the pose of the
    tracked body (the probe pose times `T_probe_body`) in frame W (Eq. 1)."""
    T_base_body = np.asarray(T_base_probe, dtype=float) @ np.asarray(T_probe_body, dtype=float)
    y = system_states(np.asarray(xi, dtype=float)[None], T_base_body[None], T_base_W, q_r)
    return np.asarray(y[0], dtype=float)


def probe_target(
    y: ArrayLike, T_base_W: ArrayLike, q_r: ArrayLike, T_body_probe: ArrayLike
) -> FloatArray:
    """The probe pose T_base_probe (4, 4) that a predicted system state y asks for (Eq. 18)."""
    T_body = pose_from_system_state(y, T_base_W, q_r)
    return np.asarray(T_body @ np.asarray(T_body_probe, dtype=float), dtype=float)
