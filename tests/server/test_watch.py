"""Watching at scale: the Foxglove live server speaks foxglove.websocket.v1 with the session
schemas and keeps the studio's access rules, and many non-rendering viser watchers (one of
them stalled) all get frames while the 20 Hz loop keeps ticking."""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
import websockets
from _async_run import run_coro

from server.cli.bench import headless
from server.sessions import schema
from server.studio import BadRequest, RunningStudio, StudioConfig, Unavailable, start_studio
from server.studio.fake_rig import FakeRig
from server.studio.foxglove import SUBPROTOCOL, FoxgloveServer
from server.studio.simloop import SimLoop

TOKEN = "watch-token-7"


@pytest.fixture(scope="module")
def loop() -> Iterator[SimLoop]:
    sim = SimLoop(FakeRig, realtime=True)
    sim.start()
    try:
        yield sim
    finally:
        sim.stop()


async def _connect(url: str, **kw: Any) -> Any:
    return await websockets.connect(
        url,
        subprotocols=[websockets.Subprotocol(SUBPROTOCOL)],
        max_size=None,
        open_timeout=10,
        **kw,
    )


async def _session(url: str, topics: list[str], want: int) -> dict[str, Any]:
    """Connect, read serverInfo and advertise, subscribe to `topics`, collect `want` messages
    per topic."""
    ws = await _connect(url)
    try:
        info = json.loads(await ws.recv())
        adv = json.loads(await ws.recv())
        by_topic = {c["topic"]: c for c in adv["channels"]}
        subs = [{"id": i, "channelId": by_topic[t]["id"]} for i, t in enumerate(topics)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        got: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
        deadline = time.monotonic() + 20
        while min(len(v) for v in got.values()) < want and time.monotonic() < deadline:
            raw = await asyncio.wait_for(ws.recv(), 10)
            assert isinstance(raw, bytes) and raw[0] == 0x01
            sub_id, ns = struct.unpack_from("<IQ", raw, 1)
            got[topics[sub_id]].append((ns, raw[13:]))
        return {"info": info, "advertise": adv, "channels": by_topic, "got": got}
    finally:
        await ws.close()


def test_foxglove_client_reads_server_info_advertise_and_decodes_messages(
    loop: SimLoop,
) -> None:
    fox = FoxgloveServer(loop, port=0)
    fox.start()
    try:
        topics = ["/ultrasound/image", "/probe/pose", "/tf", "/wrench/filtered"]
        out = run_coro(_session(fox.url, topics, want=3))
    finally:
        fox.stop()
    assert out["info"]["op"] == "serverInfo" and out["info"]["capabilities"] == []
    channels = out["advertise"]["channels"]
    assert out["advertise"]["op"] == "advertise"
    assert any(c["schemaName"] == "foxglove.CompressedImage" for c in channels)
    for c in channels:  # the session files' schemas, from the one schema source
        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
        assert c["schemaName"] == schema.TOPIC_SCHEMAS[schema.Topic(c["topic"])]
        assert json.loads(c["schema"]) == schema.SCHEMAS[c["schemaName"]]
    for topic, messages in out["got"].items():
        assert len(messages) >= 3, topic
        s = json.loads(out["channels"][topic]["schema"])
        times = [ns for ns, _ in messages]
        assert times == sorted(times) and len(set(times)) == len(times)  # one per tick
        for ns, payload in messages:
            msg = json.loads(payload)
            jsonschema.validate(msg, s)
            assert msg["timestamp"]["sec"] * 10**9 + msg["timestamp"]["nsec"] == ns
    image = json.loads(out["got"]["/ultrasound/image"][-1][1])
    assert image["format"] == "jpeg" and image["frame_id"] == "ultrasound"
    assert base64.b64decode(image["data"])[:2] == b"\xff\xd8"  # a JPEG
    tf = json.loads(out["got"]["/tf"][-1][1])
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("base", "probe")


def test_unsubscribe_stops_the_stream_and_unknown_ops_get_a_status(loop: SimLoop) -> None:
    async def go(url: str) -> tuple[int, dict[str, Any]]:
        ws = await _connect(url)
        try:
            await ws.recv()
            adv = json.loads(await ws.recv())
            cid = next(c["id"] for c in adv["channels"] if c["topic"] == "/probe/pose")
            await ws.send(
                json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": cid}]})
            )
            first = await asyncio.wait_for(ws.recv(), 10)
            assert struct.unpack_from("<I", first, 1)[0] == 7
            await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [7]}))
            await ws.send(json.dumps({"op": "setParameters", "parameters": []}))
            status: dict[str, Any] = {}
            late = 0
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.3)
                except TimeoutError:
                    continue
                if isinstance(raw, str):
                    status = json.loads(raw)
                elif time.monotonic() > end - 1.0:  # after the unsubscribe has landed
                    late += 1
            return late, status
        finally:
            await ws.close()

    fox = FoxgloveServer(loop, port=0)
    fox.start()
    try:
        late, status = run_coro(go(fox.url))
    finally:
        fox.stop()
    assert late == 0
    assert status["op"] == "status" and status["level"] == 1 and "read-only" in status["message"]


