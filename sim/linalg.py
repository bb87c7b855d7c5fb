"""Small vector helpers the simulator calls in its inner loops (numpy only, no physics engine,
so that modules such as `sim.contact` stay importable without loading pybullet)."""

from __future__ import annotations

import math

import numpy as np


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis of (..., 3) arrays: `np.cross`'s arithmetic without its overhead.

    `np.cross` spends ~0.1 ms per call on axis bookkeeping, which the scan's IK (tens of thousands
    of 3-vector products per scan) felt as 15 % of its time.
    """
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def norm(v: np.ndarray) -> float:
    """The Euclidean norm of a real vector: `np.linalg.norm`'s arithmetic (the square root of
    the flattened array's dot product with itself, so the same bits) without its ~4 µs of
    dispatch, which the IK pays a few hundred times a tick."""
    x = v.ravel(order="K")
    return math.sqrt(x.dot(x))
