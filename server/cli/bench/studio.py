"""`liverscan bench studio`: the 20 Hz loop and the ultrasound view with watchers.

Starts the studio, drives the arm (autonomous scans, one after another, when the data folder
has trained models, else a hand-guided sweep with the probe on the skin, so every tick images
tissue) and lets N watchers look:

- browsers (default): headless chromium pages on the studio; each page counts how often the
  ultrasound <img> changes (polling its `src` every 5 ms). Their software WebGL shares this
  machine's CPU, so the figure measures the machine as much as the server.
- `--headless-clients`: websocket clients that speak viser's protocol and receive the whole
  stream without rendering it (`server/cli/bench/headless.py`), all in one separate process;
  each counts the ultrasound image updates it receives.

Reports the loop's missed ticks (ticks that finished after their 50 ms slot), tick median/p95,
the ultrasound frames per second of each watcher and the machine's load average. With
`--headless-clients` it also reports the rates while the probe was on the skin
(`ultrasound_fps_in_contact_*`, `ui_*_in_contact_per_s`, `in_contact_fraction`). viser does not
resend an image equal to the one before; the simulator's frames all differ (each has its own draw
of the receiver's noise, also off the skin), but with `--rig fake` or a simulator without that
noise the view off the skin repeats, and the whole-window count falls below the in-contact one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader",
]  # fmt: skip

# Counts how often the ultrasound image changes: polls every 5 ms for the src of the panel's
# <img> with a blob: source (React may swap the element or its src; both are caught).
COUNTER_JS = """
() => {
  window.__usCount = 0;
  let last = null;
  window.__usTimer = setInterval(() => {
    const img = Array.from(document.querySelectorAll('img')).find(
      (i) => i.src.startsWith('blob:'));
    const src = img ? img.src : null;
    if (src !== null && src !== last) {
      if (last !== null) window.__usCount += 1;
      last = src;
    }
  }, 5);
}
"""
READ_JS = "() => window.__usCount"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `liverscan bench studio`."""
    parser.add_argument("--browsers", type=int, default=3, help="browsers watching (default 3)")
    parser.add_argument(
        "--clients",
        type=int,
        default=None,
        metavar="N",
        help="watchers: browsers, or with --headless-clients websocket clients (overrides "
        "--browsers)",
    )
    parser.add_argument(
        "--headless-clients",
        action="store_true",
        help="watch with websocket clients that receive viser's stream without rendering it "
        "(up to 100), instead of browsers",
    )
    parser.add_argument(
        "--foxglove-clients",
        type=int,
        default=0,
        metavar="K",
        help="with --headless-clients: also serve Foxglove live and connect K Foxglove clients "
        "subscribed to every channel; reports their ultrasound images/s",
    )
    parser.add_argument(
        "--seconds", type=float, default=20.0, help="measurement window in seconds (default 20)"
    )
    parser.add_argument(
        "--settle",
        type=float,
        default=30.0,
        metavar="S",
        help="with --headless-clients: after the watchers joined (building their panels makes "
        "the loop late and the UI rate drop), wait until the UI's rate governor has judged a "
        "window begun after the join and the rate is back at 20 Hz, at most S seconds, before "
        "measuring (default 30; 0 measures at once); the wait is reported",
    )
    parser.add_argument(
        "--rig",
        choices=("sim", "fake"),
        default="sim",
        help="sim: the pybullet lab with B-mode imaging (default); fake: kinematics only",
    )
    parser.add_argument(
        "--viewport",
        default="1280x760",
        metavar="WxH",
        help="browser window size (default 1280x760); software WebGL cost grows with pixels",
    )
    parser.add_argument(
        "--seg-model",
        default="",
        metavar="ID|truth",
        help="segmentation model of the scans (default: the scan's own choice; 'truth': the "
        "simulator's masks, no network on the loop)",
    )
    parser.add_argument(
        "--no-scan",
        action="store_true",
        help="use the hand-guided sweep even when a trained model exists",
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure and return the figures."""
    from server.dataroot import DataRoot
    from server.errors import InvalidArgument
    from server.studio import StudioConfig, start_studio

    headless = bool(args.headless_clients)
    n = args.clients if args.clients is not None else (args.browsers if not headless else 0)
    most = 100 if headless else 10
    if not 0.0 <= args.settle <= 600.0:
        raise InvalidArgument(f"--settle must be 0-600 seconds, got {args.settle}")
    if not 0 <= n <= most or not 2.0 <= args.seconds <= 600.0:
        what = "--clients" if headless else "--clients (or --browsers)"
        raise InvalidArgument(f"use {what} in [0, {most}] and --seconds in [2, 600]")
    if n and not headless and not Path(CHROMIUM).exists():
        raise InvalidArgument(
            f"{CHROMIUM} is missing: apt-get install chromium (or `make chromium`), "
            "or watch with --headless-clients"
        )
    try:
        width, height = (int(v) for v in str(args.viewport).lower().split("x"))
    except ValueError:
        raise InvalidArgument(
            f"--viewport {args.viewport!r}: use WIDTHxHEIGHT, e.g. 1280x760"
        ) from None
    data = Path(args.data)
    has_model = bool(DataRoot(data).enbip_models())
    use_scan = has_model and not args.no_scan and args.rig == "sim"
    root = data if use_scan else Path(tempfile.mkdtemp(prefix="liverscan-bench-"))
    load_before = os.getloadavg()
    fox = int(args.foxglove_clients)
    if not 0 <= fox <= 10 or (fox and not headless):
        raise InvalidArgument("--foxglove-clients (0 to 10) goes with --headless-clients")
    running = start_studio(
        StudioConfig(data_root=root, rig=args.rig),
        port=8380,
        api_port=8390,
        foxglove_port=0 if fox else None,
    )
    try:
        if headless:
            measured = _measure_headless(
                running, n, args.seconds, use_scan, fox, args.seg_model, args.settle
            )
        else:
            measured = _measure_browsers(
                running, n, args.seconds, use_scan, (width, height), args.seg_model
            )
    finally:
        running.stop()
    fps = measured.pop("fps")
    stats = measured.pop("stats")
    out: dict[str, Any] = {
        "rig": args.rig,
        "load": "scan" if use_scan else "guided_sweep",
        "seg_model": (args.seg_model or "default") if use_scan else None,
        "mode": "headless" if headless else "browser",
        "clients": n,
        "browsers": 0 if headless else n,
    }
    if not headless:
        out["viewport"] = f"{width}x{height}"
    out.update(
        {
            "seconds": round(measured.pop("elapsed"), 2),
            "ticks": stats.ticks,
            "missed_ticks": stats.missed,
            "missed_fraction": stats.missed_fraction,
            "tick_ms_median": stats.tick_ms_median,
            "tick_ms_p95": stats.tick_ms_p95,
            "ultrasound_fps_per_client": [round(f, 2) for f in fps],
            "ultrasound_fps_min": round(min(fps), 2) if fps else math.nan,
            "ultrasound_fps_median": round(float(np.median(fps)), 2) if fps else math.nan,
        }
    )
    if not headless:
        out["ultrasound_fps_per_browser"] = out["ultrasound_fps_per_client"]
    out.update(measured)
    out["load_average_before"] = [round(v, 2) for v in load_before]
    out["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    return out


class _Drive:
    """Keeps the arm busy during the measurement: scans back to back, or the guided sweep."""

    def __init__(self, studio: Any, use_scan: bool, seg_model: str = "") -> None:
        self.studio = studio
        self.seg_model = seg_model
        self.use_scan = use_scan
        self.scans = 0
        self.origin = np.eye(4)
        self.sweep_t = 0.0
        if not use_scan:
            self.origin = _press_on_skin(studio)

    def step(self) -> None:
        """Call every 0.25 s: restarts a finished scan, or moves the sweep on."""
        from server.errors import InvalidArgument
        from server.studio import StudioError

        if self.use_scan:
            if not self.studio.scans.running:
                try:
                    self.studio.start_scan(None, _scan_options(self.seg_model))
                except StudioError as exc:
                    raise InvalidArgument(f"cannot start a scan: {exc}") from None
                self.scans += 1
        else:
            self.sweep_t = _sweep_step(self.studio, self.origin, self.sweep_t)

    def scan_state(self) -> Any:
        """The last scan's state (None without scans)."""
        return self.studio.scans.status().get("state") if self.use_scan else None


def _settle(running: Any, drive: Any, most_s: float) -> float:
    """Wait (the drive going on) until the UI's governor has judged a whole window that began
    after the watchers joined and the rate is at its maximum, at most `most_s` seconds; returns
    the seconds waited.

    The rate alone is not enough: the window open while the watchers joined holds the late
    ticks of their panels' set-up, and judging it cuts the rate inside the measurement (×0.6,
    then 15 s back up: 18 UI frames/s over 40 s where the loop allows 20).
    """
    t0 = time.monotonic()
    governor = getattr(running.ui, "governor", None)
    if governor is None or most_s <= 0.0:
        return 0.0
    w0 = governor.windows
    while time.monotonic() - t0 < most_s:
        if governor.windows >= w0 + 2 and governor.rate_hz >= governor.max_hz:
            break
        drive.step()
        time.sleep(0.25)
    return round(time.monotonic() - t0, 1)


def _ui_rate(ui: Any) -> float | None:
    """The UI's frame rate as its governor left it (None before the governor existed)."""
    governor = getattr(ui, "governor", None)
    return None if governor is None else round(float(governor.rate_hz), 2)


def _say(text: str) -> None:
    print(f"bench studio: {text}", file=sys.stderr, flush=True)


class _ThreadCPU:
    """CPU seconds each thread of this process used during the window (from /proc): unlike
    wall-clock tick times, they barely depend on what else the machine runs."""

    def __init__(self) -> None:
        self.start = self._read()
        self.t0 = time.perf_counter()

    @staticmethod
    def _read() -> dict[str, float]:
        import threading

        names = {t.native_id: t.name for t in threading.enumerate()}
        tick = os.sysconf("SC_CLK_TCK")
        out: dict[str, float] = {}
        for task in Path("/proc/self/task").glob("*"):
            try:
                fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            name = names.get(int(task.name), "other")
            out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
        return out

    def per_s(self) -> dict[str, float]:
        """CPU seconds per wall second, by thread name, since construction."""
        end = self._read()
        dt = time.perf_counter() - self.t0
        used = {k: v - self.start.get(k, 0.0) for k, v in end.items()}
        return {k: round(v / dt, 3) for k, v in sorted(used.items()) if v > 0}


def _measure_browsers(
    running: Any,
    n: int,
    seconds: float,
    use_scan: bool,
    viewport: tuple[int, int],
    seg_model: str = "",
) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    studio = running.studio
    with sync_playwright() as p:
        browser = (
            p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            if n
            else None
        )
        pages = []
        for _ in range(n):
            assert browser is not None
            context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
            page = context.new_page()
            page.goto(running.viser_url)
            page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=90_000)
            pages.append(page)
        drive = _Drive(studio, use_scan, seg_model)
        drive.step()
        time.sleep(2.0)  # let the pages render their first frames
        for page in pages:
            page.evaluate(COUNTER_JS)
        window = _window(studio, drive, seconds, f"{n} browsers")
        fps = [float(page.evaluate(READ_JS)) / window["elapsed"] for page in pages]
        if browser is not None:
            browser.close()
    return {**window, "fps": fps}


