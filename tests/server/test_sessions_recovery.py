"""Crash safety: SIGKILL mid-recording, disk full, an unwritable folder, a live .part."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _sessions_fakes import record, samples

from server.errors import RecorderError
from server.sessions import PART_SUFFIX, Recorder
from server.sessions.library import SessionLibrary, load_session

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

# Records synthetic ticks at 20 Hz in real time and prints how many it has handed over.
_RECORD_FOREVER = """
import sys, time
sys.path.insert(0, {here!r})
from _sessions_fakes import samples
from server.sessions.recorder import Recorder
rec = Recorder.start({root!r}, kind="demo", source="browser", operator="crash test")
ticks = samples(150, frames=True)
t0 = time.monotonic()
for k, s in enumerate(ticks):
    rec.on_tick(s)
    print(k + 1, flush=True)
    time.sleep(max(0.0, t0 + (k + 1) * 0.05 - time.monotonic()))
"""


@pytest.mark.slow
def test_sigkill_loses_at_most_about_a_second_and_is_listed_after(tmp_path: Path) -> None:
    script = _RECORD_FOREVER.format(here=str(HERE), root=str(tmp_path))
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    assert proc.stdout is not None
    handed = 0
    deadline = time.monotonic() + 60
    while handed < 70 and time.monotonic() < deadline:
        handed = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert handed >= 70
    assert len(list((tmp_path / "sessions").glob(f"*{PART_SUFFIX}"))) == 1

    lib = SessionLibrary(tmp_path)
    salvaged = lib.salvage().recovered  # what a writer does once as it starts
    assert len(salvaged) == 1
    listing = lib.list()
    assert [e.id for e in listing.sessions] == [salvaged[0].id]
    info = listing.sessions[0].info
    assert info.recovered and info.source == "browser" and info.operator == "crash test"
    lost = handed - info.ticks
    print(f"handed {handed} ticks, recovered {info.ticks}, lost {lost}")
    assert 0 <= lost <= 25, f"lost {lost} ticks (> ~1 s at 20 Hz)"
    a = load_session(listing.sessions[0].path, frames=True)
    assert a.ticks == info.ticks and a.ultrasound is not None
    assert not list((tmp_path / "sessions").glob(f"*{PART_SUFFIX}"))


_DISK_FULL = """
import resource, signal, sys
sys.path.insert(0, {here!r})
from _sessions_fakes import samples
from server.errors import RecorderError
from server.sessions.recorder import Recorder
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (400_000, 400_000))
rec = Recorder.start({root!r}, kind="demo", source="browser", flush_interval_s=0.05,
                     drop_when_busy=False)
err = None
import time
for s in samples(400, frames=True):
    try:
        rec.on_tick(s)
    except RecorderError as exc:
        err = exc
        break
    time.sleep(0.002)
try:
    rec.finish()
except RecorderError as exc:
    err = err or exc
