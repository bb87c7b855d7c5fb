"""Studio events (`server.studio.events`): subscribers hear what they subscribed to, in order,
on the dispatcher thread; unsubscribing works; a raising subscriber is logged and the others still
run; the studio core emits them where sessions and models change; a browser's subscriptions end
with it. And errors reach the browser as notifications (`server.studio.ui.notify`)."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from server.errors import Conflict, NotFound
from server.studio import Studio, StudioConfig
from server.studio.events import Event, EventHub, StudioEvent


def _collect(hub: EventHub, kind: StudioEvent) -> list[Event]:
    seen: list[Event] = []
    hub.subscribe(kind, seen.append)
    return seen


def test_emit_reaches_the_subscribers_of_that_kind_only() -> None:
    hub = EventHub()
    sessions = _collect(hub, StudioEvent.SESSIONS_CHANGED)
    models = _collect(hub, StudioEvent.MODELS_CHANGED)
    threads: list[str] = []
    hub.subscribe(
        StudioEvent.SESSIONS_CHANGED, lambda e: threads.append(threading.current_thread().name)
    )
    hub.emit(StudioEvent.SESSIONS_CHANGED, id="a", change="kept")
    hub.emit(StudioEvent.SESSIONS_CHANGED, id="b", change="trashed")
    assert hub.drain(timeout_s=5)
    assert [(e.kind, e.data) for e in sessions] == [
        (StudioEvent.SESSIONS_CHANGED, {"id": "a", "change": "kept"}),
        (StudioEvent.SESSIONS_CHANGED, {"id": "b", "change": "trashed"}),
    ]
    assert models == []
    assert threads == ["events", "events"]  # the emitter never runs a subscriber
    hub.close()


def test_unsubscribe_stops_delivery_and_is_idempotent() -> None:
    hub = EventHub()
    seen: list[Event] = []
    unsubscribe = hub.subscribe(StudioEvent.MODELS_CHANGED, seen.append)
    assert hub.subscriber_count(StudioEvent.MODELS_CHANGED) == 1
    hub.emit(StudioEvent.MODELS_CHANGED, job="j1")
    assert hub.drain()
    unsubscribe()
    unsubscribe()
    assert hub.subscriber_count() == 0
    hub.emit(StudioEvent.MODELS_CHANGED, job="j2")
    assert hub.drain()
    assert [e.data["job"] for e in seen] == ["j1"]
    hub.close()


def test_a_raising_subscriber_is_logged_and_the_others_still_run(
    caplog: pytest.LogCaptureFixture,
) -> None:
    hub = EventHub()
    before = _collect(hub, StudioEvent.SESSIONS_CHANGED)

    def broken(event: Event) -> None:
        raise RuntimeError("subscriber bug")

    hub.subscribe(StudioEvent.SESSIONS_CHANGED, broken)
    after = _collect(hub, StudioEvent.SESSIONS_CHANGED)
    with caplog.at_level(logging.ERROR, logger="server.studio.events"):
        hub.emit(StudioEvent.SESSIONS_CHANGED, id="x")
        hub.emit(StudioEvent.SESSIONS_CHANGED, id="y")
        assert hub.drain()
    assert [e.data["id"] for e in before] == ["x", "y"]
    assert [e.data["id"] for e in after] == ["x", "y"]
    failures = [r for r in caplog.records if "sessions_changed" in r.getMessage()]
    assert len(failures) == 2 and all(r.exc_info is not None for r in failures)
    assert "subscriber bug" in caplog.text
    hub.close()


def test_a_subscriber_that_waits_for_the_queue_is_refused_not_deadlocked() -> None:
    hub = EventHub()
    refused: list[str] = []

    def waits(event: Event) -> None:
        with pytest.raises(RuntimeError, match="cannot wait") as info:
            hub.drain(timeout_s=1)
        refused.append(str(info.value))

    hub.subscribe(StudioEvent.MODELS_CHANGED, waits)
    hub.emit(StudioEvent.MODELS_CHANGED)
    assert hub.drain(timeout_s=5) and len(refused) == 1
    hub.close()


def test_emit_from_many_threads_delivers_every_event_once() -> None:
    hub = EventHub()
    seen = _collect(hub, StudioEvent.JOB_FINISHED)
    unsubscribers = []

    def churn() -> None:  # subscribing and unsubscribing while others emit
        for _ in range(200):
            unsubscribers.append(hub.subscribe(StudioEvent.JOB_FINISHED, lambda e: None))
            unsubscribers.pop()()

    def emit(k: int) -> None:
        for i in range(100):
            hub.emit(StudioEvent.JOB_FINISHED, id=f"{k}-{i}")

    threads = [threading.Thread(target=emit, args=(k,)) for k in range(4)]
    threads.append(threading.Thread(target=churn))
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert hub.drain(timeout_s=10)
    assert sorted(e.data["id"] for e in seen) == sorted(
        f"{k}-{i}" for k in range(4) for i in range(100)
    )
    assert hub.subscriber_count() == 1
    hub.close()
    hub.emit(StudioEvent.JOB_FINISHED, id="late")  # after close: dropped, no error
    assert len(seen) == 400


def _wait_for(seen: list[Event], n: int = 1, timeout_s: float = 10.0) -> None:
    deadline = time.time() + timeout_s
    while len(seen) < n and time.time() < deadline:
        time.sleep(0.02)
    assert len(seen) >= n, f"expected {n} events, got {len(seen)}"


@pytest.fixture
def studio(tmp_path: Path) -> Any:
    s = Studio(StudioConfig(data_root=tmp_path, rig="fake"))
    s.start()
    yield s
    s.close()


def test_the_studio_core_emits_sessions_changed_when_a_take_is_kept_and_trashed(
    studio: Studio,
) -> None:
    seen = _collect(studio.events, StudioEvent.SESSIONS_CHANGED)
    studio.start_recording(None)
    deadline = time.time() + 10
    while studio.take.ticks < 5 and time.time() < deadline:
        time.sleep(0.02)
    studio.stop_recording(None)
    assert studio.events.drain() and seen == []  # recording alone changes no session list
    kept = studio.keep_recording(None, outcome="good")
    _wait_for(seen)
    assert seen[0].data == {"id": kept["id"], "change": "kept"}
    studio.label_session(None, kept["id"], outcome="bad")
    studio.delete_session(None, kept["id"])
    studio.restore_session(None, kept["id"])
    _wait_for(seen, 4)
    assert [e.data["change"] for e in seen] == ["kept", "labelled", "trashed", "restored"]
    with pytest.raises(NotFound):
        studio.restore_session(None, kept["id"])  # a failed change emits nothing
    assert studio.events.drain() and len(seen) == 4


def test_a_finished_training_job_is_a_models_changed_event(
    studio: Studio, monkeypatch: pytest.MonkeyPatch
) -> None:
    import server.studio.models as models

    gate = threading.Event()

    def training_job(data_root: Any, request: dict[str, Any], list_sessions: Any) -> Any:
        def run(ctx: Any) -> dict[str, Any]:
            gate.wait(5)
            if request.get("epochs") == 1:
                raise RuntimeError("trainer bug")
            return {"path": "models/enbip-x"}

        return str(request["kind"]), "train", run

    monkeypatch.setattr(models, "training_job", training_job)
    started = _collect(studio.events, StudioEvent.JOB_STARTED)
    finished = _collect(studio.events, StudioEvent.JOB_FINISHED)
    changed = _collect(studio.events, StudioEvent.MODELS_CHANGED)
    job = studio.train(None, {"kind": "enbip"})
    _wait_for(started)
    assert started[0].data == {"id": job.id, "kind": "enbip"} and changed == []
    gate.set()
    _wait_for(changed)
    assert changed[0].data == {"job": job.id, "kind": "enbip"}
    assert finished[0].data == {"id": job.id, "kind": "enbip", "state": "done"}
    failed = studio.train(None, {"kind": "seg", "epochs": 1})
    _wait_for(finished, 2)
    assert finished[1].data["id"] == failed.id and finished[1].data["state"] == "failed"
    assert studio.events.drain() and len(changed) == 1  # a failed job trained no model


def test_a_finished_scan_is_a_scan_finished_and_a_sessions_changed_event(
    studio: Studio, monkeypatch: pytest.MonkeyPatch
) -> None:
    import server.pipelines.scan_runner as scan_runner
    from server.dataroot import DataRoot
    from server.studio import ScanOptions

    def run_scan(data_root: Any, config: Any = None, **options: Any) -> dict[str, Any]:
        return {"outcome": "completed", "session": str(Path(data_root) / "sessions/s1.mcap")}

    monkeypatch.setattr(scan_runner, "run_scan", run_scan)
    monkeypatch.setattr(DataRoot, "enbip_model", lambda *a, **k: Path("model"))
    scans = _collect(studio.events, StudioEvent.SCAN_FINISHED)
    sessions = _collect(studio.events, StudioEvent.SESSIONS_CHANGED)
    notices = _collect(studio.events, StudioEvent.NOTICE)
    started = studio.start_scan(None, ScanOptions())
    _wait_for(sessions)
    assert scans[0].data == {"id": started["id"], "outcome": "completed", "session": "s1"}
    assert sessions[0].data == {"id": "s1", "change": "scanned"}
    assert notices[0].data["title"] == "Scan finished" and notices[0].data["level"] == "info"


class _FakeClient:
    """Stands in for `viser.ClientHandle` where only notifications matter."""

    client_id = 7

    def __init__(self) -> None:
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **kwargs: Any) -> None:
        self.notes.append((title, body))


def test_a_browser_subscriptions_end_when_it_leaves(studio: Studio) -> None:
    from server.studio.ui.context import LiveView, TabContext

    client = _FakeClient()
    base = studio.events.subscriber_count()
    ctx = TabContext(studio, client, "", lambda h: h, LiveView(None, None))  # type: ignore[arg-type]
    seen: list[Event] = []
    ctx.subscribe(StudioEvent.SESSIONS_CHANGED, seen.append)
    ctx.subscribe(StudioEvent.MODELS_CHANGED, lambda e: (_ for _ in ()).throw(Conflict("busy")))
    assert studio.events.subscriber_count() == base + 2
    studio.events.emit(StudioEvent.SESSIONS_CHANGED, id="s")
    studio.events.emit(StudioEvent.MODELS_CHANGED, job="j")
    assert studio.events.drain()
    assert len(seen) == 1
    assert client.notes == [("Cannot do that", "busy")]  # the handler's error, in its browser
    ctx.close()
    assert studio.events.subscriber_count() == base
    ctx.subscribe(StudioEvent.SESSIONS_CHANGED, seen.append)  # after leaving: ignored
    assert studio.events.subscriber_count() == base


@pytest.mark.parametrize(
    ("error", "title", "body"),
    [
        (
            Conflict("a scan is running: stop it first"),
            "Cannot do that",
            "a scan is running: stop it first",
        ),
        (NotFound("no session 'x'"), "Cannot do that", "no session 'x'"),
        (
            ZeroDivisionError("division by zero"),
            "Internal error",
            "internal error (ZeroDivisionError)",
        ),
    ],
)
def test_panel_errors_become_notifications_never_tracebacks(
    error: Exception, title: str, body: str, caplog: pytest.LogCaptureFixture
) -> None:
    from server.studio.ui.notify import notify_errors

    client = _FakeClient()

    @notify_errors(client)
    def action(event: Any) -> str:
        raise error

    with caplog.at_level(logging.ERROR, logger="server.studio.ui.notify"):
        assert action(None) is None
    ((shown_title, shown_body),) = client.notes
    assert shown_title == title and shown_body.startswith(body)
    assert "Traceback" not in shown_body and "line " not in shown_body
    logged = [r for r in caplog.records if r.exc_info is not None]
    if title == "Internal error":  # a bug: its traceback goes to the log
        assert len(logged) == 1 and logged[0].exc_info[0] is ZeroDivisionError  # type: ignore[index]
    else:  # the user's error: nothing to log
        assert logged == []
