"""Record tab: hand guiding with a gizmo at the probe, Record / Stop, Keep or Discard."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.transforms as vtf

from server.studio.ui.notify import show_error
from server.studio.ui.scene import wxyz_from_matrix

if TYPE_CHECKING:
    from server.studio.ui.context import TabContext

GIZMO_SCALE = 0.12
FOLLOW_AFTER_S = 1.0  # after a drag ends the gizmo snaps back to the probe


class RecordTab:
    """Kinesthetic recording for one browser."""

    def __init__(self, ctx: TabContext) -> None:
        self.ctx = ctx
        self.studio = ctx.studio
        self.client = ctx.client
        gui = ctx.client.gui
        act = ctx.action
        guard = ctx.guard
        gui.add_markdown(
            "Drag the gizmo at the probe to guide the arm by hand; admittance "
            "holds the contact force."
        )
        self.guide_cb = act(gui.add_checkbox("Hand guiding", initial_value=False))
        self.hold_cb = act(gui.add_checkbox("Hold contact force (14 N)", initial_value=True))
        self.home_btn = act(gui.add_button("Home", icon=viser.Icon.HOME))
        self.record_btn = act(gui.add_button("Record", color="red", icon=viser.Icon.PLAYER_RECORD))
        self.stop_btn = act(gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP))
        self.outcome = act(
            gui.add_dropdown("Outcome", ("good", "bad", "unlabelled"), initial_value="good")
        )
        self.notes = act(gui.add_text("Notes", initial_value=""))
        self.keep_btn = act(gui.add_button("Keep", color="green", icon=viser.Icon.CHECK))
        self.discard_btn = act(gui.add_button("Discard", icon=viser.Icon.TRASH))
        self.status_md = gui.add_markdown("Not recording.")
        self._gizmo: Any = None
        self._dragging = False
        self._drag_end_s = 0.0
        self._lock = threading.Lock()
        self._last_status = ""

        @self.guide_cb.on_update
        @guard
        def _(event: Any) -> None:
            if event.client is None:  # set by the studio itself (control lost, e-stop)
                return
            if self.guide_cb.value:
                self.studio.start_guiding(self.ctx.cid, hold_contact=self.hold_cb.value)
                self._show_gizmo()
            else:
                self.stop_gizmo()
                self.studio.stop_guiding(self.ctx.cid)

        @self.hold_cb.on_update
        @guard
        def _(event: Any) -> None:
            if self.studio.guide is not None:
                self.studio.guide.hold_contact = bool(self.hold_cb.value)

        @self.home_btn.on_click
        @guard
        def _(event: Any) -> None:
            self.stop_gizmo()
            self.studio.home(self.ctx.cid)

        @self.record_btn.on_click
        @guard
        def _(event: Any) -> None:
            sid = self.studio.start_recording(self.ctx.cid, notes=self.notes.value)
            self.client.add_notification("Recording", sid, auto_close_seconds=3.0)

        @self.stop_btn.on_click
        @guard
        def _(event: Any) -> None:
            ticks = self.studio.stop_recording(self.ctx.cid)
            self.client.add_notification(
                "Stopped",
                f"{ticks} ticks ({ticks / 20:.1f} s): keep or discard the take",
                auto_close_seconds=4.0,
            )

        @self.keep_btn.on_click
        @guard
        def _(event: Any) -> None:
            kept = self.studio.keep_recording(
                self.ctx.cid, outcome=self.outcome.value, notes=self.notes.value
            )
            self.client.add_notification(
                "Kept",
                f"{kept['id']} ({kept['ticks']} ticks, {kept['outcome']})",
                color="green",
                auto_close_seconds=5.0,
            )

        @self.discard_btn.on_click
        @guard
        def _(event: Any) -> None:
            self.studio.discard_recording(self.ctx.cid)
            self.client.add_notification(
                "Discarded", "the take was deleted", auto_close_seconds=3.0
            )

    # ---- gizmo -------------------------------------------------------------------------------
    def _show_gizmo(self) -> None:
        snap = self.studio.latest()
        if snap is None:
            return
        T = np.asarray(snap.obs.T_base_probe)
        with self._lock:
            if self._gizmo is not None:
                return
            gizmo = self.client.scene.add_transform_controls(
                "/guide_gizmo",
                scale=GIZMO_SCALE,
                line_width=3.0,
                depth_test=False,
                position=T[:3, 3],
                wxyz=wxyz_from_matrix(T[:3, :3]),
            )
            self._gizmo = gizmo

        @gizmo.on_update
        def _(event: Any) -> None:
            if event.phase == "start":
                self._dragging = True
            try:
                R = vtf.SO3(np.asarray(gizmo.wxyz)).as_matrix()
                T_target = np.eye(4)
                T_target[:3, :3] = R
                T_target[:3, 3] = np.asarray(gizmo.position)
                self.studio.set_guide_target(self.ctx.cid, T_target)
            except Exception as exc:
                show_error(self.client, exc, title="Cannot guide")
            if event.phase == "end":
                self._dragging = False
                self._drag_end_s = time.time()

    def stop_gizmo(self, *, local_only: bool = False) -> None:
        """Remove this browser's gizmo (and untick hand guiding)."""
        with self._lock:
            gizmo, self._gizmo = self._gizmo, None
        if gizmo is not None:
            try:
                gizmo.remove()
            except Exception:
                pass
        if not local_only and self.guide_cb.value:
            self.guide_cb.value = False

    @property
    def gizmo(self) -> Any:
        """This browser's gizmo handle, if guiding."""
        return self._gizmo

    # ---- live --------------------------------------------------------------------------------
    def update(self, snap: Any) -> None:
        """Follow the probe with the gizmo when not dragging; show the take's state."""
        gizmo = self._gizmo
        if (
            gizmo is not None
            and not self._dragging
            and time.time() - self._drag_end_s > FOLLOW_AFTER_S
        ):
            T = np.asarray(snap.obs.T_base_probe)
            if np.linalg.norm(np.asarray(gizmo.position) - T[:3, 3]) > 1e-4:
                gizmo.position = T[:3, 3]
                gizmo.wxyz = wxyz_from_matrix(T[:3, :3])
        if gizmo is not None and self.studio.guide is None:
            self.stop_gizmo()  # guidance ended elsewhere (emergency stop, a scan)
        take = self.studio.take
        text = {
            "idle": "Not recording.",
            "recording": f"● Recording {take.session_id}: {take.ticks} ticks",
            "stopped": f"Stopped {take.session_id} after {take.ticks} ticks: Keep or Discard",
        }[str(take.state)]
        if take.error:
            text += f"\n\nRecorder error: {take.error}"
        guide = self.studio.guide
        if guide is not None and guide.last_error:
            text += f"\n\nGuidance held: {guide.last_error}"
        if text != self._last_status:
            self.status_md.content = text
            self._last_status = text
