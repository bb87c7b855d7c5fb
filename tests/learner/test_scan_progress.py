"""The true progress along the demos' mean path."""

import numpy as np
import pytest

from learner.enbip import EnBIP
from learner.scan.progress import MeanPathProgress


def demos_with_a_hold(n: int = 6) -> list[np.ndarray]:
    """Demos whose position moves 10 cm along x over 70 % of the time, then holds."""
    rng = np.random.default_rng(0)
    out = []
    for T in rng.integers(180, 220, n):
        tau = np.linspace(0, 1, T)
        y = np.zeros((T, 12))
        y[:, 6] = 0.1 * np.minimum(tau / 0.7, 1.0)  # p_x in W
        y[:, 7] = 0.001 * rng.standard_normal()
        out.append(y)
    return out


def test_the_mean_path_is_measured_by_arc_length() -> None:
    prog = MeanPathProgress(EnBIP.fit(demos_with_a_hold()))
    assert prog.length_m == pytest.approx(0.1, rel=0.05)
    assert prog.of_phase(0.35) == pytest.approx(0.5, abs=0.03)
    assert prog.of_phase([0.0, 0.85, 1.0]) == pytest.approx([0.0, 1.0, 1.0], abs=0.03)
    assert prog.of_position([0.05, 0.0, 0.0]) == pytest.approx(0.5, abs=0.03)


def test_an_estimate_on_the_probe_has_no_error_and_a_stalled_one_has_the_gap() -> None:
    prog = MeanPathProgress(EnBIP.fit(demos_with_a_hold()))
    phase = np.linspace(0.0, 1.0, 50)
    p_W = prog.path_W[np.searchsorted(prog.phase_grid, phase)]
    assert np.all(prog.errors(phase, p_W) < 2e-3)  # grid of 1001 phases
    stalled = np.minimum(phase, 0.28)  # the phase stalls while the probe moves on
    err = prog.errors(stalled, p_W)
    assert err[-1] == pytest.approx(1.0 - 0.4, abs=0.03)  # s(0.28) = 0.4, the probe at the end
