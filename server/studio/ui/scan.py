"""Scan tab: model, placement, strategy, S2 method, breathing; Start / Stop; the outcome and
report. The Live panel (shared by every browser) shows the stage and the live plots of phase,
phase velocity, the progress along the demos' mean path (estimated and true) and the S1
image-state error (`ScanLive`)."""

from __future__ import annotations

import json
import math
from pathlib import PurePath
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from server.errors import ServerError
from server.studio.events import StudioEvent
from server.studio.scans import TRUTH_MASKS, ScanOptions

if TYPE_CHECKING:
    from server.studio.ui.context import TabContext

NEWEST = "newest"
SEG_OF_MODEL = "the model's (or newest)"
SEG_TRUTH = "ground truth (simulator)"
STAGE_NAMES = {
    "clear": "S1 · clearing the camera's view",
    "detect": "S1 · detecting markers",
    "move_above": "S1 · moving above the path",
    "approach": "S1 · approaching the skin",
    "settle": "S1 · settling the contact force",
    "s1": "S1 · initial positioning (search path)",
    "s2": "S2 · imitation",
    "retract": "retracting",
    "done": "done",
}
#: the S2 methods as the dropdown shows them (`server.pipelines.baselines.METHODS`)
METHOD_LABELS = ("enBIP", "ProMP", "DMP", "GMM/GMR", "replay (mean demo)")
_METHODS = dict(zip(METHOD_LABELS, ("enbip", "promp", "dmp", "gmr", "replay"), strict=True))


def method_label(method: str) -> str:
    """The dropdown label of a method name (the name itself for an unknown one)."""
    return next((label for label, name in _METHODS.items() if name == method), method)


def method_of(label: str) -> str:
    """The method name of a dropdown label (`enbip` for an unknown one)."""
    return _METHODS.get(label, "enbip")


#: The phase plot's series after time: the live status keys (`server.studio.scans`) and scale.
PHASE_PLOT_SERIES = (
    ("t_s", 1.0),
    ("phase", 1.0),
    ("phase_velocity", 20.0),
    ("progress", 1.0),
    ("true_progress", 1.0),
)


def phase_plot_data(history: list[dict[str, Any]]) -> tuple[np.ndarray, ...]:
    """The phase plot's columns from the scan's tick history: time, φ̄, φ̇ × 20, the progress
    along the demos' mean path at φ̄ and the true progress (nearest to the probe; #13). Ticks
    without a value (S1, or no estimate yet) are 0."""
    return tuple(
        np.nan_to_num(np.array([_nan(h.get(key)) for h in history]) * scale)
        for key, scale in PHASE_PLOT_SERIES
    )


class SharedPlots:
    """The scan plots' columns, built once per new tick (UI thread).

    The plots are in the Live panel every browser shares (`ScanLive`), so they are built once
    whatever the number of browsers, and only when the history has a new tick. The columns are
    float32, half the bytes each browser receives.
    """

    def __init__(self) -> None:
        self._key: tuple[int, int, float] | None = None
        self._value: tuple[tuple[np.ndarray, ...], tuple[np.ndarray, np.ndarray]] | None = None

    def get(
        self, history: Any
    ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, np.ndarray]] | None:
        """(phase plot columns, image-state error columns) of a scan history, None if short.

        Asked at 10 Hz, also after the scan has ended: the history (which the sim thread
        appends to meanwhile) is copied only when its length or its last tick has changed."""
        try:
            key = (id(history), len(history), float(history[-1].get("t_s", 0.0)))
        except IndexError:  # empty: no scan yet, or a new one cleared it
            return None
        if key == self._key:
            return self._value
        hist = list(history)
        if len(hist) < 2:
            return None
        phase = tuple(c.astype(np.float32) for c in phase_plot_data(hist))
        t = np.array([h["t_s"] for h in hist], dtype=np.float32)
        err = np.array([_nan(h.get("xi_error")) for h in hist])
        self._value = (phase, (t, np.nan_to_num(err).astype(np.float32)))
        self._key = key  # a tick appended meanwhile changes the next key: built again then
        return self._value


