"""The studio in headless chromium: record a demo by dragging the gizmo and find it in the
Library, watch a scan's stage and plots change, a second browser is read-only, the emergency
stop stops the arm. Each test saves screenshots of the panels it used."""

from __future__ import annotations

import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import expect

from learner.scan.outcome import Stage
from server.studio.scans import HISTORY_TICKS

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _wait(
    predicate: Any, timeout_s: float = 20.0, what: str = "condition", detail: Any = None
) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}" + (f"; {detail()}" if detail else ""))


#: the live stages before S2, the policy's own order ("" until the first tick's status)
S1_STAGES = ("", *(s.value for s in tuple(Stage)[: tuple(Stage).index(Stage.S2)]))


def _scan_stage(studio: Any) -> str:
    """The running scan's stage, or the scan's state once it is not running."""
    status = studio.scans.status()
    if status.get("state") != "running":
        return str(status.get("state"))
    return str((status.get("live") or {}).get("stage", ""))


def _project(client: Any, point: np.ndarray, width: float, height: float) -> tuple[float, float]:
    """Screen pixel of a base-frame point for the client's perspective camera."""
    cam = client.camera
    pos, look, up = (np.asarray(v, float) for v in (cam.position, cam.look_at, cam.up_direction))
    fwd = (look - pos) / np.linalg.norm(look - pos)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    v = np.asarray(point, float) - pos
    f = (height / 2) / math.tan(cam.fov / 2)
    z = float(v @ fwd)
    return width / 2 + f * float(v @ right) / z, height / 2 - f * float(v @ cam_up) / z


def _drag_gizmo_along_x(page: Any, client: Any, T: np.ndarray) -> bool:
    """Look at the probe from a known pose and drag the gizmo's x arrow by about 10 cm."""
    from server.studio.ui.record import GIZMO_SCALE

    client.camera.up_direction = (0.0, 0.0, 1.0)
    client.camera.position = T[:3, 3] + np.array([0.05, -0.45, 0.30])
    client.camera.look_at = T[:3, 3]  # after position: setting position moves look_at along
    page.wait_for_timeout(2000)
    box = page.locator("canvas").first.bounding_box()
    if box is None:
        return False
    x_axis = T[:3, 0]
    grab = _project(client, T[:3, 3] + 0.75 * GIZMO_SCALE * x_axis, box["width"], box["height"])
    ahead = _project(client, T[:3, 3] + 1.6 * GIZMO_SCALE * x_axis, box["width"], box["height"])
    page.mouse.move(box["x"] + grab[0], box["y"] + grab[1])
    page.mouse.down()
    for k in range(1, 6):  # few moves: each one is slow in software WebGL
        a = k / 5
        page.mouse.move(
            box["x"] + grab[0] + a * (ahead[0] - grab[0]),
            box["y"] + grab[1] + a * (ahead[1] - grab[1]),
        )
    page.mouse.up()
    return True


_PLOT_DATA_JS = """(title) => {
  const charts = ((window.__viserTestpoints || {}).uplots) || {};
  for (const {chart} of Object.values(charts)) {
    const head = chart.root.querySelector(".u-title");
    if (head === null || !head.textContent.includes(title)) continue;
    const cols = chart.data.map((c) => Array.from(c));
    return {n: cols[0].length, t_last: cols[0][cols[0].length - 1],
            maxima: cols.slice(1).map((c) => Math.max(...c))};
  }
  return null;
}"""


def _plot_data(page: Any, title: str) -> dict[str, Any] | None:
    """What the browser's uPlot chart of that title holds (viser's own test hook): its number
    of points, its last x and each series' maximum; None while it is not drawn."""
    return page.evaluate(_PLOT_DATA_JS, title)  # type: ignore[no-any-return]


def _plot_until(page: Any, title: str, ok: Any, timeout_s: float, what: str) -> dict[str, Any]:
    """Poll the browser's chart until `ok(data)`; the last data seen is in the error."""
    deadline = time.time() + timeout_s
    data = None
    while time.time() < deadline:
        data = _plot_data(page, title)
        if data is not None and ok(data):
            return data
        page.wait_for_timeout(500)
    raise AssertionError(f"timed out waiting for {what}; the browser's plot holds {data}")


def _moved_along_x(studio: Any, T: np.ndarray) -> bool:
    try:
        _wait(
            lambda: (studio.latest().obs.T_base_probe[:3, 3] - T[:3, 3]) @ T[:3, 0] > 0.01,
            timeout_s=10.0,
            what="the probe to follow the gizmo",
        )
    except AssertionError:
        return False
    return True


