"""The run loop: the one thread that owns the rig (pybullet is touched from this thread only).

Every other thread (viser callbacks, FastAPI handlers, jobs) reaches the rig through
`SimLoop.call`, which queues a function and runs it between two ticks. Each 20 Hz tick runs
the active `TickController` (hand guiding, a scan, nothing), advances the rig one tick, feeds
the tick listeners (the recorder) and publishes a `TickSnapshot` for the UI and the API.
In real-time mode ticks are paced to the wall clock and late ticks are counted as missed.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

from server.studio.errors import Unavailable

STATS_TICKS = 10000  # tick durations kept for the median and p95 of `stats`

T = TypeVar("T")

TICK_RATE_HZ = 20.0


class ExclusiveAborted(Exception):
    """Raised inside an exclusive function (a scan) when the emergency stop takes the loop."""


class TickController(Protocol):
    """Something that drives the rig tick by tick (hand guiding, an autonomous scan)."""

    name: str

    def before_tick(self, rig: Any, obs: Any) -> None:
        """Command the rig for the coming tick (runs on the sim thread)."""
        ...

    def after_tick(self, rig: Any, obs: Any) -> dict[str, Any] | None:
        """Look at the new observation; return live status, or None when finished."""
        ...


@dataclass(frozen=True)
class TickSnapshot:
    """What one tick produced, as published to the UI and the API."""

    tick: int
    wall_s: float
    obs: Any  # the rig's observation (learner.rig.RigObservation)
    controller: str  # name of the active controller, "" when idle
    status: dict[str, Any] = field(default_factory=dict)  # the controller's live status
    rig_generation: int = 0  # bumps when the rig is rebuilt (new placement)


@dataclass(frozen=True)
class LoopStats:
    """Timing of the run loop since it started (or since `reset_stats`)."""

    ticks: int
    missed: int
    tick_ms_median: float
    tick_ms_p95: float
    tick_ms_max: float = 0.0

    @property
    def missed_fraction(self) -> float:
        """Share of ticks that finished after their 50 ms slot."""
        return self.missed / self.ticks if self.ticks else 0.0


class SimLoop:
    """Owns the rig on one thread and ticks it at 20 Hz.

    Args:
        rig_factory: builds a rig; called on the sim thread with keyword options
            (placement, seed, breathing_amplitude_mm).
        realtime: pace ticks to the wall clock (the UI); False runs as fast as it can.
        rate_hz: tick rate.
        rig_options: options of the first rig.
    """

    def __init__(
        self,
        rig_factory: Callable[..., Any],
        *,
        realtime: bool = True,
        rate_hz: float = TICK_RATE_HZ,
        rig_options: dict[str, Any] | None = None,
    ) -> None:
        self._factory = rig_factory
        self._rig_options = dict(rig_options or {})
        self.realtime = realtime
        self.dt_s = 1.0 / rate_hz
        self._calls: queue.SimpleQueue[tuple[Callable[[Any], Any], Future[Any]]] = (
            queue.SimpleQueue()
        )
        self._controller: TickController | None = None
        self._listeners: list[Callable[[TickSnapshot], None]] = []
        self._latest: TickSnapshot | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rig: Any = None
        self._generation = 0
        # the newest tick durations only: a lab day is millions of ticks
        self._durations: deque[float] = deque(maxlen=STATS_TICKS)
        self._ticks = 0
        self._missed = 0
        self.missed_total = 0  # late ticks since start (never reset: the UI's rate governor)
        self.ticks_total = 0
        self._startup_error: BaseException | None = None
        self._on_controller_end: list[Callable[[str, dict[str, Any]], None]] = []
        #: hold the simulated world still: no tick, also inside an exclusive function (a scan,
        #: which goes on where it stood); queued calls and the emergency stop are still served
        self.paused = False
        self.exclusive = ""  # name of the function owning the loop ("" = the loop ticks itself)
        self._abort_exclusive = False
        self.exclusive_ran = False
        self._tick = 0

    # ---- life cycle ------------------------------------------------------------------------
    def start(self, *, timeout_s: float = 120.0) -> None:
        """Start the sim thread and wait until the first rig is built and observed."""
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,), name="sim", daemon=True)
        self._thread.start()
        if not ready.wait(timeout_s):
            raise Unavailable(f"the simulator did not start within {timeout_s:.0f} s")
        if self._startup_error is not None:
            raise Unavailable(f"the simulator failed to start: {self._startup_error}")

    def stop(self) -> None:
        """Stop the sim thread (pending calls fail)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        while not self._calls.empty():
            _, fut = self._calls.get_nowait()
            fut.set_exception(Unavailable("the studio is shutting down"))

    @property
    def running(self) -> bool:
        """Whether the sim thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # ---- access from other threads ---------------------------------------------------------
    def submit(self, fn: Callable[[Any], T]) -> Future[T]:
        """Queue `fn(rig)` to run on the sim thread before the next tick."""
        fut: Future[T] = Future()
        if not self.running:
            fut.set_exception(Unavailable("the simulator is not running"))
            return fut
        self._calls.put((fn, fut))
        return fut

    def call(self, fn: Callable[[Any], T], *, timeout_s: float = 30.0) -> T:
        """Run `fn(rig)` on the sim thread and return its result (its exception is re-raised)."""
        if threading.current_thread() is self._thread:
            return fn(self._rig)
        return self.submit(fn).result(timeout=timeout_s)

    def set_controller(self, controller: TickController | None) -> None:
        """Make `controller` drive the rig from the next tick on (sim thread only)."""
        self._controller = controller

    @property
    def controller(self) -> TickController | None:
        """The active controller (read from any thread; change it through `call`)."""
        return self._controller

    def add_listener(self, fn: Callable[[TickSnapshot], None]) -> None:
        """Call `fn(snapshot)` on the sim thread after every tick; it must be quick."""
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[TickSnapshot], None]) -> None:
        """Undo `add_listener`."""
        if fn in self._listeners:
            self._listeners.remove(fn)

    def on_controller_end(self, fn: Callable[[str, dict[str, Any]], None]) -> None:
        """Call `fn(name, last_status)` on the sim thread when a controller finishes."""
        self._on_controller_end.append(fn)

    def latest(self) -> TickSnapshot | None:
        """The newest snapshot (None before the first tick)."""
        return self._latest

    def wait_after(self, tick: int, *, timeout_s: float = 1.0) -> TickSnapshot | None:
        """Block until a snapshot newer than `tick` exists (or the timeout passes)."""
        with self._cond:
            self._cond.wait_for(
                lambda: self._latest is not None and self._latest.tick > tick, timeout_s
            )
            return self._latest

    def run_exclusive(
        self, name: str, fn: Callable[[Any, Callable[[Any, dict[str, Any]], None]], T]
    ) -> Future[T]:
        """Hand the loop to `fn(rig, tick_hook)` (e.g. a whole scan) until it returns.

        `fn` advances the rig itself and calls `tick_hook(obs, status)` once per tick; the hook
        publishes the snapshot, paces to real time (counting missed ticks) and serves queued
        calls, so the UI, the API and the emergency stop keep working. `abort_exclusive` (from
        a queued call) makes the next hook raise `ExclusiveAborted` inside `fn`.
        """

        def job(rig: Any) -> T:
            self.exclusive = name
            self._abort_exclusive = False
            state = {"wake": time.perf_counter(), "deadline": time.perf_counter() + self.dt_s}

            def hook(obs: Any, status: dict[str, Any]) -> None:
                finished = time.perf_counter()
                self._tick += 1
                snap = TickSnapshot(self._tick, time.time(), obs, name, status, self._generation)
                self._publish(snap)
                self._durations.append(finished - state["wake"])
                self._ticks += 1
                self.ticks_total += 1
                if self.realtime:
                    if finished > state["deadline"]:
                        self._missed += 1
                        self.missed_total += 1
                    if finished > state["deadline"] + 2 * self.dt_s:
                        state["deadline"] = finished
                    self._sleep_until(state["deadline"])
                    state["deadline"] += self.dt_s
                self._drain_calls()
                if self.paused:
                    while self.paused and not (self._abort_exclusive or self._stop.is_set()):
                        time.sleep(self.dt_s)
                        self._drain_calls()
                    state["deadline"] = time.perf_counter() + self.dt_s  # a pause is not late
                state["wake"] = time.perf_counter()
                if self._abort_exclusive or self._stop.is_set():
                    raise ExclusiveAborted(f"{name} aborted")

            try:
                return fn(rig, hook)
            finally:
                self.exclusive_ran = True
                self.exclusive = ""
                self._abort_exclusive = False

        return self.submit(job)

    def abort_exclusive(self) -> None:
        """Make the running exclusive function stop at its next tick (sim thread)."""
        if self.exclusive:
            self._abort_exclusive = True

    def rebuild(self, **rig_options: Any) -> None:
        """Replace the rig with a new one (e.g. another placement); sim thread only."""
        self._controller = None
        old = self._rig
        self._rig_options.update(rig_options)
        self._rig = self._factory(**self._rig_options)
        self._generation += 1
        close = getattr(old, "close", None)
        if callable(close):
            close()

    @property
    def rig(self) -> Any:
        """The rig (use it on the sim thread only)."""
        return self._rig

    @property
    def rig_options(self) -> dict[str, Any]:
        """Options of the current rig."""
        return dict(self._rig_options)

    @property
    def rig_generation(self) -> int:
        """Bumps each time the rig is rebuilt."""
        return self._generation

    def stats(self) -> LoopStats:
        """Tick timing so far."""
        import numpy as np

        d = np.asarray(self._durations, dtype=float) * 1e3
        med = float(np.median(d)) if d.size else 0.0
        p95 = float(np.percentile(d, 95)) if d.size else 0.0
        return LoopStats(
            ticks=self._ticks,
            missed=self._missed,
            tick_ms_median=med,
            tick_ms_p95=p95,
            tick_ms_max=float(d.max()) if d.size else 0.0,
        )

    def reset_stats(self) -> None:
        """Start counting ticks and misses afresh."""
        self._durations.clear()
        self._ticks = 0
        self._missed = 0

    # ---- the sim thread --------------------------------------------------------------------
    def _run(self, ready: threading.Event) -> None:
        try:
            self._rig = self._factory(**self._rig_options)
            obs = self._rig.observe()
            self._publish(TickSnapshot(0, time.time(), obs, "", {}, self._generation))
        except BaseException as exc:  # reported to start(); the thread ends
            self._startup_error = exc
            ready.set()
            return
        ready.set()
        next_deadline = time.perf_counter() + self.dt_s
        try:
            while not self._stop.is_set():
                started = time.perf_counter()
                self._drain_calls()
                if self.exclusive_ran:  # an exclusive function ticked in between: restart pacing
                    self.exclusive_ran = False
                    next_deadline = time.perf_counter() + self.dt_s
                    continue
                if not self.paused:
                    self._tick += 1
                    self._one_tick(self._tick)
                finished = time.perf_counter()
                if self.paused:
                    time.sleep(self.dt_s)
                    next_deadline = time.perf_counter() + self.dt_s
                    continue
                self._durations.append(finished - started)
                self._ticks += 1
                self.ticks_total += 1
                if self.realtime:
                    if finished > next_deadline:
                        self._missed += 1
                        self.missed_total += 1
                    if finished > next_deadline + 2 * self.dt_s:  # far behind: resync
                        next_deadline = finished
                    self._sleep_until(next_deadline)
                    next_deadline += self.dt_s
        finally:
            close = getattr(self._rig, "close", None)
            if callable(close):
                close()

    def _sleep_until(self, deadline: float) -> None:
        while True:
            left = deadline - time.perf_counter()
            if left <= 0 or self._stop.is_set():
                return
            # keep serving calls while waiting, so UI commands see at most ~5 ms latency
            try:
                fn, fut = self._calls.get(timeout=min(left, 0.005))
            except queue.Empty:
                continue
            self._run_call(fn, fut)

    def _drain_calls(self) -> None:
        while True:
            try:
                fn, fut = self._calls.get_nowait()
            except queue.Empty:
                return
            self._run_call(fn, fut)

    def _run_call(self, fn: Callable[[Any], Any], fut: Future[Any]) -> None:
        if not fut.set_running_or_notify_cancel():
            return
        try:
            fut.set_result(fn(self._rig))
        except BaseException as exc:
            fut.set_exception(exc)

    def _one_tick(self, tick: int) -> None:
        rig = self._rig
        ctrl = self._controller
        status: dict[str, Any] = {}
        if ctrl is not None:
            try:
                ctrl.before_tick(rig, rig.observe())
            except Exception as exc:
                self._end_controller(ctrl, {"error": str(exc)})
                ctrl = None
        obs = rig.tick()
        if ctrl is not None and self._controller is ctrl:
            try:
                result = ctrl.after_tick(rig, obs)
            except Exception as exc:
                result = None
                status = {"error": str(exc)}
            if result is None:
                self._end_controller(ctrl, status or {"finished": True})
            else:
                status = result
        name = ctrl.name if ctrl is not None and self._controller is ctrl else ""
        snap = TickSnapshot(tick, time.time(), obs, name, status, self._generation)
        for fn in list(self._listeners):
            try:
                fn(snap)
            except Exception:  # a failing listener must not stop the arm loop
                self._listeners.remove(fn)
        self._publish(snap)

    def _end_controller(self, ctrl: TickController, status: dict[str, Any]) -> None:
        if self._controller is ctrl:
            self._controller = None
        for fn in list(self._on_controller_end):
            try:
                fn(ctrl.name, status)
            except Exception:
                pass

    def _publish(self, snap: TickSnapshot) -> None:
        with self._cond:
            self._latest = snap
            self._cond.notify_all()
