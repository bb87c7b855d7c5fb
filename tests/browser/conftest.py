"""Fixtures of the browser tests: one studio on the simulated lab and Debian's chromium."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from server.cli.bench.studio import CHROMIUM, CHROMIUM_ARGS

VIEWPORT = {"width": 1100, "height": 720}


@pytest.fixture(scope="session")
def chromium() -> Iterator[Any]:
    if not Path(CHROMIUM).exists():
        pytest.fail("Debian's chromium is missing: `make chromium` (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from server.studio import StudioConfig, start_studio

    data = tmp_path_factory.mktemp("studio-data")
    rs = start_studio(StudioConfig(data_root=data, rig="sim"), port=8180, api_port=8190)
    yield rs
    rs.stop()


@pytest.fixture(scope="module")
def scan_ready(running: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A real enBIP model and hand-eye calibration in the running studio's data folder.

    Three scripted demos imaged by the ultrasound simulator (`tests/server/_scan_setup.py`)
    are recorded and trained on in a separate folder, so the studio's Library keeps only the
    sessions the tests record; the calibration runs on the studio's own rig (sim thread).
    """
    import shutil
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "server"))
    from _scan_setup import fast_library

    from server.pipelines.scan_runner import enbip_dirs, load_or_calibrate

    demos = fast_library(tmp_path_factory, count=3)
    (model,) = enbip_dirs(demos)
    data = running.studio.data_root
    shutil.copytree(model, data / "models" / model.name)
    running.studio.loop.call(lambda rig: load_or_calibrate(data, rig), timeout_s=180)
    return model.name


@pytest.fixture
def open_page(chromium: Any, running: Any) -> Iterator[Callable[[], Any]]:
    """Open the studio in a fresh browser context (a new, empty profile each time)."""
    contexts: list[Any] = []

    def open_() -> Any:
        ctx = chromium.new_context(viewport=VIEWPORT)
        contexts.append(ctx)
        page = ctx.new_page()
        before = set(running.ui.panels)
        page.goto(running.viser_url)
        page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=60_000)
        deadline = time.time() + 20
        while not set(running.ui.panels) - before and time.time() < deadline:
            time.sleep(0.05)
        (page.client_id,) = set(running.ui.panels) - before  # the viser client of this page
        page.wait_for_timeout(2500)  # first WebGL frames under swiftshader
        return page

    yield open_
    for ctx in contexts:
        ctx.close()
    deadline = time.time() + 10
    while running.ui.panels and time.time() < deadline:  # wait for the disconnects
        time.sleep(0.05)