def test_foxglove_access_rules(loop: SimLoop) -> None:
    with pytest.raises(BadRequest, match="token"):
        FoxgloveServer(loop, host="0.0.0.0", port=0)  # non-loopback without a token: refused

    fox = FoxgloveServer(loop, port=0, token=TOKEN)
    fox.start()
    try:

        async def refused(url: str, **kw: Any) -> int:
            with pytest.raises(websockets.InvalidStatus) as info:
                await _connect(url, **kw)
            return int(info.value.response.status_code)

        assert run_coro(refused(fox.url)) == 401
        assert run_coro(refused(fox.url + "/?token=wrong")) == 401
        out = run_coro(_session(fox.url + f"/?token={TOKEN}", ["/probe/pose"], want=1))
        assert len(out["got"]["/probe/pose"]) >= 1
        header = {"Authorization": f"Bearer {TOKEN}"}
        ok = run_coro(_session_with_headers(fox.url, header))
        assert ok["op"] == "serverInfo"
        assert fox.refused == 2
    finally:
        fox.stop()


async def _session_with_headers(url: str, headers: dict[str, str]) -> dict[str, Any]:
    ws = await _connect(url, additional_headers=headers)
    try:
        return dict(json.loads(await ws.recv()))
    finally:
        await ws.close()


def test_serve_wires_the_foxglove_port_and_refuses_a_taken_one(
    loop: SimLoop, tmp_path: Path
) -> None:
    rs = start_studio(
        StudioConfig(data_root=tmp_path, rig="fake"), port=8580, api_port=8590, foxglove_port=0
    )
    try:
        assert rs.foxglove is not None and rs.foxglove_url == f"ws://127.0.0.1:{rs.foxglove.port}"
        out = run_coro(_session(rs.foxglove_url, ["/ultrasound/image"], 2))
        assert len(out["got"]["/ultrasound/image"]) >= 2
        with pytest.raises(Unavailable, match="Foxglove"):
            start_studio(
                StudioConfig(data_root=tmp_path / "other", rig="fake"),
                port=8580,
                api_port=8590,
                foxglove_port=rs.foxglove.port,
            )
    finally:
        rs.stop()


@pytest.fixture()
def studio_with_watchers(tmp_path: Path) -> Iterator[RunningStudio]:
    rs = start_studio(StudioConfig(data_root=tmp_path, rig="fake"), port=8680, api_port=8690)
    try:
        yield rs
    finally:
        rs.stop()


