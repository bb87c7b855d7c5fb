"""Rewriting session files: the atomic indexed write that salvage, trim and label share, and the
salvage of a recording cut short by a crash.

A crashed recording leaves ``NAME.mcap.part``: a chunked MCAP without its summary, flushed about
once a second. A non-seeking read yields every complete chunk (CRC checked) before the torn tail;
:func:`salvage_part` writes those messages as a valid, indexed ``NAME.mcap`` marked
``recovered``, with quality figures recomputed from the messages. The recorder flock-s its
``.part``, so a salvage in another process leaves a live recording alone.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from server.errors import InvalidSession
from server.sessions import codecs, record, schema
from server.sessions.reader import decode_message, info_from_reader, open_reader
from server.sessions.record import SessionEntry, SessionInfo
from server.sessions.schema import PART_SUFFIX, Topic


def write_indexed(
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
        w.start(profile=schema.PROFILE, library=schema.LIBRARY)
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
        w.add_metadata(schema.METADATA_SESSION, info.to_metadata())
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, dst)
    record.write_sidecar(dst, info)


def quality_from_messages(
    info: SessionInfo, channels: dict[int, Channel], messages: list[Message]
) -> SessionInfo:
    """Recompute ticks, duration, rate, dropped ticks and force figures from the messages."""
    by_time: dict[int, dict[str, dict[str, Any]]] = {}
    want = {Topic.TICK, Topic.CONTACT, Topic.WRENCH_FILTERED}
    for m in messages:
        topic = channels[m.channel_id].topic
        if topic in want:
            by_time.setdefault(m.log_time, {})[topic] = decode_message(m)
    q = record.QualityStats(info.rate_hz)
    dropped = 0
    for t in sorted(by_time):
        rec = by_time[t]
        if Topic.TICK not in rec:
            continue
        tick = rec[Topic.TICK]
        dropped = int(tick.get("dropped", dropped))
        w = rec.get(Topic.WRENCH_FILTERED)
        wf = None if w is None else codecs.floats([w["force"][k] for k in "xyz"])
        q.add(float(tick["t_s"]), bool(rec.get(Topic.CONTACT, {}).get("in_contact")), wf)
    return info.with_(dropped_ticks=dropped, **q.summary())


def read_all(p: Path) -> tuple[list[Schema], dict[int, Channel], list[Message], SessionInfo]:
    """Every schema, channel and message (in log-time order) of a finished session, and its record.

    Raises:
        InvalidSession: not a readable LiverScan session.
    """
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
            for rec in StreamReader(f, emit_chunks=True).records:
                inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [rec]
                for r in inner:
                    if isinstance(r, Schema):
                        schemas.append(r)
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message) and r.channel_id in channels:
                        messages.append(r)
                    elif isinstance(r, Metadata) and r.name in (
                        schema.METADATA_START,
                        schema.METADATA_SESSION,
                    ):
                        start = dict(r.metadata)
        except Exception:  # the torn tail of a crashed recording: keep what came before
            pass
    if start is None:
        raise InvalidSession(f"{p}: nothing recoverable (no session metadata before the cut)")
    info = quality_from_messages(SessionInfo.from_metadata(start), channels, messages)
    info = info.with_(recovered=True)
    dst = p.with_name(p.name.removesuffix(PART_SUFFIX) + ".mcap")
    write_indexed(dst, schemas, channels.values(), messages, info)
    p.unlink()
    return SessionEntry(dst, info)
