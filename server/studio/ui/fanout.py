"""Each window of viser's broadcast stream encoded once for every browser, not once per browser.

viser sends each connection the messages of the shared buffer (the scene, the Live panel) from
a producer task of its own, and each producer serialises its window itself: msgpack, zstd, the
binary buffers joined into one frame. All watchers of a scan take the same windows (the same
messages, in the same order), so with 30 of them every Live-panel frame was encoded 30 times
on viser's event loop, under the interpreter lock the 20 Hz loop needs.

`share_broadcast_windows` replaces viser's producer with the same loop (the same wire format,
byte for byte but for the window's timestamp) that keeps the newest encoded windows of the
shared buffer and sends a connection whose window is one of them the bytes already made. A
connection that fell behind takes other windows and encodes its own. Per-browser buffers are
encoded as before. The producer is viser's internal API, so the patch is applied only to the
versions it was read against; any other version keeps viser's own producer.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from typing import Any

log = logging.getLogger(__name__)

#: viser versions whose `viser.infra._infra._message_producer` this module reimplements
SUPPORTED_VISER_VERSIONS = ("1.1.1",)
CACHED_WINDOWS = 8  # encoded windows kept per shared buffer (the newest)

_original: Any = None


class WindowCache:
    """The newest encoded windows of one buffer, found by the identity of their messages."""

    def __init__(self, size: int = CACHED_WINDOWS) -> None:
        self._entries: deque[tuple[tuple[Any, ...], bytes]] = deque(maxlen=size)
        self.hits = 0
        self.misses = 0

    def get(self, window: Any) -> bytes | None:
        """The bytes of a window encoded before (the same message objects), else None."""
        for messages, data in reversed(self._entries):
            if len(messages) == len(window) and all(
                a is b for a, b in zip(messages, window, strict=True)
            ):
                self.hits += 1
                return data
        self.misses += 1
        return None

    def put(self, window: Any, data: bytes) -> None:
        """Keep a window's bytes (holding its messages, so their ids cannot be reused)."""
        self._entries.append((tuple(window), data))


def encode_window(outgoing: Any, zstd: Any) -> bytes:
    """One window in viser's wire format (`viser.infra._infra._message_producer`)."""
    import msgspec
    from viser.infra import _infra

    binary_buffers: list[memoryview] = []
    serialized = tuple(m.as_serializable_dict(binary_buffers) for m in outgoing)
    inner = msgspec.msgpack.encode(
        {
            "messages": serialized,
            "timestampSec": time.perf_counter(),
            "binaryBufferLengths": tuple(b.nbytes for b in binary_buffers),
        }
    )
    compressed = zstd.compress(inner)
    parts: list[bytes | memoryview] = [
        len(inner).to_bytes(8, "little"),
        len(compressed).to_bytes(8, "little"),
        compressed,
    ]
    _infra._append_aligned_buffers(parts, binary_buffers, 16 + len(compressed))
    return b"".join(parts)


def cache_of(buffer: Any) -> WindowCache | None:
    """The window cache of a shared (persistent) buffer; None for a per-browser buffer."""
    if not getattr(buffer, "persistent_messages", False):
        return None
    cache = getattr(buffer, "_liverscan_windows", None)
    if cache is None:
        cache = WindowCache()
        buffer._liverscan_windows = cache
    return cache


async def _message_producer(
    websocket: Any, buffer: Any, client_id: int, backlog_done_message: Any = None
) -> None:
    """viser's producer loop, sharing the encoded windows of the shared buffer."""
    import zstandard

    window_generator = buffer.window_generator(client_id, backlog_done_message=backlog_done_message)
    zstd = zstandard.ZstdCompressor(level=1)
    cache = cache_of(buffer)
    try:
        while not buffer.done:
            try:
                outgoing = await window_generator.__anext__()
            except StopAsyncIteration:
                break
            data = cache.get(outgoing) if cache is not None else None
            if data is None:
                data = encode_window(outgoing, zstd)
                if cache is not None:
                    cache.put(outgoing, data)
            await websocket.send(data)
    finally:
        await window_generator.aclose()  # as viser does: the generator's finallys run now


def share_broadcast_windows() -> bool:
    """Install the sharing producer (once); False, leaving viser as it is, on a version this
    module was not written against."""
    global _original
    import viser
    from viser.infra import _infra

    if _original is not None:
        return True
    if viser.__version__ not in SUPPORTED_VISER_VERSIONS:
        log.info("viser %s: each browser's windows encoded by viser itself", viser.__version__)
        return False
    _original = _infra._message_producer
    _infra._message_producer = _message_producer  # type: ignore[assignment]
    return True
