"""The person-like sonographer differs from the scripted one in speed, pauses, start."""

import numpy as np
import pytest

from sim.errors import SimError
from sim.phantom import Phantom
from sim.sonographer import (
    MAX_LINEAR_SPEED_M_S,
    person_like_demo,
    scripted_demo,
)
from sim.ultrasound import UltrasoundSim


@pytest.fixture(scope="module")
def lab() -> tuple[Phantom, UltrasoundSim]:
    phantom = Phantom("A")
    return phantom, UltrasoundSim(phantom, seed=0)


def speeds(demo) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.linalg.norm(np.diff(demo.T_base_probe[:, :3, 3], axis=0), axis=1) * demo.rate_hz


def test_person_like_demos_differ_in_speed_pauses_and_start(lab) -> None:  # type: ignore[no-untyped-def]
    phantom, us = lab
    starts, ratios = [], []
    for seed in range(3):
        base = scripted_demo(phantom, seed=seed, us=us)
        person = person_like_demo(phantom, seed=seed, us=us)
        np.testing.assert_allclose(person.T_base_probe[-1], base.T_base_standard, atol=1e-12)
        v, vb = speeds(person), speeds(base)
        assert v.max() <= MAX_LINEAR_SPEED_M_S * 1.01
        # pauses: more standing samples than the scripted demo has (its own pauses included)
        assert (v < 1e-6).sum() >= (vb < 1e-6).sum() + 5
        ratios.append(len(person.t_s) / len(base.t_s))
        starts.append(person.T_base_probe[0, :3, 3])
    assert np.ptp(ratios) > 0.05  # different durations relative to the scripted demos
    assert min(np.linalg.norm(a - b) for a in starts for b in starts if a is not b) > 1e-4
    again = person_like_demo(phantom, seed=1, us=us)
    np.testing.assert_array_equal(
        again.T_base_probe, person_like_demo(phantom, seed=1, us=us).T_base_probe
    )


def test_person_like_demo_rejects_a_bad_speed_range(lab) -> None:  # type: ignore[no-untyped-def]
    phantom, us = lab
    with pytest.raises(SimError, match="speed_range"):
        person_like_demo(phantom, seed=0, us=us, speed_range=(0.0, 1.0))