def _measure_headless(
    running: Any,
    n: int,
    seconds: float,
    use_scan: bool,
    foxglove_clients: int = 0,
    seg_model: str = "",
    settle_s: float = 0.0,
) -> dict[str, Any]:
    from server.errors import InvalidArgument

    studio = running.studio
    drive = _Drive(studio, use_scan, seg_model)
    drive.step()
    watchers = None
    studio.loop.reset_stats()
    joined_at = time.perf_counter()
    if n or foxglove_clients:
        url = running.viser_url.replace("http://", "ws://", 1)
        cmd = [sys.executable, "-m", "server.cli.bench.headless", "--url", url]
        cmd += ["--clients", str(n), "--seconds", str(seconds), "--wait-for-go"]
        if foxglove_clients:
            cmd += ["--foxglove-url", str(running.foxglove_url)]
            cmd += ["--foxglove-clients", str(foxglove_clients)]
        watchers = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert watchers.stdin is not None and watchers.stdout is not None
        deadline = time.time() + 150.0
        ready = None
        while ready is None and time.time() < deadline:  # connect; the drive keeps going
            line = watchers.stdout.readline()
            if not line:
                break
            ready = json.loads(line).get("ready")
        if ready is None:
            watchers.kill()
            raise InvalidArgument("the headless watchers did not connect to the studio")
        while len(running.ui.panels) < n and time.time() < deadline:  # every panel built
            drive.step()
            time.sleep(0.25)
    time.sleep(2.0)
    # while the watchers connected and their panels were built: how long the loop's longest
    # tick was (each browser's panels are Python on viser's threads, against the loop's lock)
    joined = studio.loop.stats()
    join = {
        "join_s": round(time.perf_counter() - joined_at, 2),
        "join_ticks": joined.ticks,
        "join_missed_ticks": joined.missed,
        "join_tick_ms_max": round(joined.tick_ms_max, 1),
    }
    settled = _settle(running, drive, settle_s if watchers is not None else 0.0)
    if watchers is not None:
        assert watchers.stdin is not None
        watchers.stdin.write("go\n")
        watchers.stdin.flush()
    ui0 = (running.ui.frames_sent, running.ui.frames.new_images)
    rate0 = _ui_rate(running.ui)  # after the watchers joined (building 30 panels is work)
    m0 = time.monotonic()
    window = _window(studio, drive, seconds, f"{n} headless watchers")
    m1 = time.monotonic()
    elapsed = window["elapsed"]
    ui_frames = running.ui.frames_sent - ui0[0]
    ui_new = running.ui.frames.new_images - ui0[1]
    result: dict[str, Any] = {"ultrasound_fps_per_client": [], "kB_per_s_per_client": []}
    if watchers is not None:
        assert watchers.stdout is not None
        out, _ = watchers.communicate(timeout=60.0)
        result = json.loads(out.strip().splitlines()[-1])
    kbps = result.get("kB_per_s_per_client", [])
    contact = in_contact_rates(
        list(running.ui.frames.log), result.get("ultrasound_times_per_client", []), m0, m1
    )
    fox_fps = result.get("foxglove_ultrasound_fps_per_client", [])
    return {
        **window,
        "foxglove_clients": foxglove_clients,
        "foxglove_ultrasound_fps_per_client": fox_fps,
        "foxglove_ultrasound_fps_min": round(min(fox_fps), 2) if fox_fps else None,
        "fps": list(result["ultrasound_fps_per_client"]),
        "ui_frames_per_s": round(ui_frames / elapsed, 2),
        # of those, frames whose image changed: the most a watcher can count (viser does not
        # send an image equal to the one before)
        "ui_new_images_per_s": round(ui_new / elapsed, 2),
        "settle_s": settled,
        "ui_rate_hz_at_start": rate0,
        "ui_rate_hz_at_end": _ui_rate(running.ui),
        "watchers_ready": ready if watchers is not None else 0,
        "kB_per_s_per_client_median": round(float(np.median(kbps)), 1) if kbps else 0.0,
        "watcher_errors": result.get("errors", []),
        **join,
        **contact,
    }