class ScanLive:
    """The scan's stage line and live plots (phase, progress; S1's image-state error), in the
    Live panel that every browser shares: drawn once per frame, whatever the number of
    browsers (UI thread).

    The stage line sits under the force plot; the plots have a tab of their own (`plots_tab`),
    so a browser draws them only while it shows that tab.

    Args:
        studio: the studio.
        gui: the server's GUI (the caller opens the Live panel's Live tab as the context).
        plots_tab: the Live panel's tab for the plots.
    """

    def __init__(self, studio: Any, gui: Any, plots_tab: Any) -> None:
        self.studio = studio
        self.plots = SharedPlots()
        self.stage_md = gui.add_markdown("**Stage:** idle")
        with plots_tab:
            self._add_plots(gui)
        self._last_stage = ""
        self._plotted: Any = None  # the columns shown last

    def _add_plots(self, gui: Any) -> None:
        self.phase_plot = gui.add_uplot(
            tuple(np.zeros(2) for _ in PHASE_PLOT_SERIES),
            (
                {"label": "t (s)"},
                {"label": "phase φ", "stroke": "#1864ab", "width": 2},
                {"label": "φ̇ ×20", "stroke": "#e67700"},
                {"label": "progress of φ", "stroke": "#2b8a3e", "dash": (6.0, 4.0)},
                {"label": "true progress", "stroke": "#c92a2a", "width": 2},
            ),
            title="Phase, phase velocity, and progress along the demos' mean path",
            aspect=2.2,
            scales={"x": {"time": False}, "y": {"auto": False, "range": (0.0, 1.05)}},
        )
        self.err_plot = gui.add_uplot(
            (np.zeros(2), np.zeros(2)),
            ({"label": "t (s)"}, {"label": "‖ξ−ξr‖ (S1)", "stroke": "#5f3dc4", "width": 2}),
            title="Image-state error",
            aspect=2.2,
            scales={"x": {"time": False}},
        )

    def update(self, *, plots: bool) -> None:
        """Stage and plots (UI thread)."""
        status = self.studio.scans.status()
        live = status.get("live") or {}
        if status.get("state") == "running":
            stage = str(live.get("stage", ""))
            text = f"**Stage:** {STAGE_NAMES.get(stage, stage or 'starting')}"
            if stage == "s2":  # which policy imitates: "S2 · imitation (ProMP)"
                text += f" ({method_label(str(status.get('options', {}).get('method', 'enbip')))})"
            if live.get("waypoint", -1) >= 0:
                text += f" · waypoint {live['waypoint']}"
            phase = live.get("phase")
            if phase is not None and math.isfinite(phase):
                text += f" · φ = {phase:.3f}"
            if live.get("message"):
                text += f"  \n{live['message']}"
        elif status.get("state") == "finished":
            text = f"**Stage:** finished — {status.get('outcome')}"
        else:
            text = "**Stage:** idle"
        if text != self._last_stage:
            self.stage_md.content = text
            self._last_stage = text
        if plots and status.get("state") in ("running", "finished"):
            self._plot()  # once more after the end: the plots end with the scan's last tick

    def _plot(self) -> None:
        got = self.plots.get(self.studio.scans.history)
        if got is None or got is self._plotted:
            return
        self.phase_plot.data, self.err_plot.data = got
        self._plotted = got