@pytest.mark.slow
def test_many_non_rendering_watchers_all_get_frames_while_the_loop_ticks(
    studio_with_watchers: RunningStudio,
) -> None:
    rs = studio_with_watchers
    url = rs.viser_url.replace("http://", "ws://")
    n = 10
    # nobody watches yet: the UI thread passes the snapshots over (no JPEG, no scene updates)
    assert not rs.ui._all_panels()
    sent0, idle0 = rs.ui.frames_sent, rs.ui.idle_frames
    time.sleep(1.0)
    assert rs.ui.frames_sent == sent0 and rs.ui.idle_frames > idle0 + 5

    async def slow_watcher(stop: asyncio.Event) -> int:
        """Connects like a browser, then takes one window a second (a stalled tab)."""
        got = 0
        async with websockets.connect(
            url,
            subprotocols=[websockets.Subprotocol(f"viser-v{_viser_version()}")],
            max_size=None,
        ) as ws:
            await ws.send(headless.camera_message())
            while not stop.is_set():
                await asyncio.sleep(1.0)
                try:
                    await asyncio.wait_for(ws.recv(), 0.2)
                    got += 1
                except TimeoutError:
                    pass
        return got

    async def watch() -> dict[str, Any]:
        stop = asyncio.Event()
        counts = [headless.WatcherCounts() for _ in range(n)]
        tasks = [asyncio.create_task(headless.watch(url, c, stop)) for c in counts]
        slow = asyncio.create_task(slow_watcher(stop))
        await asyncio.wait_for(asyncio.gather(*(c.first_frame.wait() for c in counts)), 120)
        deadline = time.monotonic() + 240  # every browser's panels built (seconds when idle)
        while len(rs.ui._all_panels()) < n + 1 and time.monotonic() < deadline:
            await asyncio.sleep(0.2)
        await asyncio.sleep(1.0)
        ticks0 = rs.studio.loop.ticks_total
        start = [c.us_frames for c in counts]
        await asyncio.sleep(4.0)
        out = {
            "frames": [c.us_frames - s for c, s in zip(counts, start, strict=True)],
            "ticks": rs.studio.loop.ticks_total - ticks0,
            "panels": len(rs.ui._all_panels()),
            "frames_sent": rs.ui.frames_sent,
            "errors": [c.error for c in counts if c.error],
            "timed": all(len(c.us_times) == c.us_frames for c in counts),
            "ordered": all(c.us_times == sorted(c.us_times) for c in counts),
        }
        stop.set()
        await asyncio.gather(*tasks, slow)
        return out

    # the fake rig images tissue only in contact, and its texture moves with the probe: press
    # the probe on the skin and keep it moving, so every frame is new
    T = rs.studio.latest().obs.T_base_probe.copy()
    T[2, 3] -= 0.12
    rs.studio.set_guide_target(None, T)
    deadline = time.monotonic() + 60
    while not rs.studio.latest().obs.in_contact and time.monotonic() < deadline:
        time.sleep(0.1)
    T = np.asarray(rs.studio.latest().obs.T_base_probe, dtype=float).copy()
    out = run_coro(asyncio.wait_for(_while_sweeping(rs, T, watch()), 400))
    assert not out["errors"]
    assert out["panels"] == n + 1, out  # every watcher got its own panels, the slow one too
    assert out["ticks"] >= 20  # the loop kept ticking (4 s at 20 Hz is 80 on an idle machine)
    assert min(out["frames"]) >= 4, out  # every reading watcher kept receiving frames
    assert out["timed"] and out["ordered"]  # each image's arrival time, for `bench studio`


async def _while_sweeping(rs: RunningStudio, T0: np.ndarray, job: Any) -> Any:
    task = asyncio.ensure_future(job)
    t = 0.0
    while not task.done():
        T = T0.copy()
        T[0, 3] += 0.03 * np.sin(t)
        await asyncio.to_thread(rs.studio.set_guide_target, None, T)
        t += 0.3
        await asyncio.sleep(0.1)
    return task.result()


def _viser_version() -> str:
    import viser

    return str(viser.__version__)


def test_the_foxglove_layout_shows_only_live_topics() -> None:
    from server.studio.foxglove import LIVE_TOPICS

    layout = json.loads(
        (Path(__file__).parents[2] / "web" / "foxglove" / "liverscan-live.json").read_text()
    )
    live = {str(t) for t in LIVE_TOPICS}
    used: set[str] = set()

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if key in ("imageTopic", "value", "topicPath") and isinstance(value, str):
                    used.add(value.split(".")[0])
                walk(value)
            if "topics" in node:
                used.update(node["topics"])
        elif isinstance(node, list):
            for item in node:
                walk(item)

    walk(layout["configById"])
    assert used and used <= live, used - live
    assert "/ultrasound/image" in used


def test_the_ui_rate_drops_while_the_loop_misses_ticks_and_comes_back() -> None:
    from server.studio.ui.stream import RateGovernor

    gov = RateGovernor(max_hz=20.0, min_hz=2.0, window_s=5.0, tolerated=0.01)
    t, missed = 0.0, 0
    assert gov.update(t, missed) == pytest.approx(1 / 20)
    for _ in range(12):  # 10 late ticks in every 5 s: down to the floor, never below
        t += 5.0
        missed += 10
        gov.update(t, missed)
    assert gov.rate_hz == 2.0
    t += 5.0
    missed += 1  # one late tick in 100 (a scan's DETECT render) is tolerated: one step up
    gov.update(t, missed)
    assert gov.rate_hz == 3.0
    rates = []
    for _ in range(10):  # the loop keeps time: back up to the loop's rate, ×1.25 a window
        t += 5.0
        gov.update(t, missed)
        rates.append(gov.rate_hz)
    assert rates[:3] == pytest.approx([4.0, 5.0, 6.25])  # at least 1 Hz, then ×1.25
    assert rates[-1] == 20.0 and rates.index(20.0) == 8  # 45 s from 3 Hz, never above
    t += 5.0
    missed += 30  # many late ticks: down by ×0.6
    gov.update(t, missed)
    assert gov.rate_hz == pytest.approx(12.0)
    assert gov.windows == 12 + 1 + 10 + 1  # every window judged (`bench studio --settle`)
    gov.update(t + 1.0, missed)  # within a window: nothing judged
    assert gov.windows == 24
    with pytest.raises(ValueError):
        RateGovernor(min_hz=0.0)
    with pytest.raises(ValueError):
        RateGovernor(boost=0.9)


