"""`liverscan bench studio`: the 20 Hz loop and the ultrasound view with browsers watching.

Starts the studio, drives the arm (an autonomous scan when the data folder has trained models,
else a hand-guided sweep with the probe on the skin, so every tick images tissue), opens N
headless chromium pages on the studio and counts, in each page, how often the ultrasound
<img> changes (polling its `src` every 5 ms). Reports the loop's missed ticks (ticks that
finished after their 50 ms slot) and the ultrasound frames per second in each browser.
"""

from __future__ import annotations

import argparse
import math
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
        "--seconds", type=float, default=20.0, help="measurement window in seconds (default 20)"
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
        "--no-scan",
        action="store_true",
        help="use the hand-guided sweep even when a trained model exists",
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure and return the figures."""
    from playwright.sync_api import sync_playwright

    from server.dataroot import DataRoot
    from server.errors import InvalidArgument
    from server.studio import StudioConfig, StudioError, start_studio

    if not 0 <= args.browsers <= 10 or not 2.0 <= args.seconds <= 600.0:
        raise InvalidArgument("use --browsers in [0, 10] and --seconds in [2, 600]")
    if args.browsers and not Path(CHROMIUM).exists():
        raise InvalidArgument(
            f"{CHROMIUM} is missing: apt-get install chromium (or `make chromium`)"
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
    running = start_studio(StudioConfig(data_root=root, rig=args.rig), port=8380, api_port=8390)
    studio = running.studio
    try:
        with sync_playwright() as p:
            browser = (
                p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
                if args.browsers
                else None
            )
            pages = []
            for _ in range(args.browsers):
                assert browser is not None
                page = browser.new_context(viewport={"width": width, "height": height}).new_page()
                page.goto(running.viser_url)
                page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=90_000)
                pages.append(page)
            load = "scan" if use_scan else "guided_sweep"
            origin = np.eye(4)
            if use_scan:
                try:
                    studio.start_scan(None, _scan_options())
                except StudioError as exc:
                    raise InvalidArgument(f"cannot start a scan: {exc}") from None
            else:
                origin = _press_on_skin(studio)
            time.sleep(2.0)  # let the pages render their first frames
            for page in pages:
                page.evaluate(COUNTER_JS)
            studio.loop.reset_stats()
            t0 = time.time()
            sweep_t = 0.0
            while time.time() - t0 < args.seconds:
                if not use_scan:
                    sweep_t = _sweep_step(studio, origin, sweep_t)
                time.sleep(0.25)
            elapsed = time.time() - t0
            stats = studio.loop.stats()
            fps = [float(page.evaluate(READ_JS)) / elapsed for page in pages]
            scan_state = studio.scans.status().get("state") if use_scan else None
            if browser is not None:
                browser.close()
    finally:
        running.stop()
    return {
        "rig": args.rig,
        "load": load,
        "browsers": args.browsers,
        "viewport": f"{width}x{height}",
        "seconds": round(elapsed, 2),
        "ticks": stats.ticks,
        "missed_ticks": stats.missed,
        "missed_fraction": stats.missed_fraction,
        "tick_ms_median": stats.tick_ms_median,
        "tick_ms_p95": stats.tick_ms_p95,
        "ultrasound_fps_per_browser": [round(f, 2) for f in fps],
        "ultrasound_fps_min": round(min(fps), 2) if fps else math.nan,
        "scan_state_at_end": scan_state,
    }


def _scan_options() -> Any:
    from server.studio import ScanOptions

    return ScanOptions(placement="A", strategy="A")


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
