"""The viser studio: a shared scene, per-browser panels, and the UI thread that draws the loop.

Each browser gets its own panels (so watchers can be read-only while one browser holds
control); the 3D scene and the Live panel (ultrasound, force, status line) are shared. A UI
thread reads the newest tick snapshot and pushes it to the scene, the Live panel and every
browser's panels at up to 20 Hz; the sim thread never waits for a browser. Each frame is
encoded once and goes out as one message for every browser (`stream.py`); viser keeps only
the newest image for a connection that has not taken the last one, so a browser that falls
behind skips frames, and the rate drops while the loop misses ticks (`stream.RateGovernor`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np
import viser

from server.studio.errors import StudioError
from server.studio.studio import Studio
from server.studio.ui.context import LiveView
from server.studio.ui.fanout import share_broadcast_windows
from server.studio.ui.scan import ScanLive
from server.studio.ui.scene import StudioScene
from server.studio.ui.stream import FrameMaker, RateGovernor

log = logging.getLogger(__name__)

UI_RATE_HZ = 20.0
PLOT_EVERY = 2  # plots at 10 Hz
PLAN_PERIOD_S = 0.2  # the scan's plan redrawn at most at 5 Hz (at the full UI rate)
TRAIL_PERIOD_S = 1.0  # the commanded probe path, once a second while a scan runs
US_LABEL = "Ultrasound (green: liver mask)"  # the live image (watchers find it by this label)

#: Every icon of the studio's panels (a test checks the list against the sources). viser reads
#: an icon from its archive of ~4000 the first time it is used, ~27 ms of Python that holds the
#: interpreter lock while it parses the archive's index, and keeps it in a small cache. Read
#: here once at start: otherwise the first browser's panels cost ~0.6 s of it while the loop
#: runs, and browsers that join at once (before any of them has filled the cache) each pay it.
STUDIO_ICONS = (
    "books", "brain", "broadcast", "chart-line", "check", "hand-finger", "hand-grab",
    "hand-off", "hand-stop", "home", "player-pause", "player-play", "player-record",
    "player-stop", "restore", "scissors", "thumb-down", "thumb-up", "trash", "wave-sine", "x",
)  # fmt: skip


def warm_icons(icons: tuple[str, ...] = STUDIO_ICONS) -> int:
    """Fill viser's icon cache with `icons`; returns how many (0 where this viser has no
    such cache: then nothing is gained, and nothing is lost)."""
    try:
        from viser._icons import svg_from_icon
    except ImportError:
        return 0
    for name in icons:
        svg_from_icon(name)  # type: ignore[arg-type]
    return len(icons)


class StudioUI:
    """The viser side of the studio.

    Args:
        studio: the shared studio state.
        host: bind address.
        port: preferred port (viser moves to the next free one; read `port` after start).
        api_url: base URL of the REST API (for download links).
    """

    def __init__(
        self, studio: Studio, *, host: str = "127.0.0.1", port: int = 8080, api_url: str = ""
    ) -> None:
        self.studio = studio
        self.api_url = api_url.rstrip("/")
        share_broadcast_windows()  # each shared window encoded once for every browser
        warm_icons()  # before any browser's panels need them
        self.server = viser.ViserServer(
            host=host, port=port, label="LiverScan Studio", verbose=False
        )
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.scene = StudioScene(self.server)
        # The Live panel, one for every browser: each frame goes out as one message that viser
        # fans out, instead of one per browser (each browser's replay view is added to it)
        gui = self.server.gui
        self.live_panel = gui.add_panel()
        self.live_tab = self.live_panel.add_tab("Live", viser.Icon.WAVE_SINE)
        phase_tab = self.live_panel.add_tab("Phase", viser.Icon.CHART_LINE)
        # browsers connect on viser's worker threads, and a tab is a context one thread at a time
        self.live_tab_lock = threading.Lock()
        with self.live_tab:
            self.live_md = gui.add_markdown("")
            self.live = LiveView.add(
                gui, label=US_LABEL, force_title="Contact force", stroke="#d9480f"
            )
            self.scan_live = ScanLive(studio, gui, phase_tab)  # the scan's stage and plots
        self.live_panel.dock_left()
        self.live_panel.set_width(330)
        gui.main_panel.dock_right()
        self._live_shown = ""
        self.panels: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._generation = -1
        self.frames_sent = 0
        self.idle_frames = 0  # snapshots passed over while no browser was connected
        self.frames = FrameMaker()
        self.governor = RateGovernor(max_hz=UI_RATE_HZ)
        self._trail_drawn = 0
        self._trail_at = -math.inf
        self.plan_drawn = -1
        self._plan_at = -math.inf
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        studio.access.on_change(self._control_changed)
        self._unsubscribe = studio.on_notify(self._broadcast_notification)

    @property
    def port(self) -> int:
        """The port viser actually bound."""
        return int(self.server.get_port())

    def start(self) -> None:
        """Start the UI thread."""
        self._thread = threading.Thread(target=self._run, name="ui", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the UI thread and the viser server."""
        self._stop.set()
        self._unsubscribe()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.server.stop()

    # ---- clients ---------------------------------------------------------------------------
    def _connect(self, client: viser.ClientHandle) -> None:
        from server.studio.ui.panels import ClientPanels

        client.camera.position = (0.85, -0.35, 0.55)
        client.camera.look_at = (0.0, 0.25, -0.05)
        client.camera.up_direction = (0.0, 0.0, 1.0)
        panels = ClientPanels(self, client)
        with self._lock:
            self.panels[client.client_id] = panels
        if self.studio.access.open and self.studio.access.holder is None:
            try:
                self.studio.take_control(client.client_id)
            except StudioError:
                pass
        panels.refresh_control()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            panels = self.panels.pop(client.client_id, None)
        if panels is not None:
            panels.close()
        if self.studio.access.holder == client.client_id:
            self.studio.release_control(client.client_id)

    def _control_changed(self, holder: int | None) -> None:
        for panels in self._all_panels():
            panels.refresh_control()

    def _broadcast_notification(self, title: str, body: str, level: str) -> None:
        color = {"error": "red", "warning": "yellow"}.get(level, "blue")
        for panels in self._all_panels():
            try:
                panels.client.add_notification(title, body, color=color, auto_close_seconds=6.0)
            except Exception:  # a browser that is leaving must not keep the others uninformed
                log.exception("could not notify browser %s", panels.cid)

    def _all_panels(self) -> list[Any]:
        with self._lock:
            return list(self.panels.values())

    # ---- the UI thread -----------------------------------------------------------------------
    def _run(self) -> None:
        last_tick = -1
        n = 0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            period = self.governor.update(t0, self.studio.loop.missed_total)
            snap = self.studio.loop.wait_after(last_tick, timeout_s=0.5)
            if snap is None or snap.tick == last_tick:
                continue
            last_tick = snap.tick
            n += 1
            if not self._all_panels():  # nobody watches: no image or per-tick scene work
                self.frames.track(snap)
                self.idle_frames += 1
                try:  # the scan's plan and paths stay current (a few times a second at most)
                    self._draw_paths(snap)
                except Exception:
                    log.exception("UI update failed")
                continue
            try:
                self._draw(snap, plots=(n % PLOT_EVERY == 0))
            except Exception:
                log.exception("UI update failed")
            left = period - (time.perf_counter() - t0)
            if left > 0:
                self._stop.wait(left)

    def _draw(self, snap: Any, *, plots: bool) -> None:
        if snap.rig_generation != self._generation:
            self._generation = snap.rig_generation
            self.studio.loop.call(self.scene.set_phantom)
        mask = _mask_of(snap)
        frame = self.frames.make(snap, mask)  # encoded once, one message for every browser
        text = live_text(self.studio, snap)
        # every shared change of the frame in one window: each browser's connection wakes once
        # and takes bytes encoded once for all of them (`fanout.py`)
        with self.server.atomic():
            if plots:  # the shared scene at 10 Hz: every scene change costs each browser a render
                self.scene.update(snap.obs, mask=mask)
            self._draw_paths(snap)
            self.live.show_jpeg(frame.us_jpeg)
            if plots and frame.force_t_s.size >= 2:
                self.live.show_force(frame.force_t_s, frame.force_n)
            if text != self._live_shown:
                self.live_md.content = text
                self._live_shown = text
            self.scan_live.update(plots=plots)
        # each browser's own panels: most frames change nothing there (no atomic block, no
        # message); what does change (a take's tick count, a job's progress) is a few bytes
        for panels in self._all_panels():
            try:
                panels.update(snap)
            except Exception:
                log.exception("panel update failed")
        self.frames_sent += 1

    def _draw_paths(self, snap: Any) -> None:
        """The scan's plan (S1 search path and waypoints, enBIP's predicted future path and its
        spread) whenever the sim thread has read a new one, and the commanded probe path: S1
        (blue) and S2 (orange). Both stay after the scan ends.

        Every scene change goes to every browser (~20 messages for a plan), so they follow the
        UI rate the governor allows: at 20 Hz the plan is redrawn at most 5 times a second and
        the paths once a second; with the rate at its floor (many watchers), every 2 and 10 s.
        """
        now = time.perf_counter()
        slow = UI_RATE_HZ / max(self.governor.rate_hz, 1e-3)  # 1 while the loop keeps time
        plan = self.studio.scans.plan
        if plan.version != self.plan_drawn and now - self._plan_at >= PLAN_PERIOD_S * slow:
            self.plan_drawn = plan.version
            self._plan_at = now
            with self.server.atomic():
                self.scene.set_plan(plan)
        trail = list(self.studio.scans.trail)
        if len(trail) == self._trail_drawn:
            return
        if snap.controller == "scan" and now - self._trail_at < TRAIL_PERIOD_S * slow:
            return
        self._trail_drawn = len(trail)
        self._trail_at = now
        for key, stages, color in (
            ("s1_path", ("s1", "settle", "approach", "move_above"), (40, 120, 255)),
            ("s2_path", ("s2",), (255, 140, 0)),
        ):
            pts = [p for stage, p in trail if stage in stages]
            self.scene.extend_path(key, np.array(pts) if len(pts) >= 2 else None, color=color)


def live_text(studio: Any, snap: Any) -> str:
    """The Live panel's status line: mode, sim time, contact and force."""
    force = float(np.asarray(snap.obs.wrench_filtered)[2])
    mode = studio.mode
    if studio.estopped:
        mode = "**STOPPED** (emergency stop)"
    contact = "in contact" if snap.obs.in_contact else "no contact"
    return (
        f"Mode: {mode} · t = {snap.obs.t_s:.0f} s · {contact} · F = {force:4.1f} N"
        if math.isfinite(force)
        else f"Mode: {mode}"
    )


def _mask_of(snap: Any) -> np.ndarray | None:
    """The mask to overlay: the scan's segmentation when scanning, else the simulator truth."""
    mask = snap.status.get("mask") if snap.controller == "scan" else None
    if mask is None:
        mask = getattr(snap.obs, "liver_mask_truth", None)
    return None if mask is None else np.asarray(mask)