def test_a_replay_shows_its_own_view_and_hides_it_after() -> None:
    from types import SimpleNamespace

    from server.studio.ui.context import LiveView

    image, plot = SimpleNamespace(visible=False), SimpleNamespace(visible=False)
    view = LiveView(image, plot)
    assert not view.held
    view.held = True  # a replay starts in this browser: its own view appears
    assert view.held and image.visible and plot.visible
    view.held = False
    assert not image.visible and not plot.visible


def test_frames_are_logged_with_contact_and_whether_their_image_was_new() -> None:
    from types import SimpleNamespace

    from server.studio.ui.stream import FrameMaker

    dark = np.zeros((64, 48), dtype=np.uint8)
    tissue = np.random.default_rng(0).integers(0, 255, (64, 48), dtype=np.uint8)

    def snap(tick: int, image: np.ndarray, contact: bool) -> Any:
        obs = SimpleNamespace(
            ultrasound=image, t_s=tick / 20, wrench_filtered=np.zeros(6), in_contact=contact
        )
        return SimpleNamespace(tick=tick, obs=obs)

    frames = FrameMaker()
    for tick, (image, contact) in enumerate(
        [(dark, False), (dark, False), (tissue, True), (tissue, True), (tissue[::-1], True)]
    ):
        frames.make(snap(tick, image, contact), None)
    log = list(frames.log)
    assert [(c, n) for _, c, n in log] == [
        (False, True), (False, False), (True, True), (True, False), (True, True)
    ]  # fmt: skip
    assert frames.new_images == 3
    assert all(b[0] >= a[0] for a, b in itertools.pairwise(log))


def test_in_contact_rates_count_each_watchers_images_while_the_probe_is_on_the_skin() -> None:
    from server.cli.bench.studio import in_contact_rates

    # 1 s in the air with a view that repeats (`--rig fake`, or no receiver noise: one new
    # image), then 1 s on the skin, a new image a frame
    at = [0.05 * k for k in range(40)]
    log = [(t, k >= 20, k == 0 or k >= 20) for k, t in enumerate(at)]
    every = [t + 0.004 for t in at[20:]]  # got each image 4 ms after its frame was made
    half = every[::2]
    air_only = [at[0] + 0.004]
    out = in_contact_rates(log, [every, half, air_only], 0.0, 2.0)
    assert out["in_contact_s"] == pytest.approx(1.0)
    assert out["in_contact_fraction"] == pytest.approx(0.5)
    assert out["ui_frames_in_contact_per_s"] == pytest.approx(20.0)
    assert out["ui_new_images_in_contact_per_s"] == pytest.approx(20.0)
    assert out["ultrasound_fps_in_contact_per_client"] == pytest.approx([20.0, 10.0, 0.0])
    assert out["ultrasound_fps_in_contact_min"] == 0.0
    # frames outside the window are not counted; a window without contact reports none
    assert in_contact_rates(log, [every], 0.0, 0.9)["in_contact_s"] == 0.0
    assert "ultrasound_fps_in_contact_min" not in in_contact_rates(log, [every], 0.0, 0.9)


def test_the_studio_reads_every_icon_of_its_panels_once_at_start() -> None:
    import re

    import viser
    from viser._icons import svg_from_icon

    from server.studio.ui.app import STUDIO_ICONS, warm_icons

    ui_dir = Path(__file__).resolve().parents[2] / "server" / "studio" / "ui"
    used = {
        str(getattr(viser.Icon, name))
        for path in ui_dir.glob("*.py")
        for name in re.findall(r"viser\.Icon\.([A-Z0-9_]+)", path.read_text())
    }
    assert used and used == set(STUDIO_ICONS)  # an icon added to a panel belongs in the list
    svg_from_icon.cache_clear()
    assert warm_icons() == len(STUDIO_ICONS)
    warmed = svg_from_icon.cache_info()
    assert warmed.currsize == len(STUDIO_ICONS) and warmed.misses == len(STUDIO_ICONS)
    for name in STUDIO_ICONS:  # a browser's panels now read none of them from the archive
        svg_from_icon(name)  # type: ignore[arg-type]
    after = svg_from_icon.cache_info()
    assert after.misses == warmed.misses and after.hits == warmed.hits + len(STUDIO_ICONS)
