"""The studio's events: what changed in the shared state, for whoever shows it.

The browser panels never call each other: the studio emits an event where the state changes
(a take kept, a session trashed, a model trained) and each panel that shows that state
subscribes and refreshes itself. Subscribers run in order on one dispatcher thread, so an
emitter (the sim thread ending a scan, a job thread, an API request) never waits for a browser,
and a subscriber that raises is logged and does not stop the others.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

log = logging.getLogger(__name__)


class StudioEvent(StrEnum):
    """What changed."""

    SESSIONS_CHANGED = "sessions_changed"  # data: id, change (kept, labelled, trimmed, ...)
    MODELS_CHANGED = "models_changed"  # data: job (the training job), kind
    JOB_STARTED = "job_started"  # data: id, kind
    JOB_FINISHED = "job_finished"  # data: id, kind, state
    SCAN_FINISHED = "scan_finished"  # data: id, outcome, session
    NOTICE = "notice"  # data: title, body, level (info, warning, error): for every browser


@dataclass(frozen=True)
class Event:
    """One emitted event and its details (plain JSON values)."""

    kind: StudioEvent
    data: dict[str, Any] = field(default_factory=dict)


Subscriber = Callable[[Event], None]


@dataclass(frozen=True)
class _Marker:
    """Queued by `EventHub.drain`: set once every event before it was delivered."""

    done: threading.Event


class EventHub:
    """Subscribe to studio events and emit them; thread-safe.

    `emit` only queues; a daemon thread (started on the first emit) calls the subscribers of
    each event in the order they subscribed.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: dict[StudioEvent, list[Subscriber]] = {k: [] for k in StudioEvent}
        self._queue: queue.Queue[Event | _Marker | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._closed = False

    def subscribe(self, kind: StudioEvent, fn: Subscriber) -> Callable[[], None]:
        """Call `fn(event)` for every event of this kind; returns the function that
        unsubscribes (calling it twice is harmless)."""
        with self._lock:
            self._subscribers[kind].append(fn)

        def unsubscribe() -> None:
            with self._lock:
                subs = self._subscribers[kind]
                if fn in subs:
                    subs.remove(fn)

        return unsubscribe

    def subscriber_count(self, kind: StudioEvent | None = None) -> int:
        """How many subscriptions there are (of one kind, or of all)."""
        with self._lock:
            kinds = [kind] if kind is not None else list(StudioEvent)
            return sum(len(self._subscribers[k]) for k in kinds)

    def emit(self, kind: StudioEvent, /, **data: Any) -> None:
        """Tell every subscriber of `kind`, soon, on the dispatcher thread."""
        with self._lock:
            if self._closed:
                return
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="events", daemon=True)
                self._thread.start()
        self._queue.put(Event(StudioEvent(kind), dict(data)))

    def drain(self, *, timeout_s: float = 5.0) -> bool:
        """Wait until every event emitted so far has reached its subscribers; False on timeout.

        Raises:
            RuntimeError: called by a subscriber (it would wait for itself).
        """
        done = threading.Event()
        with self._lock:
            if self._thread is None or self._closed:
                return True
            if threading.current_thread() is self._thread:
                raise RuntimeError("a subscriber cannot wait for the events queued after it")
        self._queue.put(_Marker(done))
        return done.wait(timeout_s)

    def close(self, *, timeout_s: float = 2.0) -> None:
        """Deliver what is queued, then stop the dispatcher; later emits are dropped."""
        with self._lock:
            self._closed = True
            thread = self._thread
        if thread is not None:
            self._queue.put(None)
            thread.join(timeout=timeout_s)

    def _run(self) -> None:
        while True:
            event = self._queue.get()
            if event is None:
                return
            if isinstance(event, _Marker):
                event.done.set()
                continue
            self.deliver(event)

    def deliver(self, event: Event) -> None:
        """Call the subscribers of `event` now, on this thread."""
        with self._lock:
            subs = list(self._subscribers[event.kind])
        for fn in subs:
            try:
                fn(event)
            except Exception:
                log.exception("a subscriber of %s failed", event.kind)
