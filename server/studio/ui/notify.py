"""Errors in the browser: a studio error becomes a notification with its message (it says what
to do); any other exception is a bug, logged with its traceback and shown as a short
"internal error" notification, never as a traceback."""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from server.errors import ServerError

log = logging.getLogger(__name__)
F = TypeVar("F", bound=Callable[..., Any])

ERROR_TITLE = "Cannot do that"
INTERNAL_TITLE = "Internal error"


class Notifier(Protocol):
    """What the error display needs of a browser (`viser.ClientHandle` has it)."""

    def add_notification(
        self, title: str, body: str, *, auto_close_seconds: float | None = ..., color: Any = ...
    ) -> Any: ...


def show_error(client: Notifier, exc: BaseException, *, title: str = ERROR_TITLE) -> None:
    """Tell one browser that an action failed (call it inside an `except` block)."""
    if isinstance(exc, ServerError):
        client.add_notification(title, str(exc), color="red", auto_close_seconds=8.0)
        return
    log.error("a studio panel action failed", exc_info=exc)
    client.add_notification(
        INTERNAL_TITLE,
        f"internal error ({type(exc).__name__}): the studio's log has the details",
        color="red",
        auto_close_seconds=10.0,
    )


def notify_errors(client: Notifier, *, title: str = ERROR_TITLE) -> Callable[[F], F]:
    """Decorator for GUI callbacks and event handlers: an exception becomes a notification
    (`show_error`) and the callback returns None, so the panel stays alive."""

    def wrap(fn: F) -> F:
        @functools.wraps(fn)
        def inner(*args: Any, **kwargs: Any) -> Any:
            try:
                return fn(*args, **kwargs)
            except Exception as exc:
                try:
                    show_error(client, exc, title=title)
                except Exception:  # the browser left while we told it
                    log.exception("could not show an error in the browser")
            return None

        return inner  # type: ignore[return-value]

    return wrap
