"""Reading session files: quick metadata, whole sessions as arrays, full checks.

Nothing here raises anything but `InvalidSession` for a bad file, and every message names the
file and the reason, so a listing or a training run can report it and go on.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Message

from server.errors import InvalidSession
from server.sessions import codecs, record, schema
from server.sessions.record import SessionInfo
from server.sessions.schema import PART_SUFFIX, Topic

_TICK_TOPICS = frozenset(set(Topic) - set(schema.STATIC_TOPICS))


@dataclass(frozen=True)
class Problem:
    """A file that was skipped, and why."""

    path: Path
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass(frozen=True)
class SessionArrays:
    """A session loaded as arrays, one row per recorded tick (T ticks).

    NaN marks a value that was not recorded at a tick (e.g. no pose command).
    """

    path: Path
    info: SessionInfo
    t_s: np.ndarray  # (T,) rig time
    T_base_probe: np.ndarray  # (T, 4, 4)
    T_base_flange: np.ndarray  # (T, 4, 4)
    wrench_raw: np.ndarray  # (T, 6)
    wrench_filtered: np.ndarray  # (T, 6)
    joint_positions: np.ndarray  # (T, 6)
    joint_velocities: np.ndarray  # (T, 6)
    in_contact: np.ndarray  # (T,) bool
    coupled_fraction: np.ndarray  # (T,)
    image_state: np.ndarray  # (T, 6) as recorded (info.mask_source says from what)
    pose_command: np.ndarray  # (T, 4, 4)
    scan_phase: np.ndarray  # (T,)
    landmarks_base: dict[str, np.ndarray] | None  # navel / left_nipple / right_nipple (3,)
    T_base_W: np.ndarray | None  # (4, 4) frame W as recorded
    T_base_camera: np.ndarray | None  # (4, 4) as estimated at record time
    ultrasound: np.ndarray | None = None  # (T, H, W) uint8 with frames=True
    liver_mask: np.ndarray | None = None  # (T, H, W) bool with frames=True

    @property
    def ticks(self) -> int:
        return int(self.t_s.shape[0])


def open_reader(path: Path, f: Any) -> SeekingReader:
    try:
        reader = SeekingReader(f, validate_crcs=True)
    except McapError:
        raise InvalidSession(f"{path}: not an MCAP file (bad magic bytes)") from None
    except Exception as exc:
        raise InvalidSession(f"{path}: not an MCAP file ({exc})") from None
    try:
        if reader.get_summary() is None:
            raise InvalidSession(f"{path}: MCAP without a summary section; re-save it")
    except InvalidSession:
        raise
    except Exception as exc:
        raise InvalidSession(
            f"{path}: truncated or unfinished MCAP file ({type(exc).__name__}); an interrupted "
            "recording is named .mcap.part and recovered when the studio or a recording command "
            "next starts"
        ) from None
    return reader


def info_from_reader(path: Path, reader: SeekingReader) -> SessionInfo:
    found: dict[str, dict[str, str]] = {}
    try:
        for md in reader.iter_metadata():
            found[md.name] = dict(md.metadata)
        library = reader.get_header().library
    except Exception as exc:
        raise InvalidSession(f"{path}: unreadable metadata ({exc})") from None
    if schema.METADATA_SESSION not in found:
        raise InvalidSession(
            f"{path}: not a LiverScan session (no {schema.METADATA_SESSION!r} metadata record; "
            f"written by {library or 'an unknown program'!r})"
        )
    try:
        return SessionInfo.from_metadata(found[schema.METADATA_SESSION])
    except InvalidSession as exc:
        raise InvalidSession(f"{path}: {exc}") from None


def read_info(path: str | Path, *, use_sidecar: bool = True) -> SessionInfo:
    """Metadata and quality figures of a session without reading its frames.

    Uses the sidecar when it matches the file, else the MCAP summary and metadata records (and
    then rewrites the sidecar).

    Raises:
        InvalidSession: the file is not a readable, non-empty LiverScan session.
    """
    p = Path(path)
    info = record.read_sidecar(p) if use_sidecar else None
    if info is None:
        try:
            with open(p, "rb") as f:
                reader = open_reader(p, f)
                info = info_from_reader(p, reader)
                summary = reader.get_summary()
                assert summary is not None
                counts = summary.statistics.channel_message_counts if summary.statistics else {}
                have = {c.topic for cid, c in summary.channels.items() if counts.get(cid, 0) > 0}
        except OSError as exc:
            raise InvalidSession(f"{p}: cannot read ({exc.strerror})") from None
        missing = [str(t) for t in schema.REQUIRED_TOPICS if str(t) not in have]
        if missing and info.ticks > 0:
            raise InvalidSession(
                f"{p}: no {', '.join(missing)} messages; was it recorded with an older version?"
            )
        with contextlib.suppress(OSError):
            record.write_sidecar(p, info)
    if info.ticks <= 0:
        raise InvalidSession(f"{p}: zero-length session (no ticks recorded)")
    return info


def decode_message(message: Message) -> dict[str, Any]:
    return json.loads(message.data)


def load_session(path: str | Path, *, frames: bool = False) -> SessionArrays:
    """Read a whole session as arrays (`frames=True` also decodes ultrasound and masks).

    Raises:
        InvalidSession: not MCAP, truncated, not a LiverScan session, missing topics, NaN poses,
            zero ticks; the message names the file.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            reader = open_reader(p, f)
            info = info_from_reader(p, reader)
            by_topic: dict[str, list[Message]] = {}
            for _, channel, message in reader.iter_messages(log_time_order=True):
                by_topic.setdefault(channel.topic, []).append(message)
    except OSError as exc:
        raise InvalidSession(f"{p}: cannot read ({exc.strerror})") from None
    except InvalidSession:
        raise
    except Exception as exc:
        raise InvalidSession(f"{p}: corrupt MCAP data ({type(exc).__name__}: {exc})") from None
    for topic in schema.REQUIRED_TOPICS:
        if not by_topic.get(topic):
            if topic == Topic.TICK and not any(by_topic.get(t) for t in _TICK_TOPICS):
                raise InvalidSession(f"{p}: zero-length session (no ticks recorded)")
            raise InvalidSession(
                f"{p}: no {topic} messages; was it recorded with an older version?"
            )
    ticks = by_topic[Topic.TICK]
    index = {m.log_time: k for k, m in enumerate(ticks)}
    T = len(ticks)

    def rows(topic: Topic, width: int, get: Callable[[dict[str, Any]], Any]) -> np.ndarray:
        out = np.full((T, width), np.nan)
        for m in by_topic.get(topic, ()):
            k = index.get(m.log_time)
            if k is not None:
                out[k] = get(decode_message(m))
        return out

    def poses(topic: Topic) -> np.ndarray:
        out = np.full((T, 4, 4), np.nan)
        at = [(index.get(m.log_time), m) for m in by_topic.get(topic, ())]
        kept = [(k, m) for k, m in at if k is not None]
        if kept:  # one batch conversion of every quaternion of the topic
            rows_k = np.array([k for k, _ in kept], dtype=int)
            out[rows_k] = codecs.matrices_from_poses([decode_message(m)["pose"] for _, m in kept])
        return out

    T_base_probe, T_base_flange = poses(Topic.PROBE_POSE), poses(Topic.FLANGE_POSE)
    for name, arr in (("/probe/pose", T_base_probe), ("/probe/flange_pose", T_base_flange)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=(1, 2)))
        if bad.size:
            raise InvalidSession(f"{p}: NaN or missing {name} at tick {int(bad[0])} of {T}")

    def wrench(d: dict[str, Any]) -> np.ndarray:
        return codecs.floats([d["force"][k] for k in "xyz"] + [d["torque"][k] for k in "xyz"])

    contact = rows(
        Topic.CONTACT, 2, lambda d: codecs.floats([d["in_contact"], d["coupled_fraction"]])
    )
    static = _static(by_topic)
    arrays = SessionArrays(
        path=p,
        info=info,
        t_s=rows(Topic.TICK, 1, lambda d: codecs.floats([d["t_s"]]))[:, 0],
        T_base_probe=T_base_probe,
        T_base_flange=T_base_flange,
        wrench_raw=rows(Topic.WRENCH_RAW, 6, wrench),
        wrench_filtered=rows(Topic.WRENCH_FILTERED, 6, wrench),
        joint_positions=rows(Topic.JOINTS, 6, lambda d: codecs.floats(d["position"])),
        joint_velocities=rows(Topic.JOINTS, 6, lambda d: codecs.floats(d["velocity"])),
        in_contact=np.nan_to_num(contact[:, 0]) > 0.5,
        coupled_fraction=contact[:, 1],
        image_state=rows(Topic.IMAGE_STATE, 6, lambda d: codecs.floats(d["xi"])),
        pose_command=poses(Topic.POSE_COMMAND),
        scan_phase=rows(Topic.SCAN_STATE, 1, lambda d: codecs.floats([d["phase"]]))[:, 0],
        **static,
    )
    if frames:
        arrays = _with_frames(arrays, by_topic, index)
    return arrays