def in_contact_rates(
    log: list[tuple[float, bool, bool]], times: list[list[float]], t0: float, t1: float
) -> dict[str, Any]:
    """The frame rates while the probe was on the skin.

    Where the view off the skin repeats (a rig or simulator without receiver noise), viser
    sends it once, and a watcher's count over a whole scan is below the UI's frame rate by the
    share of time the probe spends in the air; in contact it is not. Each frame is shown until
    the next; an image a watcher got is counted for the last frame made before it arrived.

    Args:
        log: the UI's frames ``(time.monotonic(), in contact, image new)`` (`FrameMaker.log`).
        times: for each watcher, when it got each image (the same clock).
        t0, t1: the measurement window.
    """
    frames = [f for f in log if t0 <= f[0] <= t1]
    if len(frames) < 2:
        return {"in_contact_s": 0.0}
    at = np.array([f[0] for f in frames])
    on = np.array([f[1] for f in frames])
    new = np.array([f[2] for f in frames])
    shown = np.diff(np.append(at, t1))  # how long each frame stayed the newest
    contact_s = float(shown[on].sum())
    out: dict[str, Any] = {
        "in_contact_s": round(contact_s, 2),
        "in_contact_fraction": round(contact_s / max(t1 - at[0], 1e-9), 3),
    }
    if contact_s <= 0.0:
        return out
    out["ui_frames_in_contact_per_s"] = round(int(on.sum()) / contact_s, 2)
    out["ui_new_images_in_contact_per_s"] = round(int((on & new).sum()) / contact_s, 2)
    fps = []
    for got in times:
        idx = np.searchsorted(at, np.asarray(got, dtype=float), side="right") - 1
        idx = idx[idx >= 0]
        fps.append(int(on[idx].sum()) / contact_s)
    if fps:
        out["ultrasound_fps_in_contact_per_client"] = [round(f, 2) for f in fps]
        out["ultrasound_fps_in_contact_min"] = round(min(fps), 2)
        out["ultrasound_fps_in_contact_median"] = round(float(np.median(fps)), 2)
    return out


