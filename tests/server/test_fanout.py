"""The shared stream's windows are encoded once for every browser (`server/studio/ui/fanout.py`):
the bytes are viser's own wire format, connections that take the same window share them, and
every watcher still gets every update."""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Any

import numpy as np
import pytest
from _async_run import run_coro

from server.cli.bench import headless
from server.studio.ui import fanout


def _window() -> list[Any]:
    from viser import _messages

    return [
        _messages.GuiUpdateMessage("md-1", {"content": "**Stage:** S2 · φ = 0.412"}),
        _messages.GuiUpdateMessage("plot-1", {"data": (np.arange(5.0), np.ones(5))}),
        _messages.GuiUpdateMessage("img-1", {"_data": bytes(range(256)) * 40}),
    ]


class _CaptureSocket:
    """Takes one frame, then ends the producer's loop."""

    def __init__(self, buffer: Any) -> None:
        self.buffer = buffer
        self.sent: list[bytes] = []

    async def send(self, data: bytes) -> None:
        self.sent.append(bytes(data))
        self.buffer.set_done()


def _produce(producer: Any, window: list[Any]) -> bytes:
    """What `producer` sends for one window of a per-browser buffer."""
    from viser.infra._async_message_buffer import AsyncMessageBuffer

    async def run() -> bytes:
        buffer = AsyncMessageBuffer(asyncio.get_running_loop(), persistent_messages=False)
        for message in window:
            buffer.push(message)
        sock = _CaptureSocket(buffer)
        await asyncio.wait_for(producer(sock, buffer, 0), 10.0)
        assert len(sock.sent) == 1
        return sock.sent[0]

    return run_coro(run())


def test_a_window_is_encoded_byte_for_byte_as_viser_does(monkeypatch: pytest.MonkeyPatch) -> None:
    from viser.infra import _infra

    if fanout._original is None and not fanout.share_broadcast_windows():
        pytest.skip("this viser version keeps its own producer")
    monkeypatch.setattr(time, "perf_counter", lambda: 1234.5)  # the window's timestamp
    ours = _produce(fanout._message_producer, _window())
    viser_own = _produce(fanout._original, _window())
    assert ours == viser_own
    assert _infra._message_producer is fanout._message_producer  # installed
    messages = headless.decode_window(ours, __import__("zstandard").ZstdDecompressor())
    assert [m["uuid"] for m in messages] == ["md-1", "plot-1", "img-1"]


def test_the_cache_finds_a_window_by_its_message_objects_only() -> None:
    cache = fanout.WindowCache(size=2)
    a = _window()
    assert cache.get(a) is None
    cache.put(a, b"A")
    assert cache.get(list(a)) == b"A"  # the same messages in a new list
    assert cache.get(_window()) is None  # equal messages, other objects: encoded again
    assert cache.get(a[:2]) is None
    b, c = _window(), _window()
    cache.put(b, b"B")
    cache.put(c, b"C")  # the oldest (a) goes
    assert cache.get(a) is None and cache.get(b) == b"B" and cache.get(c) == b"C"
    assert (cache.hits, cache.misses) == (3, 4)


def test_a_viser_version_it_was_not_written_for_keeps_viser_own_producer(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import viser
    from viser.infra import _infra

    before = _infra._message_producer
    monkeypatch.setattr(fanout, "_original", None)
    monkeypatch.setattr(viser, "__version__", "0.0.1")
    assert fanout.share_broadcast_windows() is False
    assert _infra._message_producer is before


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_watchers_of_the_shared_panel_share_its_windows_and_get_every_frame() -> None:
    import viser

    if not fanout.share_broadcast_windows():
        pytest.skip("this viser version keeps its own producer")
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        image = server.gui.add_image(
            np.zeros((32, 32, 3), np.uint8), label="Ultrasound (test)", format="jpeg"
        )
        url = f"ws://127.0.0.1:{server.get_port()}"
        n, frames = 3, 12
        rng = np.random.default_rng(0)

        async def watch() -> list[headless.WatcherCounts]:
            stop = asyncio.Event()
            counts = [headless.WatcherCounts() for _ in range(n)]
            tasks = [asyncio.create_task(headless.watch(url, c, stop)) for c in counts]
            deadline = time.monotonic() + 60
            while any(c.us_uuid is None for c in counts) and time.monotonic() < deadline:
                await asyncio.sleep(0.05)  # every watcher has the image element
            await asyncio.sleep(0.5)
            start = [c.us_frames for c in counts]
            for _ in range(frames):  # a new image every 0.1 s, one message for all watchers
                image.image = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
                await asyncio.sleep(0.1)
            await asyncio.sleep(1.0)
            stop.set()
            await asyncio.gather(*tasks)
            for c, s in zip(counts, start, strict=True):
                c.us_frames -= s
            return counts

        counts = run_coro(asyncio.wait_for(watch(), 120))
        assert not [c.error for c in counts if c.error]
        assert [c.us_frames for c in counts] == [frames] * n  # every watcher, every frame
        cache = fanout.cache_of(server._websock_server._broadcast_buffer)
        assert cache is not None
        assert cache.hits >= frames  # most windows encoded once, sent to three
    finally:
        server.stop()
