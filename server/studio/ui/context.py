"""What a tab of the studio panels is given: the studio, its browser, the ways to act and to
listen to studio events, and the live view a replay may borrow. A tab gets nothing else, so it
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
    """The Live panel's ultrasound image and force plot; a replay holds them while it runs."""

    us_image: Any
    force_plot: Any
    held: bool = False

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
        live: the Live panel's view.
        plots: the scan plots' columns shared by every browser (`scan.SharedPlots`).
    """

    studio: Studio
    client: viser.ClientHandle
    api_url: str
    action: Callable[[Any], Any]
    live: LiveView
    plots: Any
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