def _element_shot(locator: Any, tries: int = 5) -> bytes:
    """A screenshot of one element; again if the element was replaced meanwhile (a plot whose
    tab was just opened is drawn anew when its next data arrives)."""
    from playwright.sync_api import Error

    locator.wait_for(state="visible", timeout=20_000)
    for k in range(tries):
        try:
            return bytes(locator.screenshot())
        except Error as exc:
            if "not attached" not in str(exc) or k == tries - 1:
                raise
            locator.page.wait_for_timeout(300)
    raise AssertionError("unreachable")


def _shot(page: Any, name: str) -> None:
    import os
    from pathlib import Path

    folder = Path(os.environ.get("LIVERSCAN_SCREENSHOTS", "recordings/reports/screenshots"))
    folder.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(folder / f"{name}.png"))


def test_record_a_demo_by_dragging_and_find_it_in_the_library(open_page: Any, running: Any) -> None:
    studio = running.studio
    page = open_page()
    assert studio.access.holder == page.client_id
    client = running.ui.server.get_clients()[page.client_id]
    page.get_by_label("Hand guiding").check(force=True)
    _wait(lambda: studio.mode == "guide", what="guide mode")
    panels = running.ui.panels[page.client_id]
    _wait(lambda: panels.record.gizmo is not None, what="the gizmo")
    down = studio.latest().obs.T_base_probe.copy()
    down[2, 3] -= 0.12  # press onto the skin first; admittance then holds 14 N
    studio.set_guide_target(page.client_id, down)
    _wait(
        lambda: studio.latest().obs.in_contact and studio.latest().obs.wrench_filtered[2] > 8,
        timeout_s=30,
        what="contact",
    )
    T = studio.latest().obs.T_base_probe.copy()
    page.get_by_role("button", name="Stop", exact=True).click(force=True)  # nothing to stop
    page.get_by_text("nothing is recording: press Record first").first.wait_for(timeout=10_000)
    page.get_by_role("button", name="Record").click(force=True)
    _wait(lambda: studio.take.state == "recording", what="recording")
    for _attempt in range(3):  # a drag that misses the arrow in a slow software render retries
        T = studio.latest().obs.T_base_probe.copy()
        if _drag_gizmo_along_x(page, client, T) and _moved_along_x(studio, T):
            break
    else:
        raise AssertionError("dragging the gizmo never moved the probe")
    moved = studio.latest().obs.T_base_probe[:3, 3] - T[:3, 3]
    assert moved @ T[:3, 0] > 0.01  # it moved the way it was dragged
    _wait(lambda: studio.take.ticks >= 40, what="two seconds of recording")
    client.camera.position = (0.85, -0.35, 0.55)
    client.camera.look_at = (0.0, 0.25, -0.05)
    page.wait_for_timeout(1500)
    _shot(page, "record")
    page.get_by_role("button", name="Stop", exact=True).click(force=True)
    _wait(lambda: studio.take.state == "stopped", what="the take to stop")
    page.get_by_role("button", name="Keep").click(force=True)
    _wait(lambda: studio.take.state == "idle", what="the take to be kept")
    sessions = studio.list_sessions()
    assert len(sessions) == 1 and sessions[0]["source"] == "browser"
    assert sessions[0]["ticks"] >= 40
    page.get_by_role("tab", name="Library").click(force=True)
    page.get_by_text(sessions[0]["id"]).first.wait_for(timeout=10_000)
    studio.label_session(None, sessions[0]["id"], outcome="bad")  # not through this browser
    _wait(lambda: "**bad**" in panels.library.info_md.content, what="the Library to refresh")
    page.get_by_role("button", name="Replay").click(force=True)
    page.get_by_text("Replay t =").first.wait_for(timeout=20_000)  # the timeline plays
    # the replay plays in this browser's own view, under the live one every browser shares
    page.get_by_text("Replay: ultrasound").first.wait_for(timeout=10_000)
    assert panels.live.held and panels.live.us_image.visible
    assert running.ui.live.us_image.visible
    page.wait_for_timeout(1500)
    _shot(page, "library")


