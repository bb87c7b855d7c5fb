"""The session library on disk: salvage, list, load, check, delete/restore, trim, label (issue 6).

Layout: ``<data>/sessions/<id>.mcap`` with a sidecar ``<id>.json`` (metadata mirror, for fast
listing), ``<data>/trash/`` for soft-deleted sessions. Opening a :class:`SessionLibrary` first
salvages every leftover ``.mcap.part`` (a recording cut short by a crash) into a valid indexed
file marked ``recovered``: a non-seeking read yields every complete chunk of the truncated file.
Bad files never raise out of a listing; they are reported with the file name and the reason.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from server.errors import InvalidArgument, InvalidSession, ServerError, SessionNotFound
from server.sessions import schema as ss
from server.sessions.reader import (
    Problem,
    SessionArrays,
    check_session,
    decode_message,
    info_from_reader,
    iter_sessions,
    load_session,
    open_reader,
    read_info,
)
from server.sessions.recorder import PART_SUFFIX, SESSIONS_DIR
from server.sessions.schema import Outcome, SessionInfo, Topic

__all__ = [
    "TRASH_DIR", "Listing", "Problem", "SessionArrays", "SessionEntry", "SessionLibrary",
    "check_session", "iter_sessions", "load_session", "read_info", "salvage_part",
]  # fmt: skip

TRASH_DIR = "trash"


@dataclass(frozen=True)
class SessionEntry:
    """One listed session."""

    path: Path
    info: SessionInfo

    @property
    def id(self) -> str:
        return self.info.id

    def to_json(self) -> dict[str, Any]:
        """The `demos list --json` object: the issue's keys first, then useful extras."""
        i = self.info
        return {
            "id": i.id,
            "path": str(self.path),
            "kind": str(i.kind),
            "source": str(i.source),
            "outcome": str(i.outcome),
            "duration_s": i.duration_s,
            "ticks": i.ticks,
            "dropped_ticks": i.dropped_ticks,
            "recovered": i.recovered,
            "effective_hz": i.effective_hz,
            "placement": i.placement,
            "operator": i.operator,
            "notes": i.notes,
            "started_at": i.started_at,
            "trimmed": i.trimmed,
            "force_n_mean": i.force_n_mean,
            "force_n_max": i.force_n_max,
            "contact_fraction": i.contact_fraction,
        }


@dataclass(frozen=True)
class Listing:
    sessions: tuple[SessionEntry, ...]
    problems: tuple[Problem, ...]
    salvaged: tuple[SessionEntry, ...] = ()


# ---- reading ----------------------------------------------------------------------------------


# ---- writing (salvage, trim, label) -----------------------------------------------------------


def _write_mcap(
    dst: Path,
    schemas: Iterable[Schema],
    channels: Iterable[Channel],
    messages: Iterable[Message],
    info: SessionInfo,
) -> None:
    """Write an indexed MCAP atomically (via ``dst.tmp``) with a chunk per second of data."""
    tmp = dst.with_name(dst.name + ".tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, chunk_size=64 * 2**20, compression=CompressionType.ZSTD)
        w.start(profile=ss.PROFILE, library=ss.LIBRARY)
        schema_ids = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in schemas}
        channel_ids = {
            c.id: w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata)
            )
            for c in channels
        }
        chunk_start: int | None = None
        for m in messages:
            if m.channel_id not in channel_ids:
                continue
            if chunk_start is None:
                chunk_start = m.log_time
            elif m.log_time - chunk_start >= 1_000_000_000:
                w.flush()
                chunk_start = m.log_time
            w.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        w.add_metadata(ss.METADATA_SESSION, info.to_metadata())
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, dst)
    ss.write_sidecar(dst, info)


def _quality(
    info: SessionInfo, channels: dict[int, Channel], messages: list[Message]
) -> SessionInfo:
    """Recompute ticks, duration, rate, dropped ticks and force figures from the messages."""
    by_time: dict[int, dict[str, dict[str, Any]]] = {}
    want = {Topic.TICK, Topic.CONTACT, Topic.WRENCH_FILTERED}
    for m in messages:
        topic = channels[m.channel_id].topic
        if topic in want:
            by_time.setdefault(m.log_time, {})[topic] = decode_message(m)
    q = ss.QualityStats(info.rate_hz)
    dropped = 0
    for t in sorted(by_time):
        rec = by_time[t]
        if Topic.TICK not in rec:
            continue
        tick = rec[Topic.TICK]
        dropped = int(tick.get("dropped", dropped))
        w = rec.get(Topic.WRENCH_FILTERED)
        wf = None if w is None else ss.floats([w["force"][k] for k in "xyz"])
        q.add(float(tick["t_s"]), bool(rec.get(Topic.CONTACT, {}).get("in_contact")), wf)
    return info.with_(dropped_ticks=dropped, **q.summary())


