"""Watchers that receive the viser stream without rendering it (`bench studio --headless-clients`).

Each watcher speaks viser's websocket protocol as the browser client does (viser 1.x,
`viser/infra/_infra.py`): it connects with the subprotocol `viser-v<version>` (the server
rejects any other version), sends one `ViewerCameraMessage` (viser counts a client as connected
and runs the studio's per-browser set-up only after the first camera message), then reads the
server's windows: `[u64 msgpack size][u64 zstd size][zstd(msgpack {messages, ...})][raw
buffers]`. It counts the updates of the ultrasound image of the Live panel every browser shares
(a `GuiUpdateMessage` carrying `_data` for the `GuiImageMessage` labelled "Ultrasound ...") and
the bytes received.
No rendering, so the figure measures the server, not the watcher's WebGL.

Run many of them in one process, apart from the studio (their decoding must not share the
studio's interpreter lock):

    python -m server.cli.bench.headless --url ws://127.0.0.1:8080 --clients 30 --seconds 20

It prints one JSON line `{"ready": N}` once every watcher has its first ultrasound frame, then,
after the measurement window, one JSON line with the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any

US_LABEL_PREFIX = "Ultrasound"


@dataclass
class WatcherCounts:
    """What one watcher received."""

    windows: int = 0
    bytes: int = 0
    us_frames: int = 0
    us_uuid: str | None = None
    us_times: list[float] = field(default_factory=list)  # time.monotonic() of each image
    first_frame: asyncio.Event = field(default_factory=asyncio.Event)
    error: str = ""


def camera_message() -> bytes:
    """The first message a viser client sends: its camera (a 1280x760 view of the scene)."""
    import msgspec.msgpack
    from viser import _messages

    msg = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.85, -0.35, 0.55),
        fov=0.9,
        near=0.01,
        far=100.0,
        image_height=760,
        image_width=1280,
        look_at=(0.0, 0.25, -0.05),
        up_direction=(0.0, 0.0, 1.0),
    )
    return msgspec.msgpack.encode(msg.as_serializable_dict())


def decode_window(raw: bytes, zstd: Any) -> list[dict[str, Any]]:
    """The messages of one server window (binary buffers are left undecoded)."""
    import msgspec.msgpack

    inner_size = int.from_bytes(raw[0:8], "little")
    compressed_size = int.from_bytes(raw[8:16], "little")
    inner = zstd.decompress(raw[16 : 16 + compressed_size], max_output_size=inner_size)
    window = msgspec.msgpack.decode(inner)
    return list(window.get("messages", ()))


def count_messages(messages: list[dict[str, Any]], counts: WatcherCounts) -> None:
    """Update `counts` with one window's messages."""
    for m in messages:
        kind = m.get("type")
        if kind == "GuiImageMessage":
            label = (m.get("props") or {}).get("label") or ""
            if str(label).startswith(US_LABEL_PREFIX):
                counts.us_uuid = str(m.get("uuid"))
        elif (
            kind == "GuiUpdateMessage"
            and counts.us_uuid is not None
            and m.get("uuid") == counts.us_uuid
            and "_data" in (m.get("updates") or {})
        ):
            counts.us_frames += 1
            counts.us_times.append(time.monotonic())
            counts.first_frame.set()


async def watch(url: str, counts: WatcherCounts, stop: asyncio.Event) -> None:
    """Be one watcher until `stop` is set."""
    import viser
    import websockets
    import zstandard

    zstd = zstandard.ZstdDecompressor()
    try:
        async with websockets.connect(
            url,
            subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
            compression=None,
            open_timeout=60,
        ) as ws:
            await ws.send(camera_message())
            while not stop.is_set():
                try:
                    raw = await asyncio.wait_for(ws.recv(), timeout=0.5)
                except TimeoutError:
                    continue
                if not isinstance(raw, bytes):
                    continue
                counts.windows += 1
                counts.bytes += len(raw)
                count_messages(decode_window(raw, zstd), counts)
    except Exception as exc:  # reported in the figures, never a traceback
        counts.error = f"{type(exc).__name__}: {exc}"
        counts.first_frame.set()


