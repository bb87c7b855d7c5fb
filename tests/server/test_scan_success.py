"""Success means the phase reached done *and* the probe is on the standard plane."""

from dataclasses import MISSING, fields

import numpy as np
import pytest

from learner.scan import Outcome, ScanResult
from server.pipelines.evaluate_scan import summarise
from server.pipelines.scan_runner import PLANE_TOL_DEG, PLANE_TOL_MM, ScanReport, success_parts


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


def report(**kw: object) -> ScanReport:
    values: dict[str, object] = {}
    for f in fields(ScanReport):
        if f.name in kw or f.default is not MISSING:
            continue
        values[f.name] = {"bool": False, "str": "", "int": 0, "float": 0.0}.get(
            str(f.type), [0.0, 0.0, 0.0] if "position" in f.name else [1.0, 0.0, 0.0, 0.0]
        )
    return ScanReport(**{**values, **kw})  # type: ignore[arg-type]


def test_evaluate_scan_counts_both_parts_and_the_phase_errors() -> None:
    runs = [
        report(success=True, phase_done=True, plane_reached=True, phase_error_mean=0.02,
               phase_error_final=0.001),
        report(success=False, phase_done=False, plane_reached=True, phase_error_mean=0.1,
               phase_error_final=0.09),
        report(success=False, outcome="no_switch"),  # S2 never ran: NaN errors
    ]  # fmt: skip
    row = summarise(runs)
    assert (row["runs"], row["successes"], row["phase_done"], row["plane_reached"]) == (3, 1, 1, 2)
    assert row["phase_error_mean"] == pytest.approx(0.06)
    assert row["phase_error_final_max"] == pytest.approx(0.09)
