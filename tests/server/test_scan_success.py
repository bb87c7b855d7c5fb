"""Issue #13: success means the phase reached done *and* the probe is on the standard plane."""

import numpy as np

from learner.scan import Outcome, ScanResult
from server.pipelines.scan_runner import PLANE_TOL_DEG, PLANE_TOL_MM, success_parts


def result(outcome: Outcome, phase: float) -> ScanResult:
    return ScanResult(
        outcome=outcome,
        message="",
        ticks=400,
        stage_switch_tick=200,
        switch_waypoint=90,
        inference_steps=200,
        final_phase=phase,
        T_base_probe_final=np.eye(4),
    )


def test_a_short_phase_on_the_plane_is_a_failure_and_says_which_part_failed() -> None:
    assert (PLANE_TOL_MM, PLANE_TOL_DEG) == (3.0, 3.0)
    assert success_parts(result(Outcome.END_REACHED, 0.91), 1.0, 0.5) == (False, True)


def test_a_done_phase_off_the_plane_is_a_failure() -> None:
    assert success_parts(result(Outcome.COMPLETED, 0.98), 3.5, 0.5) == (True, False)
    assert success_parts(result(Outcome.COMPLETED, 0.98), 1.0, 3.2) == (True, False)
    assert success_parts(result(Outcome.COMPLETED, 0.98), float("nan"), 0.0) == (True, False)


def test_done_on_the_plane_is_a_success() -> None:
    assert success_parts(result(Outcome.COMPLETED, 0.985), 2.9, 2.9) == (True, True)
    assert success_parts(result(Outcome.FORCE_LIMIT, 0.99), 1.0, 1.0) == (False, True)