print("error:", err)
print("still running")
"""


def test_disk_full_is_a_clear_error_and_the_caller_keeps_running(tmp_path: Path) -> None:
    script = _DISK_FULL.format(here=str(HERE), root=str(tmp_path))
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "still running" in out.stdout
    assert "disk may be full" in out.stdout and "recovered the next time" in out.stdout
    # what was flushed before the disk filled up is salvaged
    salvaged = SessionLibrary(tmp_path).salvage().recovered
    assert len(salvaged) == 1 and salvaged[0].info.recovered
    assert salvaged[0].info.ticks > 0


def test_an_unwritable_data_folder_is_a_clear_error(tmp_path: Path) -> None:
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    with pytest.raises(RecorderError, match="cannot create the sessions folder"):
        Recorder.start(not_a_dir, kind="demo", source="browser")
    with pytest.raises(ValueError, match="lecture"):
        Recorder.start(tmp_path, kind="lecture", source="browser")


def test_a_live_recording_is_not_salvaged_by_another_opener(tmp_path: Path) -> None:
    rec = Recorder.start(tmp_path, kind="demo", source="browser", drop_when_busy=False)
    for s in samples(5, frames=False):
        rec.on_tick(s)
    assert SessionLibrary(tmp_path).salvage().recovered == () and rec.path.exists()
    done = rec.finish()
    assert done.path.exists() and not rec.path.exists()
    assert [e.id for e in SessionLibrary(tmp_path).list().sessions] == [done.info.id]
    with pytest.raises(RecorderError, match="already finished"):
        rec.on_tick(samples(1)[0])


def test_abort_deletes_the_take_and_dropped_ticks_are_counted(tmp_path: Path) -> None:
    rec = Recorder.start(tmp_path, kind="demo", source="browser")
    rec.abort()
    assert not list((tmp_path / "sessions").iterdir())
    ticks = samples(10, frames=False)
    del ticks[3:6]  # a 3-tick gap in rig time
    done = record(tmp_path, ticks)
    assert done.info.ticks == 7 and done.info.dropped_ticks == 3
    with pytest.raises(RecorderError, match="exists already"):
        Recorder.start(tmp_path, kind="demo", source="browser", session_id=done.info.id)
    other = Recorder.start(tmp_path, kind="demo", source="browser")
    with pytest.raises(RecorderError, match="unknown streams"):
        other.update(colour="red")
    other.abort()


def test_an_unrecoverable_part_goes_to_the_trash_and_is_reported(tmp_path: Path) -> None:
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    (sessions / f"junk{PART_SUFFIX}").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 5)
    lib = SessionLibrary(tmp_path)
    assert lib.salvage().recovered == ()
    [problem] = lib.list().problems
    assert "nothing recoverable" in problem.reason and "trash" in problem.reason
    assert (tmp_path / "trash" / f"junk{PART_SUFFIX}").exists()


def test_a_malformed_frame_does_not_stop_the_recording(tmp_path: Path) -> None:
    rec = Recorder.start(tmp_path, kind="demo", source="browser", drop_when_busy=False)
    ticks = samples(6, frames=False)
    for k, s in enumerate(ticks):
        rec.on_tick(s, liver_mask=np.zeros(7, bool) if k == 2 else None)
    done = rec.finish()
    assert rec.encode_errors == 1 and rec.error is None
    assert load_session(done.path).ticks == 6
    other = Recorder.start(tmp_path, kind="demo", source="browser")
    with pytest.raises(RecorderError, match="unknown fields"):
        other.on_tick(ticks[0], colour=1)
    other.abort()


def _tree(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_reading_the_library_leaves_every_file_where_it_was(tmp_path: Path) -> None:
    done = record(tmp_path, samples(6, frames=False))
    sessions = tmp_path / "sessions"
    # a recording cut short: the first half of a finished file, renamed as the recorder names it
    data = done.path.read_bytes()
    part = sessions / f"cut{PART_SUFFIX}"
    part.write_bytes(data[: len(data) // 2])
    (sessions / f"junk{PART_SUFFIX}").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 5)
    (sessions / "cut-short-rewrite.mcap.tmp").write_bytes(b"half a rewrite")
    before = _tree(tmp_path)

    lib = SessionLibrary(tmp_path)
    listing = lib.list()
    assert [e.id for e in listing.sessions] == [done.info.id]
    assert listing.unfinished == (sessions / f"cut{PART_SUFFIX}", sessions / f"junk{PART_SUFFIX}")
    lib.list(trash=True)
    load_session(done.path)
    SessionLibrary(tmp_path).list()
    assert _tree(tmp_path) == before  # nothing moved, created, deleted or rewritten
    assert not (tmp_path / "trash").exists()

    result = lib.salvage()
    [recovered] = result.recovered
    assert recovered.path == sessions / "cut.mcap" and recovered.info.recovered
    assert recovered.info.ticks > 0 and load_session(recovered.path).ticks == recovered.info.ticks
    [problem] = result.problems
    assert "nothing recoverable" in problem.reason
    assert any("recovered interrupted recording" in line for line in result.lines())
    assert (tmp_path / "trash" / f"junk{PART_SUFFIX}").exists()
    assert not list(sessions.glob("*.part")) and not list(sessions.glob("*.tmp"))
    after = lib.list()
    assert sorted(e.path.name for e in after.sessions) == sorted([done.path.name, "cut.mcap"])
    assert after.unfinished == () and lib.salvage().recovered == ()
