"""`liverscan bench soak`'s figures from its per-scan rows, and the heap trim it can report."""

from __future__ import annotations

import pytest

from server.cli.bench.soak import malloc_trim, rss_mb, summarize


def _row(k: int, rss: float, *, trimmed: float | None = None, missed: int = 0) -> dict:
    row = {"scan": k, "success": k != 2, "outcome": "completed" if k != 2 else "end_reached"}
    row.update(rss_mb=rss, ticks=400, missed=missed)
    if trimmed is not None:
        row["rss_trimmed_mb"] = trimmed
    return row


def test_growth_is_counted_from_the_end_of_the_warm_up() -> None:
    rows = [_row(k, 700.0 + 10 * k, trimmed=650.0 + k, missed=k) for k in range(6)]
    out = summarize(rows, warmup=2, errors=[])
    assert out["scans"] == 6 and out["successes"] == 5
    assert out["outcomes"] == {"completed": 5, "end_reached": 1}
    assert out["rss_mb_after_warmup"] == 710.0 and out["rss_mb_end"] == 750.0
    assert out["rss_growth_mb_after_warmup"] == 40.0
    assert out["rss_mb_per_scan_after_warmup"] == pytest.approx(10.0)
    assert out["rss_trimmed_mb_after_warmup"] == 651.0
    assert out["rss_trimmed_growth_mb_after_warmup"] == 4.0
    # missed ticks per hundred scans, first half (0+1+2) against second half (3+4+5)
    assert out["missed_ticks_per_100_scans_first_half"] == 100.0
    assert out["missed_ticks_per_100_scans_second_half"] == 400.0


def test_a_soak_stopped_inside_its_warm_up_still_sums_up() -> None:
    rows = [_row(k, 700.0 + k, trimmed=650.0 + k) for k in range(2)]  # --minutes hit early
    out = summarize(rows, warmup=3, errors=[])
    assert out["rss_mb_after_warmup"] == 700.0 and out["rss_trimmed_mb_after_warmup"] == 650.0
    assert out["rss_trimmed_growth_mb_after_warmup"] == 1.0


def test_without_the_trim_option_there_are_no_trimmed_figures() -> None:
    out = summarize([_row(k, 700.0) for k in range(3)], warmup=1, errors=[])
    assert "rss_trimmed_mb_end" not in out and out["rss_growth_mb_after_warmup"] == 0.0


def test_the_trim_hands_freed_heap_back() -> None:
    blocks = [bytearray(64 * 1024) for _ in range(4000)]  # ~250 MB in small heap blocks
    del blocks[::2]  # free every other one: a fragmented heap malloc keeps
    before = rss_mb()
    assert malloc_trim() is True  # glibc, as on every machine this project runs on
    assert before - rss_mb() > 50.0  # most of the ~125 MB freed in the holes went back
    del blocks