def test_a_second_browser_is_read_only(open_page: Any, running: Any) -> None:
    studio = running.studio
    first = open_page()
    one_browser = studio.events.subscriber_count()
    second = open_page()
    assert studio.events.subscriber_count() - one_browser >= 3  # its tabs listen to the studio
    assert studio.access.holder == first.client_id
    second.get_by_text("you are watching (read-only)").wait_for(timeout=10_000)
    first.get_by_text("you hold control").wait_for(timeout=10_000)
    for name in ("Record", "Keep"):
        expect(second.get_by_role("button", name=name, exact=True)).to_be_disabled()
    expect(first.get_by_role("button", name="Record", exact=True)).to_be_enabled()
    expect(second.get_by_label("Hand guiding")).to_be_disabled()
    with pytest.raises(Exception, match="read-only"):
        studio.start_recording(second.client_id)
    _shot(second, "watcher")
    first.get_by_role("button", name="Release control").click(force=True)
    second.get_by_text("free — take it to act").wait_for(timeout=10_000)
    second.get_by_role("button", name="Take control").click(force=True)
    _wait(lambda: studio.access.holder == second.client_id, what="control to move")
    expect(second.get_by_role("button", name="Record", exact=True)).to_be_enabled(timeout=10_000)
    expect(first.get_by_role("button", name="Record", exact=True)).to_be_disabled(timeout=10_000)
    first.get_by_text("you are watching (read-only)").wait_for(timeout=10_000)
    second.context.close()
    _wait(lambda: second.client_id not in running.ui.panels, what="the second browser to leave")
    assert studio.events.subscriber_count() == one_browser  # its subscriptions left with it


def test_emergency_stop_stops_the_arm(open_page: Any, running: Any) -> None:
    studio = running.studio
    page = open_page()
    if studio.access.holder is None:
        studio.take_control(page.client_id)
    T = studio.latest().obs.T_base_probe.copy()
    far = T.copy()
    far[:3, 3] += [0.0, 0.15, 0.05]
    studio.set_guide_target(None, far)
    _wait(lambda: np.abs(studio.latest().obs.joint_velocities).max() > 0.05, what="the arm to move")
    page.get_by_role("button", name="EMERGENCY STOP").click(force=True)
    _wait(lambda: studio.estopped, what="the stop")
    page.get_by_text("STOPPED").first.wait_for(timeout=10_000)
    time.sleep(0.5)
    p0 = studio.latest().obs.T_base_probe[:3, 3].copy()
    time.sleep(1.0)
    obs = studio.latest().obs
    assert studio.mode == "idle"
    assert np.abs(obs.joint_velocities).max() < 1e-2
    assert np.linalg.norm(obs.T_base_probe[:3, 3] - p0) < 1e-3
    assert np.linalg.norm(obs.T_base_probe[:3, 3] - far[:3, 3]) > 0.02  # it did not arrive
    _shot(page, "emergency_stop")