def _read_all(p: Path) -> tuple[list[Schema], dict[int, Channel], list[Message], SessionInfo]:
    with open(p, "rb") as f:
        reader = open_reader(p, f)
        info = info_from_reader(p, reader)
        summary = reader.get_summary()
        assert summary is not None
        messages = [m for _, _, m in reader.iter_messages(log_time_order=True)]
        return list(summary.schemas.values()), dict(summary.channels), messages, info


def salvage_part(part: str | Path) -> SessionEntry | None:
    """Turn a leftover ``NAME.mcap.part`` into a valid, indexed ``NAME.mcap`` marked recovered.

    Every complete chunk (CRC checked) is kept; the torn tail is dropped. Returns None when the
    file is still being recorded (its lock is held).

    Raises:
        InvalidSession: nothing could be recovered (no header or no session metadata).
    """
    p = Path(part)
    with open(p, "rb") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return None  # a live recording
        schemas: list[Schema] = []
        channels: dict[int, Channel] = {}
        messages: list[Message] = []
        start: dict[str, str] | None = None
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                inner = (
                    breakup_chunk(record, validate_crc=True)
                    if isinstance(record, Chunk)
                    else [record]
                )
                for r in inner:
                    if isinstance(r, Schema):
                        schemas.append(r)
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message) and r.channel_id in channels:
                        messages.append(r)
                    elif isinstance(r, Metadata) and r.name in (
                        ss.METADATA_START,
                        ss.METADATA_SESSION,
                    ):
                        start = dict(r.metadata)
        except Exception:  # the torn tail of a crashed recording: keep what came before
            pass
    if start is None:
        raise InvalidSession(f"{p}: nothing recoverable (no session metadata before the cut)")
    info = _quality(SessionInfo.from_metadata(start), channels, messages)
    info = info.with_(recovered=True)
    dst = p.with_name(p.name.removesuffix(PART_SUFFIX) + ".mcap")
    _write_mcap(dst, schemas, channels.values(), messages, info)
    p.unlink()
    return SessionEntry(dst, info)


# ---- the library ------------------------------------------------------------------------------


