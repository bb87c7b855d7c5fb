"""The library: bad-input corpus, fast listing, soft delete / restore, trim, label, the CLI."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from _sessions_fakes import record, samples
from mcap.reader import SeekingReader
from mcap.writer import Writer

from server.cli import main
from server.errors import InvalidArgument, InvalidSession, ServerError, SessionNotFound
from server.sessions import library as sessions_module
from server.sessions import schema
from server.sessions.library import (
    SessionLibrary,
    check_session,
    iter_sessions,
    load_session,
    read_info,
)
from server.sessions.record import sidecar_path, write_sidecar
from server.sessions.recorder import Recorder


def _without_topic(src: Path, dst: Path, topic: str) -> None:
    """Copy a session leaving out one topic's messages (an "older version" file)."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(out)
        w.start()
        sids = {
            s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()
        }
        cids = {
            c.id: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id])
            for c in summary.channels.values()
            if c.topic != topic
        }
        for _, ch, m in reader.iter_messages():
            if ch.id in cids:
                w.add_message(cids[ch.id], m.log_time, m.data, m.publish_time)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        w.finish()


@pytest.fixture()
def corpus(tmp_path: Path) -> dict[str, Path]:
    """Two good sessions and one of every kind of bad input the issue names."""
    good = [record(tmp_path, samples(20, seed=s, frames=False)).path for s in (1, 2)]
    folder = tmp_path / "sessions"
    data = good[0].read_bytes()
    bad = {
        "truncated": folder / "truncated.mcap",
        "not_mcap": folder / "notes.mcap",
        "foreign": folder / "foreign.mcap",
        "missing": folder / "missing.mcap",
        "zero": Path(),
        "nan": Path(),
    }
    bad["truncated"].write_bytes(data[: len(data) // 2])
    bad["not_mcap"].write_text("these are my notes, not an MCAP file\n")
    with open(bad["foreign"], "wb") as f:
        w = Writer(f)
        w.start(library="some-other-recorder 2.0")
        cid = w.register_channel("/chatter", "json", w.register_schema("Chat", "jsonschema", b"{}"))
        w.add_message(cid, 1, b'{"text": "hi"}', 1)
        w.finish()
    _without_topic(good[1], bad["missing"], str(schema.Topic.PROBE_POSE))
    bad["zero"] = Recorder.start(tmp_path, kind="demo", source="browser").finish().path
    nan_ticks = samples(10, frames=False)
    T = nan_ticks[4].T_base_flange.copy()
    T[1, 1] = np.nan
    nan_ticks[4] = type(nan_ticks[4])(**{**nan_ticks[4].__dict__, "T_base_flange": T})
    bad["nan"] = record(tmp_path, nan_ticks).path
    return {"good0": good[0], "good1": good[1], **bad}


REASONS = {
    "truncated": "truncated or unfinished",
    "not_mcap": "not an MCAP file",
    "foreign": "not a LiverScan session .*some-other-recorder",
    "missing": "no /probe/pose messages; was it recorded with an older version",
    "zero": "zero-length session",
    "nan": "NaN or missing /probe/flange_pose at tick 4",
}


def test_bad_input_is_reported_with_file_and_reason_and_the_rest_still_loads(
    corpus: dict[str, Path],
) -> None:
    listing = SessionLibrary(corpus["good0"].parents[1]).list()
    listed = {e.path for e in listing.sessions}
    assert {corpus["good0"], corpus["good1"]} <= listed
    problems = {p.path: p.reason for p in listing.problems}
    for name in ("truncated", "not_mcap", "foreign", "zero"):
        assert corpus[name] in problems, name
        assert re.search(REASONS[name], problems[corpus[name]]), problems[corpus[name]]
    # a training run: every bad file skipped with its reason, the good ones loaded
    results = list(iter_sessions(sorted(corpus.values())))
    loaded = [r for r in results if not isinstance(r, sessions_module.Problem)]
    assert sorted(a.path for a in loaded) == sorted([corpus["good0"], corpus["good1"]])
    assert len(results) - len(loaded) == len(REASONS)
    for name, reason in REASONS.items():
        with pytest.raises(InvalidSession, match=reason) as info:
            check_session(corpus[name])
        assert str(corpus[name]) in str(info.value)


def test_demos_check_exits_nonzero_with_one_line_per_bad_file(
    corpus: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    files = [str(corpus[n]) for n in ("good0", "truncated", "nan", "not_mcap")]
    assert main(["demos", "check", *files]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[0].startswith("ok ")
    assert all(line.startswith("BAD ") for line in lines[1:])
    assert main(["demos", "check", str(corpus["good1"])]) == 0


def test_listing_200_sessions_reads_no_frames(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = record(tmp_path, samples(5, frames=False)).path
    for k in range(199):  # copies with their own ids: recording 200 takes longer than listing
        sid = f"copy-{k:03d}"
        dst = first.with_name(f"{sid}.mcap")
        shutil.copy(first, dst)
        info = read_info(first).with_(id=sid)
        write_sidecar(dst, info)
    sidecar_path(first).unlink()  # one without a sidecar: read from the MCAP summary

    def no_frames(*_: object, **__: object) -> None:
        raise AssertionError("listing must not read messages")

    monkeypatch.setattr(SeekingReader, "iter_messages", no_frames)  # no message is read
    t0 = time.perf_counter()
    listing = SessionLibrary(tmp_path).list()
    elapsed = time.perf_counter() - t0
    assert len(listing.sessions) == 200 and not listing.problems
    assert sidecar_path(first).exists()  # rewritten from the summary
    print(f"listed 200 sessions in {elapsed * 1e3:.0f} ms")


def test_delete_restore_round_trip(tmp_path: Path) -> None:
    done = record(tmp_path, samples(8, frames=False))
    lib = SessionLibrary(tmp_path)
    trashed = lib.delete(done.info.id)
    assert trashed.parent.name == "trash" and sidecar_path(trashed).exists()
    assert lib.list().sessions == ()
    assert [e.id for e in lib.list(trash=True).sessions] == [done.info.id]
    assert lib.restore(done.info.id) == done.path
    assert [e.id for e in lib.list().sessions] == [done.info.id]
    with pytest.raises(SessionNotFound, match="no session 'nope'"):
        lib.delete("nope")
    with pytest.raises(SessionNotFound, match="in the trash"):
        lib.restore(done.info.id)
    lib.delete(done.info.id)
    record(tmp_path, samples(3, frames=False), session_id=done.info.id)
    with pytest.raises(ServerError, match="already exists"):
        lib.restore(done.info.id)


def test_trim_cuts_the_idle_start_and_end(tmp_path: Path) -> None:
    done = record(tmp_path, samples(40, idle_start=30, idle_end=20, frames=False))
    lib = SessionLibrary(tmp_path)
    entry = lib.trim(done.info.id)
    assert entry.info.trimmed and entry.info.ticks < done.info.ticks
    assert entry.info.duration_s == pytest.approx(40 * 0.05 + 2 * 0.25, abs=0.16)
    a = load_session(entry.path)
    speed = np.linalg.norm(np.diff(a.T_base_probe[:, :3, 3], axis=0), axis=1)
    assert speed[len(speed) // 2] > 0 and a.landmarks_base is not None and a.T_base_W is not None
    assert len(lib.list(trash=True).sessions) == 1  # the untrimmed original
    explicit = lib.trim(done.info.id, start_s=0.5, end_s=1.0)
    assert explicit.info.ticks == 11
    with pytest.raises(InvalidArgument, match="leaves no ticks"):
        lib.trim(done.info.id, start_s=100.0)


def test_label_rewrites_metadata_and_sidecar(tmp_path: Path) -> None:
    done = record(tmp_path, samples(6, frames=False))
    lib = SessionLibrary(tmp_path)
    entry = lib.label(done.info.id, "bad", notes="probe slipped")
    for info in (read_info(entry.path), read_info(entry.path, use_sidecar=False)):
        assert (info.outcome, info.notes, info.ticks) == ("bad", "probe slipped", 6)
    with pytest.raises(InvalidArgument, match="unknown outcome 'great'"):
        lib.label(done.info.id, "great")


def test_cli_list_label_trim_delete_restore(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    done = record(tmp_path, samples(30, idle_start=10, frames=False))
    sid, data = done.info.id, ["--data", str(tmp_path)]
    assert main(["demos", "list", "--json", *data]) == 0
    [row] = json.loads(capsys.readouterr().out)
    keys = [
        "id",
        "path",
        "kind",
        "source",
        "outcome",
        "duration_s",
        "ticks",
        "dropped_ticks",
        "recovered",
    ]
    assert list(row)[: len(keys)] == keys
    assert (row["id"], row["kind"], row["source"], row["ticks"]) == (sid, "demo", "scripted", 40)
    assert main(["demos", "label", sid, "bad", "--notes", "n", "--json", *data]) == 0
    assert json.loads(capsys.readouterr().out)["outcome"] == "bad"
    assert main(["demos", "trim", sid, "--json", *data]) == 0
    assert json.loads(capsys.readouterr().out)["ticks"] < 40
    assert main(["demos", "delete", sid, *data]) == 0
    assert main(["demos", "list", "--json", *data]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1]) == []
    assert main(["demos", "restore", sid, *data]) == 0
    assert main(["demos", "delete", "no-such-id", *data]) == 2
    assert "no session 'no-such-id'" in capsys.readouterr().err
    assert main(["demos", "list", *data]) == 0
    assert "1 sessions" in capsys.readouterr().out


def test_cli_list_reads_only_and_generate_salvages_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from server.pipelines import demos
    from server.sessions import PART_SUFFIX

    done = record(tmp_path, samples(8, frames=False))
    data = done.path.read_bytes()
    part = done.path.with_name(f"cut{PART_SUFFIX}")
    part.write_bytes(data[: len(data) // 2])
    assert main(["demos", "list", "--json", "--data", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert [r["id"] for r in json.loads(out.out)] == [done.info.id]
    assert f"unfinished {part}" in out.err and part.exists()

    def fake(data_root: Path, *, seed: int, **_: object) -> object:
        assert not part.exists()  # salvaged before the first demo records
        return record(Path(data_root), samples(5, seed=seed % 1000, frames=False), seed=seed)

    monkeypatch.setattr(demos, "record_scripted_demo", fake)
    argv = ["demos", "generate", "--count", "1", "--no-camera", "--data", str(tmp_path)]
    assert main(argv) == 0
    assert "recovered interrupted recording" in capsys.readouterr().err
    names = [e.path.name for e in SessionLibrary(tmp_path).list().sessions]
    assert "cut.mcap" in names and len(names) == 3
