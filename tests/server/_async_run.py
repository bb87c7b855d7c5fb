"""`asyncio.run` for the tests that speak websockets to a studio."""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Coroutine
from typing import Any


def run_coro(coro: Coroutine[Any, Any, Any]) -> Any:
    """`asyncio.run` on a thread of its own: a browser test's Playwright (sync API) may hold
    an event loop on the main thread for the rest of the session."""
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, coro).result()