def _static(by_topic: dict[str, list[Message]]) -> dict[str, Any]:
    landmarks = None
    if by_topic.get(Topic.LANDMARKS):
        d = decode_message(by_topic[Topic.LANDMARKS][-1])
        landmarks = {k: codecs.floats(d[k]) for k in ("navel", "left_nipple", "right_nipple")}
    frames: dict[str, np.ndarray] = {}
    for m in by_topic.get(Topic.TF_STATIC, ()):
        d = decode_message(m)
        frames[d["child_frame_id"]] = codecs.matrix_from_pose(
            {"position": d["translation"], "orientation": d["rotation"]}
        )
    return {
        "landmarks_base": landmarks,
        "T_base_W": frames.get(schema.Frame.W),
        "T_base_camera": frames.get(schema.Frame.CAMERA),
    }


def _with_frames(
    a: SessionArrays, by_topic: dict[str, list[Message]], index: dict[int, int]
) -> SessionArrays:
    out: dict[str, Any] = {}
    for topic, name in ((Topic.ULTRASOUND, "ultrasound"), (Topic.MASK, "liver_mask")):
        msgs = by_topic.get(topic, [])
        if not msgs:
            continue
        first = codecs.decode_image(decode_message(msgs[0]))
        stack = np.zeros((a.ticks, *first.shape), dtype=first.dtype)
        for m in msgs:
            k = index.get(m.log_time)
            if k is not None:
                stack[k] = codecs.decode_image(decode_message(m))
        out[name] = stack > 127 if name == "liver_mask" else stack
    return replace(a, **out)


def check_session(path: str | Path) -> SessionInfo:
    """Full check: CRCs of every chunk, metadata, required topics, finite poses, ticks > 0.

    Raises:
        InvalidSession: with a one-line reason naming the file.
    """
    p = Path(path)
    if p.name.endswith(PART_SUFFIX):
        raise InvalidSession(
            f"{p}: an unfinished recording; it is recovered when the studio or a recording "
            "command next starts"
        )
    return load_session(p).info


def iter_sessions(paths: Iterable[str | Path]) -> Iterator[SessionArrays | Problem]:
    """Load sessions one by one, yielding a `Problem` (never raising) for each bad file."""
    for path in paths:
        try:
            yield load_session(path)
        except InvalidSession as exc:
            yield Problem(Path(path), str(exc).removeprefix(f"{path}: "))
