"""How long work reports progress and is cancelled.

Every pipeline function takes `progress: Progress | None` and `cancel: CancelToken | None`.
It calls `progress(fraction, message)` with `fraction` in [0, 1] at least once per unit of work
(a batch, an epoch, a demo, a scan tick group) and calls `cancel.check()` at least as often; a
set token raises `server.errors.Cancelled`, and the pipeline leaves nothing half-written (results
are written aside and renamed on success). The CLI adapts `progress` to a tqdm bar
(`server.cli.common.TqdmProgress`); the studio adapts it to a job's progress and its Cancel
button.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from server.errors import Cancelled

Progress = Callable[[float, str], None]


def no_progress(fraction: float, message: str) -> None:
    """A `Progress` that reports nowhere."""


class CancelToken:
    """A thread-safe flag a caller sets to stop long work at its next check."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def check(self) -> None:
        """Raise `Cancelled` if the caller asked to stop."""
        if self._event.is_set():
            raise Cancelled("cancelled by request")


def check(cancel: CancelToken | None) -> None:
    """`cancel.check()` where a token was given."""
    if cancel is not None:
        cancel.check()


def scaled(progress: Progress | None, start: float, stop: float) -> Progress:
    """A `Progress` for one part of a larger job: maps [0, 1] onto [start, stop]."""

    def report(fraction: float, message: str) -> None:
        if progress is not None:
            progress(start + (stop - start) * min(max(fraction, 0.0), 1.0), message)

    return report