def _window(studio: Any, drive: _Drive, seconds: float, who: str) -> dict[str, Any]:
    """Drive the studio for the measurement window; the loop's stats and CPU per thread over it
    (both modes measure the same way)."""
    studio.loop.reset_stats()
    _say(f"measuring for {seconds:g} s with {who}")
    cpu = _ThreadCPU()
    t0 = time.time()
    while time.time() - t0 < seconds:
        drive.step()
        time.sleep(0.25)
    return {
        "elapsed": time.time() - t0,
        "stats": studio.loop.stats(),
        "cpu_s_per_s_by_thread": cpu.per_s(),
        "scans_started": drive.scans,
        "scan_state_at_end": drive.scan_state(),
    }


def _scan_options(seg_model: str) -> Any:
    """Placement A, strategy A, seed 0: the rig the studio starts with, so a new scan does not
    rebuild it (a rebuild on the sim thread would count as missed ticks)."""
    from server.studio import ScanOptions

    return ScanOptions(placement="A", strategy="A", seg_model=seg_model)


def _press_on_skin(studio: Any) -> np.ndarray:
    """Guide the probe down onto the skin; returns the pose it settled at."""
    T = studio.latest().obs.T_base_probe.copy()
    T[2, 3] -= 0.12
    studio.set_guide_target(None, T)
    deadline = time.time() + 30
    while time.time() < deadline and not studio.latest().obs.in_contact:
        time.sleep(0.1)
    return np.asarray(studio.latest().obs.T_base_probe, dtype=float).copy()


def _sweep_step(studio: Any, origin: np.ndarray, t: float) -> float:
    """Slide the probe ±4 cm along base x under admittance (a period of 8 s)."""
    T = origin.copy()
    T[0, 3] += 0.04 * np.sin(2 * np.pi * t / 8.0)
    studio.set_guide_target(None, T)
    return t + 0.25
