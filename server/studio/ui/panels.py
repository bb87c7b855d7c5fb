"""One browser's panels: control, emergency stop, live ultrasound and force, and the Record,
Library, Train and Scan tabs. Watchers get the same panels with every action disabled.

Each tab gets a `TabContext` (the studio, this browser, the live view), not the panels: tabs
hear of each other's changes through studio events.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import viser

from server.studio.ui.context import LiveView, TabContext
from server.studio.ui.library import LibraryTab
from server.studio.ui.notify import notify_errors
from server.studio.ui.record import RecordTab
from server.studio.ui.scan import ScanTab
from server.studio.ui.setup import SetupStrip
from server.studio.ui.train import TrainTab

REPLAY_LABEL = "Replay: ultrasound (green: liver mask)"

if TYPE_CHECKING:
    from server.studio.ui.app import StudioUI


class ClientPanels:
    """The GUI of one connected browser.

    Args:
        ui: the studio UI.
        client: the browser.
    """

    def __init__(self, ui: StudioUI, client: viser.ClientHandle) -> None:
        self.ui = ui
        self.studio = ui.studio
        self.client = client
        self.cid = client.client_id
        self.guard = notify_errors(client)
        self.actions: list[Any] = []  # inputs a watcher may not use
        gui = client.gui
        self.setup: SetupStrip | None = None  # made once the tab context exists (below)
        self.control_md = gui.add_markdown("**Control:** …")
        self.token_in = gui.add_text(
            "Access token", initial_value="", visible=not self.studio.access.open
        )
        self.take_btn = gui.add_button("Take control", icon=viser.Icon.HAND_GRAB)
        self.release_btn = gui.add_button("Release control", icon=viser.Icon.HAND_OFF)
        self.estop_btn = gui.add_button("EMERGENCY STOP", color="red", icon=viser.Icon.HAND_STOP)
        # the Live panel (docked left of the 3D scene) is shared by every browser and drawn
        # once per frame (`StudioUI`); this browser's replay view sits in it, hidden except while
        # a replay of a recorded session runs
        with ui.live_tab_lock, ui.live_tab:
            self.live = LiveView.add(
                gui,
                label=REPLAY_LABEL,
                force_title="Replay: contact force",
                stroke="#1c7ed6",
                visible=False,
            )
        self.ctx = TabContext(self.studio, client, ui.api_url, self.action, self.live)
        self.setup = SetupStrip(self.ctx, order=self.control_md.order - 1)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Record", viser.Icon.HAND_FINGER):
            self.record = RecordTab(self.ctx)
        with tabs.add_tab("Library", viser.Icon.BOOKS):
            self.library = LibraryTab(self.ctx)
        with tabs.add_tab("Train", viser.Icon.BRAIN):
            self.train = TrainTab(self.ctx)
        with tabs.add_tab("Scan", viser.Icon.PLAYER_PLAY):
            self.scan = ScanTab(self.ctx)

        @self.take_btn.on_click
        @self.guard
        def _(event: Any) -> None:
            token = self.token_in.value or None
            self.studio.take_control(self.cid, token)

        @self.release_btn.on_click
        @self.guard
        def _(event: Any) -> None:
            self.record.stop_gizmo()
            self.studio.release_control(self.cid)

        @self.estop_btn.on_click
        @self.guard
        def _(event: Any) -> None:
            self.record.stop_gizmo()
            self.studio.emergency_stop(self.cid)

    # ---- control -----------------------------------------------------------------------------
    @property
    def in_control(self) -> bool:
        """Whether this browser holds control."""
        return self.studio.access.holder == self.cid

    def refresh_control(self) -> None:
        """Show who holds control; enable or disable every action."""
        holder = self.studio.access.holder
        if holder == self.cid:
            text = "**Control:** you hold control"
        elif holder is None:
            text = "**Control:** free — take it to act"
        else:
            text = f"**Control:** browser {holder} — you are watching (read-only)"
        self.control_md.content = text
        mine = self.in_control
        self.take_btn.visible = not mine
        self.take_btn.disabled = holder not in (None, self.cid)
        self.release_btn.visible = mine
        for handle in self.actions:
            handle.disabled = not mine
        self.train.refresh_gate()
        self.scan.refresh_gate()
        if not mine:
            self.record.stop_gizmo()

    def action(self, handle: Any) -> Any:
        """Register an input that only the controlling browser may use."""
        self.actions.append(handle)
        handle.disabled = not self.in_control
        return handle

    # ---- live --------------------------------------------------------------------------------
    def update(self, snap: Any) -> None:
        """Draw one tick in this browser's tabs (UI thread); the Live panel is drawn once for
        every browser (`StudioUI`)."""
        self.record.update(snap)
        self.library.update(snap)
        self.train.update()
        if self.setup is not None:
            self.setup.update()

    def close(self) -> None:
        """The browser left: its event subscriptions end with it."""
        self.ctx.close()
        self.record.stop_gizmo(local_only=True)
        self.library.close()

    def now(self) -> float:
        """Wall clock (seconds)."""
        return time.time()