def test_a_real_scan_shows_its_stage_plots_and_report(
    open_page: Any, running: Any, scan_ready: str
) -> None:
    """`run_scan` itself (S1 then S2 with the enBIP model of `scan_ready`), started from the
    Scan panel with the simulator's ground-truth masks (no segmentation network is trained)."""
    studio = running.studio
    page = open_page()
    if studio.access.holder is None:
        studio.take_control(page.client_id)
    page.get_by_role("tab", name="Scan").click(force=True)
    page.get_by_label("Segmentation").first.click(force=True)
    page.get_by_role("option", name="ground truth (simulator)").click(force=True)
    panels = running.ui.panels[page.client_id]
    _wait(lambda: panels.scan.seg.value == "ground truth (simulator)", what="the mask choice")
    page.get_by_role("button", name="Start scan").click(force=True)
    _wait(lambda: studio.scans.running, what="the scan to start")
    assert studio.scans.current["options"]["seg_model"] == "truth"

    # The simulator is held in S1 while the browser draws it. The scan runs on simulated time,
    # so it goes on where it stood; a browser on a loaded machine (CI's other worker and
    # Chromium's software render share two cores) could otherwise first draw the plot after S2
    # had begun or even ended, and the S1 read below would not be S1's (CI: 339.85 > 339.85).
    def plotted_s1() -> bool:  # the UI has sent this scan's S1 ticks to the phase plot
        times = running.ui.scan_live.phase_plot.data[0]
        return (
            _scan_stage(studio) in S1_STAGES[1:]
            and len(times) > 2
            and float(times[-1]) >= float(studio.scans.history[0]["t_s"]) - 1e-3
        )

    _wait(
        plotted_s1,
        60.0,
        what="the scan's first S1 ticks in the plot",
        detail=lambda: f"the scan's status: {studio.scans.status()}",
    )
    live_tab = page.get_by_role("tab", name="Live")
    phase_tab = page.get_by_role("tab", name="Phase")  # the Live panel's plots
    title = "Phase, phase velocity, and progress"
    plot = page.locator(".uplot", has_text=title)
    studio.loop.paused = True  # between ticks: the tick under way, if any, still ends
    try:
        time.sleep(0.5)
        assert _scan_stage(studio) in S1_STAGES[1:], studio.scans.status()
        first_t = float(studio.scans.history[0]["t_s"])  # the scan's first tick
        page.get_by_text(re.compile(r"S1 · ")).first.wait_for(timeout=60_000)
        assert studio.mode == "scan"
        _shot(page, "scan_s1")
        phase_tab.click(force=True)
        # the plot as last drawn (the UI draws plots every few ticks): this scan's, all S1
        s1 = _plot_until(
            page, title, lambda d: d["t_last"] >= first_t - 1e-3, 60.0, "the scan's S1 ticks"
        )
        assert s1["n"] >= 2 and s1["maxima"][0] == 0.0, s1  # no phase in S1
        s1_plot = _element_shot(plot)
    finally:
        studio.loop.paused = False
    live_tab.click(force=True)  # the stage line is in the Live tab, under the force plot
    # The studio leaves S1 for S2. S1 is ~12 s of simulated time, which beside Chromium's
    # software render on two cores took 24-42 s here (the error says where the scan stands).
    _wait(
        lambda: _scan_stage(studio) not in S1_STAGES,
        240.0,
        what="the scan to leave S1",
        detail=lambda: f"the scan's status: {studio.scans.status()}",
    )
    ticks = tuple(studio.scans.history)  # a copy: the sim thread appends to it
    assert Stage.S2.value in {h["stage"] for h in ticks}, studio.scans.status()
    # The browser shows S2's stage line. A browser on a loaded machine (CI's other worker and
    # Chromium's software render share two cores) can fall as far behind as S2 lasts (~15 s);
    # viser then sends only the newest text, and that browser's next line is the outcome's.
    # S2 reaching this browser is what its phase plot shows (below), which keeps every tick.
    stage_line = page.get_by_text("S2 · imitation (enBIP)")
    stage_line.or_(page.get_by_text(re.compile(r"finished — "))).first.wait_for(timeout=60_000)
    phase_tab.click(force=True)
    # S2's phase reaches the browser's plot. S2 lasts about 15 s; a browser on a loaded
    # machine (CI's other worker and Chromium's software render share two cores) can fall
    # that far behind, and viser then sends only the latest data: the plot may first show S2
    # with the scan already over, so this asks what it shows, not that it moved while polled.
    s2 = _plot_until(page, title, lambda d: d["maxima"][0] > 0.2, 60.0, "S2's phase in the plot")
    # The plot holds the last HISTORY_TICKS ticks (20 s at 20 Hz): a slow S1 can fill it before
    # the first read, so it is its last time that moves on, and its length never shrinks.
    assert s2["t_last"] > s1["t_last"] and HISTORY_TICKS >= s2["n"] >= s1["n"]
    live_tab.click(force=True)
    assert studio.scans.plan.waypoints_m is not None and studio.scans.plan.future is not None
    client = running.ui.server.get_clients()[page.client_id]
    probe = studio.latest().obs.T_base_probe[:3, 3]
    client.camera.position = probe + np.array([0.12, -0.22, 0.16])  # close: paths and fan
    client.camera.look_at = probe
    page.wait_for_timeout(1500)
    _shot(page, "scan_s2")
    # the loop runs the simulator at 0.3-0.6x real time beside this browser's software render
    # on two cores (a slower CI machine less): S2's ~15 s of simulated time can take a minute
    _wait(
        lambda: not studio.scans.running,
        300.0,
        what="the scan to finish",
        detail=lambda: f"the scan's status: {studio.scans.status()}",
    )
    page.get_by_text(re.compile(r"finished — ")).first.wait_for(timeout=60_000)
    status = studio.scans.status()
    record = studio.scans.get(status["id"])
    report = record["report"]
    # the plot ends with the scan's last tick and its last phase, and is drawn: not as in S1
    last_t = float(studio.scans.history[-1]["t_s"])
    phase_tab.click(force=True)
    end = _plot_until(
        page, title, lambda d: abs(d["t_last"] - last_t) < 1e-3, 60.0, "the scan's last tick"
    )
    assert end["maxima"][0] == pytest.approx(report["final_phase"], abs=0.02)
    assert _element_shot(plot) != s1_plot
    live_tab.click(force=True)
    assert report["model"] == scan_ready and report["seg_model"] == "truth"
    assert report["stage_switch_tick"] > 0 and report["inference_steps"] > 0  # S1 then S2
    page.get_by_text(f"Outcome: {record['outcome']}").first.wait_for(timeout=10_000)
    page.get_by_text('"stage_switch_tick"').first.wait_for(timeout=10_000)  # the JSON report
    session = Path(record["session"])
    assert session.is_file() and session.parent == studio.data_root / "sessions"
    page.get_by_text(f"replay it from the Library (session {session.stem})").first.wait_for(
        timeout=10_000
    )
    assert session.stem in {s["id"] for s in studio.list_sessions()}
    _shot(page, "scan_done")