class SessionLibrary:
    """The sessions under one data root; opening it salvages leftover ``.part`` files.

    Args:
        data_root: the data folder (``recordings/`` by default on the command line).
        salvage: salvage leftovers now (True everywhere but in tests of salvage itself).
    """

    def __init__(self, data_root: str | Path, *, salvage: bool = True) -> None:
        self.root = Path(data_root)
        self.sessions_dir = self.root / SESSIONS_DIR
        self.trash_dir = self.root / TRASH_DIR
        self.salvaged: tuple[SessionEntry, ...] = ()
        self.salvage_problems: tuple[Problem, ...] = ()
        if salvage:
            self.salvage_leftovers()

    def salvage_leftovers(self) -> tuple[SessionEntry, ...]:
        """Salvage every ``.part`` not being recorded; unrecoverable ones go to the trash."""
        done, problems = [], []
        for tmp in self.sessions_dir.glob("*.mcap.tmp"):  # a rewrite cut short; original intact
            with contextlib.suppress(OSError):
                tmp.unlink()
        for part in sorted(self.sessions_dir.glob(f"*{PART_SUFFIX}")):
            try:
                entry = salvage_part(part)
            except (InvalidSession, OSError) as exc:
                moved = self._to_trash(part)
                problems.append(Problem(part, f"{exc}; moved to {moved}"))
                continue
            if entry is not None:
                done.append(entry)
        self.salvaged = tuple(done)
        self.salvage_problems = tuple(problems)
        return self.salvaged

    def list(self, *, trash: bool = False) -> Listing:
        """Every session with its metadata, newest id last; bad files are reported, not raised."""
        folder = self.trash_dir if trash else self.sessions_dir
        entries, problems = [], list(self.salvage_problems)
        for path in sorted(folder.glob("*.mcap")):
            try:
                entries.append(SessionEntry(path, read_info(path)))
            except InvalidSession as exc:
                problems.append(Problem(path, str(exc).removeprefix(f"{path}: ")))
        return Listing(tuple(entries), tuple(problems), self.salvaged)

    def find(self, session_id: str, *, trash: bool = False) -> Path:
        """The file of a session id (or a path to one).

        Raises:
            SessionNotFound: no such session.
        """
        candidate = Path(session_id)
        if candidate.suffix == ".mcap" and candidate.is_file():
            return candidate
        folder = self.trash_dir if trash else self.sessions_dir
        path = folder / f"{session_id}.mcap"
        if not path.is_file():
            where = "in the trash" if trash else "among the sessions"
            raise SessionNotFound(
                f"no session {session_id!r} {where} under {folder}; see `liverscan demos list`"
            )
        return path

    def load(self, session_id: str, *, frames: bool = False) -> SessionArrays:
        return load_session(self.find(session_id), frames=frames)

    def delete(self, session_id: str) -> Path:
        """Soft delete: move the session (and its sidecar) to ``trash/``; returns the new path."""
        return self._to_trash(self.find(session_id))

    def restore(self, session_id: str) -> Path:
        """Move a trashed session back.

        Raises:
            SessionNotFound: not in the trash.  ServerError: a session of that id exists.
        """
        src = self.find(session_id, trash=True)
        dst = self.sessions_dir / src.name
        if dst.exists():
            raise ServerError(f"cannot restore {session_id!r}: {dst} already exists")
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        _move_with_sidecar(src, dst)
        return dst

    def label(
        self, session_id: str, outcome: Outcome | str, *, notes: str | None = None
    ) -> SessionEntry:
        """Set the outcome (good / bad / unlabelled) and optionally the notes."""
        try:
            new_outcome = Outcome(outcome)
        except ValueError:
            raise InvalidArgument(
                f"unknown outcome {outcome!r}: use one of {', '.join(map(str, Outcome))}"
            ) from None
        path = self.find(session_id)
        schemas, channels, messages, info = _read_all(path)
        info = info.with_(outcome=new_outcome, notes=info.notes if notes is None else notes)
        _write_mcap(path, schemas, channels.values(), messages, info)
        return SessionEntry(path, info)

    def trim(
        self,
        session_id: str,
        *,
        start_s: float | None = None,
        end_s: float | None = None,
        idle_speed_m_s: float = 0.005,
        margin_s: float = 0.25,
    ) -> SessionEntry:
        """Cut the idle start and end of a session (probe slower than `idle_speed_m_s`), or cut to
        explicit ``[start_s, end_s]`` seconds from the session start. A copy of the untrimmed
        original goes to the trash.

        Raises:
            ServerError: nothing would remain.
        """
        path = self.find(session_id)
        a = load_session(path)
        t = a.t_s - a.t_s[0]
        lo, hi = (
            _active_span(a, idle_speed_m_s, margin_s)
            if (start_s, end_s) == (None, None)
            else (0.0 if start_s is None else start_s, t[-1] if end_s is None else end_s)
        )
        keep = (t >= lo - 1e-9) & (t <= hi + 1e-9)
        if not keep.any():
            raise InvalidArgument(
                f"trimming {session_id!r} to [{lo:.2f}, {hi:.2f}] s leaves no ticks (it lasts "
                f"{t[-1]:.2f} s)"
            )
        schemas, channels, messages, info = _read_all(path)
        tick_ch = {cid for cid, c in channels.items() if c.topic == Topic.TICK}
        tick_times = [m.log_time for m in messages if m.channel_id in tick_ch]
        kept = np.flatnonzero(keep)
        t_lo, t_hi = tick_times[kept[0]], tick_times[kept[-1]]
        static = {cid for cid, c in channels.items() if c.topic in ss.STATIC_TOPICS}
        out = [m for m in messages if m.channel_id in static or t_lo <= m.log_time <= t_hi]
        info = _quality(info, channels, out).with_(trimmed=True)
        self._to_trash(path, copy=True)  # the untrimmed original stays restorable
        _write_mcap(path, schemas, channels.values(), out, info)
        return SessionEntry(path, info)

    def _to_trash(self, path: Path, *, copy: bool = False) -> Path:
        self.trash_dir.mkdir(parents=True, exist_ok=True)
        dst = self.trash_dir / path.name
        n = 1
        while dst.exists():
            dst = self.trash_dir / f"{path.name.split('.')[0]}~{n}{''.join(path.suffixes)}"
            n += 1
        _move_with_sidecar(path, dst, copy=copy)
        return dst


def _move_with_sidecar(src: Path, dst: Path, *, copy: bool = False) -> None:
    op = shutil.copy2 if copy else shutil.move
    op(src, dst)
    side = ss.sidecar_path(src)
    if src.suffix == ".mcap" and side.exists():
        op(side, ss.sidecar_path(dst))


def _active_span(a: SessionArrays, idle_speed_m_s: float, margin_s: float) -> tuple[float, float]:
    t = a.t_s - a.t_s[0]
    if a.ticks < 2:
        return 0.0, float(t[-1])
    p = a.T_base_probe[:, :3, 3]
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.maximum(np.diff(t), 1e-9)
    moving = np.flatnonzero(speed > idle_speed_m_s)
    if moving.size == 0:
        return 0.0, float(t[-1])
    return float(t[moving[0]] - margin_s), float(t[moving[-1] + 1] + margin_s)
