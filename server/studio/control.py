"""Who may act: access token and the one browser that holds control (DESIGN.md §6).

Many browsers may watch; exactly one holds control at a time. When the studio has an access
token, taking control and every mutating API call need it; without a token (loopback) the
first browser to connect gets control and anyone may take it when it is free.
"""

from __future__ import annotations

import hmac
import ipaddress
import threading
from collections.abc import Callable

from server.studio.errors import NotInControl

LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1"}


def is_loopback(host: str) -> bool:
    """Whether a bind address only accepts connections from this machine."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class AccessControl:
    """The access token and the control holder.

    Args:
        token: the access token, or None for an open (loopback) studio.
    """

    def __init__(self, token: str | None) -> None:
        self.token = token or None
        self._holder: int | None = None
        self._lock = threading.Lock()
        self._listeners: list[Callable[[int | None], None]] = []

    @property
    def open(self) -> bool:
        """No token: every caller is trusted."""
        return self.token is None

    def token_ok(self, token: str | None) -> bool:
        """Whether `token` grants write access (always true for an open studio)."""
        if self.token is None:
            return True
        return token is not None and hmac.compare_digest(token.encode(), self.token.encode())

    @property
    def holder(self) -> int | None:
        """Id of the browser client holding control, or None."""
        return self._holder

    def on_change(self, fn: Callable[[int | None], None]) -> None:
        """Call `fn(holder)` whenever control changes hands."""
        self._listeners.append(fn)

    def take(self, client_id: int, token: str | None = None) -> None:
        """Give control to `client_id` when it is free (or already theirs).

        Raises:
            NotInControl: wrong token, or another browser holds control.
        """
        if not self.token_ok(token):
            raise NotInControl("wrong or missing access token: control needs the studio's token")
        with self._lock:
            if self._holder not in (None, client_id):
                raise NotInControl(f"browser {self._holder} holds control; ask them to release it")
            changed = self._holder != client_id
            self._holder = client_id
        if changed:
            self._notify()

    def release(self, client_id: int) -> None:
        """Give control back (no-op when `client_id` does not hold it)."""
        with self._lock:
            if self._holder != client_id:
                return
            self._holder = None
        self._notify()

    def require(self, client_id: int | None) -> None:
        """Raise unless `client_id` holds control (None = a trusted internal caller).

        Raises:
            NotInControl: the caller is a watcher.
        """
        if client_id is not None and client_id != self._holder:
            raise NotInControl("you are watching read-only: take control first")

    def _notify(self) -> None:
        for fn in list(self._listeners):
            fn(self._holder)