class ScanTab:
    """Autonomous scans for one browser."""

    def __init__(self, ctx: TabContext) -> None:
        self.ctx = ctx
        self.studio = ctx.studio
        self.client = ctx.client
        gui = ctx.client.gui
        act = ctx.action
        guard = ctx.guard
        self.model = act(gui.add_dropdown("Model", (NEWEST,), initial_value=NEWEST))
        self.placement = act(gui.add_dropdown("Placement", ("A", "B", "custom"), initial_value="A"))
        self.custom = act(gui.add_text("Custom x_m,y_m,yaw_deg", initial_value="-0.10,0.32,8"))
        self.strategy = act(gui.add_dropdown("Strategy", ("A", "B", "C", "D"), initial_value="A"))
        self.method = act(
            gui.add_dropdown(
                "S2 method",
                METHOD_LABELS,
                initial_value=METHOD_LABELS[0],
                hint="enBIP, or a baseline fitted on the same demos (ProMP, DMP, GMM/GMR, "
                "mean-demo replay); the first scan of a baseline fits it",
            )
        )
        self.seg = act(
            gui.add_dropdown("Segmentation", (SEG_OF_MODEL, SEG_TRUTH), initial_value=SEG_OF_MODEL)
        )
        self.breathing = act(
            gui.add_number("Breathing (mm)", initial_value=0.0, min=0.0, max=30.0, step=0.5)
        )
        self.start_btn = act(
            gui.add_button("Start scan", color="green", icon=viser.Icon.PLAYER_PLAY)
        )
        self.stop_btn = act(gui.add_button("Stop scan", icon=viser.Icon.PLAYER_STOP))
        self.wait_md = gui.add_markdown("", visible=False)
        self.live_md = gui.add_markdown(
            "The scan's stage is in the **Live** panel, under the force; its phase and image-state"
            " plots in that panel's **Phase** tab."
        )
        self.result_md = gui.add_markdown("")
        guard(self.refresh_models)()
        ctx.subscribe(StudioEvent.MODELS_CHANGED, lambda event: self.refresh_models())
        ctx.subscribe(StudioEvent.JOB_FINISHED, lambda event: self.refresh_gate())
        ctx.subscribe(StudioEvent.SCAN_FINISHED, lambda event: self._show_result(event.data["id"]))
        last = self.studio.scans.status()
        if last.get("state") == "finished":  # a browser that joins later sees the last outcome
            guard(self._show_result)(last["id"])

        @self.start_btn.on_click
        @guard
        def _(event: Any) -> None:
            placement = (
                self.custom.value if self.placement.value == "custom" else self.placement.value
            )
            model = "" if self.model.value == NEWEST else self.model.value
            seg = {SEG_OF_MODEL: "", SEG_TRUTH: TRUTH_MASKS}.get(self.seg.value, self.seg.value)
            opts = ScanOptions(
                model=model,
                placement=placement,
                strategy=self.strategy.value,
                breathing_mm=float(self.breathing.value),
                seg_model=seg,
                method=method_of(self.method.value),
            )
            rec = self.studio.start_scan(self.ctx.cid, opts)
            self.client.add_notification("Scan started", rec["id"], auto_close_seconds=3.0)

        @self.stop_btn.on_click
        @guard
        def _(event: Any) -> None:
            self.studio.stop_scan(self.ctx.cid)

    def waiting_for(self) -> str:
        """What a scan still needs, in words ("" when it can start)."""
        setup = self.studio.setup
        for part in ("enbip", "calibration"):
            if wait := setup.waiting_for(part):  # type: ignore[arg-type]
                return wait
        if not any(m["kind"] == "enbip" for m in self.studio.list_models()):
            return "an enBIP model: train one in the Train tab from demos labelled good"
        return ""

    def refresh_gate(self) -> None:
        """Enable Start when this browser holds control and the models exist; else say why."""
        waiting = self.waiting_for()
        self.start_btn.disabled = self.studio.access.holder != self.ctx.cid or bool(waiting)
        self.wait_md.content = (
            f"**Scan waits for** {waiting}; Start turns on by itself once it is there."
            if waiting
            else ""
        )
        self.wait_md.visible = bool(waiting)

    def refresh_models(self) -> None:
        """Reload the model lists (enBIP models; segmentation models)."""
        self.refresh_gate()
        models = self.studio.list_models()
        ids = [m["id"] for m in models if m["kind"] == "enbip"]
        current = self.model.value
        self.model.options = (NEWEST, *ids)
        self.model.value = current if current in (NEWEST, *ids) else NEWEST
        segs = (SEG_OF_MODEL, SEG_TRUTH, *(m["id"] for m in models if m["kind"] == "seg"))
        current = self.seg.value
        self.seg.options = segs
        self.seg.value = current if current in segs else SEG_OF_MODEL

    def _show_result(self, scan_id: str) -> None:
        try:
            rec = self.studio.scans.get(scan_id)
        except ServerError as exc:
            self.result_md.content = f"Cannot read the scan report: {exc}"
            return
        report = rec.get("report") or {}
        body = json.dumps(report, indent=1)[:3000]
        url = f"{self.ctx.api_url}/api/scans/{scan_id}"
        session = PurePath(str(report.get("session") or "")).name.removesuffix(".mcap")
        replay = f"replay it from the Library (session {session})" if session else "not recorded"
        self.result_md.content = (
            f"**Outcome:** {rec.get('outcome')} — {rec.get('message', '')}  \n"
            f"[scan report JSON]({url}) · {replay}\n\n```json\n{body}\n```"
        )


def _nan(value: Any) -> float:
    try:
        return float(value) if value is not None else math.nan
    except (TypeError, ValueError):
        return math.nan
