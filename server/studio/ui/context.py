"""What a tab of the studio panels is given: the studio, its browser, the ways to act and to
listen to studio events, and the replay view of its Live panel. A tab gets nothing else, so it
cannot call another tab or set its parent's state; tabs learn of each other's changes through
the studio's events (`server.studio.events`)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import viser

from server.studio.events import Event, StudioEvent
from server.studio.studio import Studio
from server.studio.ui.notify import notify_errors

H = TypeVar("H")
F = TypeVar("F", bound=Callable[..., Any])


@dataclass
class LiveView:
    """An ultrasound image and a force plot.

    The studio's Live panel is one `LiveView` shared by every browser (the frame goes out once,
    `server.studio.ui.app`). Each browser also has its own, hidden below it, that a replay of a
    recorded session shows while it runs (`held`): a replay in one browser never covers the
    live view, in that browser or another.
    """

    us_image: Any
    force_plot: Any
    _held: bool = False

    @classmethod
    def add(
        cls, gui: Any, *, label: str, force_title: str, stroke: str, visible: bool = True
    ) -> LiveView:
        """An image and a force plot added to `gui`'s current container."""
        return cls(
            gui.add_image(
                np.zeros((256, 256, 3), np.uint8),
                label=label,
                format="jpeg",
                jpeg_quality=80,
                visible=visible,
            ),
            gui.add_uplot(
                (np.zeros(2), np.zeros(2)),
                ({"label": "t (s)"}, {"label": "force z (N)", "stroke": stroke, "width": 2}),
                title=force_title,
                aspect=1.6,
                scales={"x": {"time": False}, "y": {"auto": False, "range": (0.0, 25.0)}},
                visible=visible,
            ),
        )

    @property
    def held(self) -> bool:
        """Whether a replay is showing in this view (the view is visible only then when it is
        a browser's replay view)."""
        return self._held

    @held.setter
    def held(self, value: bool) -> None:
        self._held = bool(value)
        for handle in (self.us_image, self.force_plot):
            if handle is not None:
                handle.visible = self._held

    def show_image(self, image: np.ndarray) -> None:
        """Show an RGB frame."""
        self.us_image.image = image

    def show_jpeg(self, data: bytes) -> None:
        """Show a frame already encoded as JPEG (the live stream encodes once for every
        browser: `server.studio.ui.stream`)."""
        self.us_image._format = "jpeg"
        self.us_image._data = data

    def show_force(self, t_s: np.ndarray, force_n: np.ndarray) -> None:
        """Plot force over time."""
        self.force_plot.data = (t_s, force_n)


@dataclass
class TabContext:
    """One browser's handles for its tabs.

    Attributes:
        studio: the shared studio.
        client: the browser.
        api_url: base URL of the REST API (for links).
        action: registers an input that only the controlling browser may use.
        live: this browser's replay view (in the Live panel, hidden except while a replay runs).
    """

    studio: Studio
    client: viser.ClientHandle
    api_url: str
    action: Callable[[Any], Any]
    live: LiveView
    _unsubscribe: list[Callable[[], None]] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _closed: bool = False

    @property
    def cid(self) -> int:
        """The browser's viser client id."""
        return int(self.client.client_id)

    def guard(self, fn: F) -> F:
        """Wrap a callback: its errors become a notification in this browser."""
        return notify_errors(self.client)(fn)

    def subscribe(self, kind: StudioEvent, fn: Callable[[Event], None]) -> None:
        """Call `fn(event)` on each studio event of this kind until the browser leaves; errors
        become a notification in this browser."""
        with self._lock:
            if self._closed:
                return
            self._unsubscribe.append(self.studio.events.subscribe(kind, self.guard(fn)))

    def close(self) -> None:
        """The browser left: drop its subscriptions."""
        with self._lock:
            self._closed = True
            subs, self._unsubscribe = self._unsubscribe, []
        for unsubscribe in subs:
            unsubscribe()
