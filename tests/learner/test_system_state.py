"""System state y = [ξ, p, ζ] in frame W (Sec. 2.2.1, Eq. 18) and back to a base-frame pose."""

import numpy as np
import pytest

from learner.frames import phantom_frame
from learner.manifold import angular_distance, exp_map, matrix_from_quat, quat_from_matrix
from learner.system_state import (
    SYSTEM_STATE_NAMES,
    SystemStateError,
    demo_system_states,
    observation_mask,
    pose_from_system_state,
    reference_quaternion,
    system_states,
)


def random_demo(rng: np.random.Generator, T: int, T_base_W: np.ndarray, q_w: np.ndarray):
    """Image states and base-frame flange poses of a demo whose orientations are near q_w (in W)."""
    zeta = np.cumsum(rng.normal(scale=0.005, size=(T, 3)), axis=0) + rng.normal(scale=0.05, size=3)
    T_W = np.tile(np.eye(4), (T, 1, 1))
    T_W[:, :3, :3] = matrix_from_quat(exp_map(zeta, q_w))
    T_W[:, :3, 3] = np.linspace([0.0, 0.02, 0.03], [0.02, 0.15, 0.05], T)
    return rng.uniform(0, 1, (T, 6)), T_base_W @ T_W


def frames(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        yaw = rng.uniform(-0.3, 0.3)
        c, s = np.cos(yaw), np.sin(yaw)
        navel = np.array([0.35, 0.0, 0.1]) + rng.normal(scale=0.02, size=3)
        fwd, left = np.array([-s, c, 0.0]), np.array([c, s, 0.0])
        out.append(
            phantom_frame(navel, navel + 0.25 * fwd + 0.1 * left, navel + 0.25 * fwd - 0.1 * left)
        )
    return out


def test_round_trip_pose_system_state_pose() -> None:
    rng = np.random.default_rng(0)
    (T_base_W,) = frames(rng, 1)
    q_w = np.array([0.0, 1.0, 0.0, 0.0])  # probe pointing down
    xi, T_base_flange = random_demo(rng, 120, T_base_W, q_w)
    y = system_states(xi, T_base_flange, T_base_W, q_w)
    assert y.shape == (120, 12) and len(SYSTEM_STATE_NAMES) == 12
    np.testing.assert_array_equal(y[:, :6], xi)  # ξ is not transformed
    back = pose_from_system_state(y, T_base_W, q_w)
    np.testing.assert_allclose(back, T_base_flange, atol=1e-12)
    np.testing.assert_allclose(
        pose_from_system_state(y[5], T_base_W, q_w), T_base_flange[5], atol=1e-12
    )
    # The same motion relative to a moved patient gives the same y (the point of Eq. 18).
    (other_W,) = frames(np.random.default_rng(99), 1)
    moved = other_W @ np.linalg.inv(T_base_W) @ T_base_flange
    np.testing.assert_allclose(system_states(xi, moved, other_W, q_w), y, atol=1e-12)


def test_reference_quaternion_and_demo_assembly() -> None:
    rng = np.random.default_rng(1)
    q_w = np.array([np.cos(1.3), np.sin(1.3) * 0.6, np.sin(1.3) * 0.8, 0.0])
    Ws = frames(rng, 8)
    demos = [random_demo(rng, int(rng.integers(50, 80)), W, q_w) for W in Ws]
    states, q_r = demo_system_states([d[0] for d in demos], [d[1] for d in demos], Ws)
    assert angular_distance(q_r, q_w) < 0.1  # the demos start near q_w in W
    initial_in_W = [np.linalg.inv(W) @ d[1][0] for W, d in zip(Ws, demos, strict=True)]
    q0 = quat_from_matrix(np.stack(initial_in_W)[:, :3, :3])
    assert (
        angular_distance(
            reference_quaternion(np.stack([d[1][0] for d in demos]), np.stack(Ws)), q_r
        )
        < 1e-9
    )
    # ζ of the initial states are centred at 0: q_r is their Riemannian mean (Eq. 17).
    zeta0 = np.stack([s[0, 9:] for s in states])
    np.testing.assert_allclose(zeta0.mean(axis=0), 0.0, atol=1e-9)
    assert all(s.shape == (len(d[0]), 12) for s, d in zip(states, demos, strict=True))
    assert q0.shape == (8, 4)


def test_strategy_masks_and_bad_inputs() -> None:
    assert observation_mask("A").sum() == 12
    np.testing.assert_array_equal(np.flatnonzero(observation_mask("B")), range(6, 12))
    np.testing.assert_array_equal(np.flatnonzero(observation_mask("C")), range(6))
    np.testing.assert_array_equal(np.flatnonzero(observation_mask("D")), [0, 1, 2])
    with pytest.raises(SystemStateError, match="strategy"):
        observation_mask("E")  # type: ignore[arg-type]
    with pytest.raises(SystemStateError, match=r"\(T, 6\)"):
        system_states(np.zeros((5, 5)), np.tile(np.eye(4), (5, 1, 1)), np.eye(4), [1, 0, 0, 0])
    with pytest.raises(SystemStateError, match="like image_states"):
        system_states(np.zeros((5, 6)), np.tile(np.eye(4), (4, 1, 1)), np.eye(4), [1, 0, 0, 0])
    with pytest.raises(SystemStateError, match=r"\(12,\)"):
        pose_from_system_state(np.zeros(11), np.eye(4), [1, 0, 0, 0])
    with pytest.raises(SystemStateError, match="same number"):
        demo_system_states([np.zeros((3, 6))], [], [np.eye(4)])
