"""The studio's phase plot shows the true progress beside the estimate (#13)."""

import math

import numpy as np

from server.studio.ui.scan import PHASE_PLOT_SERIES, phase_plot_data


def test_phase_plot_data_has_the_estimate_and_the_true_progress_per_tick() -> None:
    s1 = {"t_s": 0.0, "stage": "s1", "phase": math.nan, "phase_velocity": math.nan}
    s2 = [
        {
            "t_s": 1.0 + 0.05 * k,
            "stage": "s2",
            "phase": 0.1 * k,
            "phase_velocity": 0.004,
            "progress": 0.12 * k,
            "true_progress": 0.11 * k,
        }
        for k in range(3)
    ]
    cols = phase_plot_data([s1, *s2])
    assert len(cols) == len(PHASE_PLOT_SERIES) == 5
    t, phase, vel, progress, truth = cols
    np.testing.assert_allclose(t, [0.0, 1.0, 1.05, 1.1])
    np.testing.assert_allclose(phase, [0.0, 0.0, 0.1, 0.2])
    np.testing.assert_allclose(vel, [0.0, 0.08, 0.08, 0.08])  # φ̇ × 20
    np.testing.assert_allclose(progress, [0.0, 0.0, 0.12, 0.24])  # S1 has none: 0
    np.testing.assert_allclose(truth, [0.0, 0.0, 0.11, 0.22])


def test_the_plot_columns_are_built_once_per_tick_for_every_browser() -> None:
    from collections import deque

    from server.studio.ui.scan import SharedPlots

    history: deque = deque(
        {"t_s": 0.05 * k, "stage": "s2", "phase": 0.01 * k, "xi_error": 0.1} for k in range(5)
    )
    shared = SharedPlots()
    first = shared.get(history)
    assert first is not None and shared.get(history) is first  # a second browser: no rebuild
    phase, (t, err) = first
    assert all(c.dtype == np.float32 for c in (*phase, t, err))
    np.testing.assert_allclose(phase[1], [0.0, 0.01, 0.02, 0.03, 0.04], rtol=1e-6)
    history.append({"t_s": 0.25, "stage": "s2", "phase": 0.05, "xi_error": math.nan})
    second = shared.get(history)
    assert second is not first and second[1][1][-1] == 0.0 and len(second[1][0]) == 6
    assert SharedPlots().get(deque([history[0]])) is None  # one tick: nothing to plot yet


def test_the_plots_end_with_the_scans_last_tick_after_it_finishes() -> None:
    """The UI draws the plots at 10 Hz while a scan runs; the ticks after its last draw are
    drawn once the scan has finished, so the plot ends where the scan did."""
    from collections import deque
    from contextlib import nullcontext
    from types import SimpleNamespace

    from server.studio.ui.scan import ScanLive

    class Gui:  # the two calls ScanLive makes of viser's GUI API; handles keep what is set
        def add_markdown(self, content: str) -> SimpleNamespace:
            return SimpleNamespace(content=content)

        def add_uplot(self, data: tuple, series: tuple, **_: object) -> SimpleNamespace:
            return SimpleNamespace(data=data, series=series)

    history: deque = deque(
        {"t_s": 0.05 * k, "stage": "s2", "phase": 0.1 * k, "xi_error": 0.0} for k in range(4)
    )
    status = {"state": "running", "live": {"stage": "s2"}, "options": {"method": "enbip"}}
    studio = SimpleNamespace(scans=SimpleNamespace(history=history, status=lambda: status))
    live = ScanLive(studio, Gui(), nullcontext())
    live.update(plots=True)
    assert live.phase_plot.data[0][-1] == np.float32(0.15)
    history.append({"t_s": 0.2, "stage": "s2", "phase": 0.4, "xi_error": 0.0})  # the last tick
    status.update(state="finished", outcome="completed")
    live.update(plots=False)  # a frame without plots: only the stage line
    assert live.stage_md.content == "**Stage:** finished — completed"
    assert live.phase_plot.data[0][-1] == np.float32(0.15)
    live.update(plots=True)
    t, phase = live.phase_plot.data[:2]
    assert t[-1] == np.float32(0.2) and phase[-1] == np.float32(0.4)
    status.update(state="idle")
    history.clear()
    live.update(plots=True)  # no scan: the last one's plots stay
    assert live.phase_plot.data[0][-1] == np.float32(0.2)


def test_every_stage_of_the_scan_has_a_name_on_the_stage_line() -> None:
    from learner.scan.outcome import Stage
    from server.studio.ui.scan import STAGE_NAMES

    assert set(STAGE_NAMES) == {s.value for s in Stage}
    # every stage before S2 in the policy's order is part of S1 (the browser test reads them so)
    s1 = tuple(Stage)[: tuple(Stage).index(Stage.S2)]
    assert s1 == (
        Stage.CLEAR,
        Stage.DETECT,
        Stage.MOVE_ABOVE,
        Stage.APPROACH,
        Stage.SETTLE,
        Stage.S1,
    )
    assert all(STAGE_NAMES[s.value].startswith("S1 · ") for s in s1)