async def watch_foxglove(url: str, counts: WatcherCounts, stop: asyncio.Event) -> None:
    """Be one Foxglove client until `stop` is set: subprotocol `foxglove.websocket.v1`, read
    serverInfo and advertise, subscribe to every advertised channel (as a layout with an image,
    a 3D view and plots does), count the messages on the ultrasound channel."""
    import websockets

    try:
        async with websockets.connect(
            url,
            subprotocols=[websockets.Subprotocol("foxglove.websocket.v1")],
            max_size=None,
            compression=None,
            open_timeout=60,
        ) as ws:
            us_sub = -1
            while not stop.is_set():
                try:
                    raw = await asyncio.wait_for(ws.recv(), timeout=0.5)
                except TimeoutError:
                    continue
                counts.windows += 1
                counts.bytes += len(raw)
                if isinstance(raw, str):
                    msg = json.loads(raw)
                    if msg.get("op") == "advertise":
                        subs = []
                        for i, ch in enumerate(msg["channels"]):
                            subs.append({"id": i, "channelId": ch["id"]})
                            if ch["topic"] == "/ultrasound/image":
                                us_sub = i
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif raw[0] == 0x01 and int.from_bytes(raw[1:5], "little") == us_sub:
                    counts.us_frames += 1
                    counts.first_frame.set()
    except Exception as exc:  # reported in the figures, never a traceback
        counts.error = f"{type(exc).__name__}: {exc}"
        counts.first_frame.set()


async def run_watchers(
    url: str,
    clients: int,
    seconds: float,
    *,
    ready_timeout_s: float = 120.0,
    wait_for_go: bool = False,
    foxglove_url: str = "",
    foxglove_clients: int = 0,
) -> dict[str, Any]:
    """Connect `clients` viser watchers (and `foxglove_clients` Foxglove clients), wait for
    each one's first frame, count for `seconds` (after a line on standard input when
    `wait_for_go`)."""
    stop = asyncio.Event()
    counts = [WatcherCounts() for _ in range(clients)]
    fox = [WatcherCounts() for _ in range(foxglove_clients)]
    tasks = [asyncio.create_task(watch(url, c, stop)) for c in counts]
    tasks += [asyncio.create_task(watch_foxglove(foxglove_url, c, stop)) for c in fox]
    every = counts + fox
    try:
        await asyncio.wait_for(
            asyncio.gather(*(c.first_frame.wait() for c in every)), ready_timeout_s
        )
    except TimeoutError:
        pass
    print(json.dumps({"ready": sum(c.us_frames > 0 for c in every)}), flush=True)
    if wait_for_go:  # the bench says when its measurement window opens
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)
    start = [(c.us_frames, c.bytes) for c in counts]
    fox0 = [c.us_frames for c in fox]
    t0 = time.perf_counter()
    m0 = time.monotonic()
    await asyncio.sleep(seconds)
    elapsed = time.perf_counter() - t0
    m1 = time.monotonic()
    end = [(c.us_frames, c.bytes) for c in counts]
    fox_fps = [(c.us_frames - f0) / elapsed for c, f0 in zip(fox, fox0, strict=True)]
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    fps = [(e[0] - s[0]) / elapsed for s, e in zip(start, end, strict=True)]
    kbps = [(e[1] - s[1]) / elapsed / 1e3 for s, e in zip(start, end, strict=True)]
    return {
        "clients": clients,
        "seconds": round(elapsed, 3),
        "ultrasound_fps_per_client": [round(f, 2) for f in fps],
        "kB_per_s_per_client": [round(k, 1) for k in kbps],
        "frames_per_client": [e[0] - s[0] for s, e in zip(start, end, strict=True)],
        # when each watcher got each image of the window (time.monotonic(), the clock every
        # process of this machine shares), so the bench can count them by what the probe did
        "ultrasound_times_per_client": [
            [round(t, 4) for t in c.us_times if m0 <= t <= m1] for c in counts
        ],
        "foxglove_ultrasound_fps_per_client": [round(f, 2) for f in fox_fps],
        "errors": [c.error for c in every if c.error],
    }


def main(argv: list[str] | None = None) -> int:
    """Command line of the watcher process."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", required=True, help="viser address, ws://HOST:PORT")
    p.add_argument("--clients", type=int, default=1)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--wait-for-go", action="store_true", help="count after a line on stdin")
    p.add_argument("--foxglove-url", default="", help="Foxglove server, ws://HOST:PORT")
    p.add_argument("--foxglove-clients", type=int, default=0)
    args = p.parse_args(argv)
    result = asyncio.run(
        run_watchers(
            args.url,
            args.clients,
            args.seconds,
            wait_for_go=args.wait_for_go,
            foxglove_url=args.foxglove_url,
            foxglove_clients=args.foxglove_clients,
        )
    )
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
