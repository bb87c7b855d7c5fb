"""The session file: round trip, the mcap library's own checks, Foxglove's schemas."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _sessions_fakes import ellipse_mask, record, samples
from mcap.reader import NonSeekingReader, SeekingReader

from learner.image_state import image_state
from server.errors import InvalidSession
from server.sessions import codecs, schema
from server.sessions.library import load_session, read_info
from server.sessions.record import SessionInfo, SessionKind, SessionSource

# Required fields of Foxglove's well-known schemas (foxglove-sdk schemas/jsonschema/*.json).
FOXGLOVE_REQUIRED = {
    "foxglove.CompressedImage": ["timestamp", "frame_id", "data", "format"],
    "foxglove.PoseInFrame": ["timestamp", "frame_id", "pose"],
    "foxglove.FrameTransform": [
        "timestamp",
        "parent_frame_id",
        "child_frame_id",
        "translation",
        "rotation",
    ],
    "foxglove.CameraCalibration": [
        "timestamp",
        "frame_id",
        "width",
        "height",
        "distortion_model",
        "D",
        "K",
        "R",
        "P",
    ],
}

_TYPES: dict[str, Any] = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
    "integer": int,
    "number": (int, float),
    "null": type(None),
}


def _validate(value: Any, schema: dict[str, Any], where: str) -> None:
    """A small JSON-schema check: types, required keys, properties, items, min/max."""
    types = schema.get("type")
    if types is not None:
        names = types if isinstance(types, list) else [types]
        ok = any(
            isinstance(value, _TYPES[t]) and not (t in ("integer", "number") and value is True)
            for t in names
        )
        assert ok, f"{where}: {value!r} is not {names}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: missing required {key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                _validate(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        assert len(value) >= schema.get("minItems", 0), where
        assert len(value) <= schema.get("maxItems", 10**9), where
        for i, item in enumerate(value):
            _validate(item, schema["items"], f"{where}[{i}]")
    if isinstance(value, int | float) and not isinstance(value, bool):
        assert value >= schema.get("minimum", -np.inf), where
        assert value <= schema.get("maximum", np.inf), where


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Any]]:
    root = tmp_path_factory.mktemp("data")
    ticks = samples(30, seed=1)
    done = record(root, ticks, operator="dr. test", notes="round trip", model_ids=("m1",))
    return done.path, ticks


def test_round_trip_gives_the_same_arrays_and_metadata(session: tuple[Path, list[Any]]) -> None:
    path, ticks = session
    a = load_session(path, frames=True)
    assert a.ticks == len(ticks)
    np.testing.assert_allclose(a.t_s, [s.t_s for s in ticks])
    np.testing.assert_allclose(a.T_base_probe, [s.T_base_probe for s in ticks], atol=1e-9)
    np.testing.assert_allclose(a.T_base_flange, [s.T_base_flange for s in ticks], atol=1e-9)
    np.testing.assert_allclose(a.pose_command, [s.pose_command for s in ticks], atol=1e-9)
    np.testing.assert_array_equal(a.wrench_raw, [s.wrench_raw for s in ticks])
    np.testing.assert_array_equal(a.wrench_filtered, [s.wrench_filtered for s in ticks])
    np.testing.assert_array_equal(a.joint_positions, [s.joint_positions for s in ticks])
    np.testing.assert_array_equal(a.joint_velocities, [s.joint_velocities for s in ticks])
    assert a.in_contact.all()
    assert a.liver_mask is not None and a.ultrasound is not None
    np.testing.assert_array_equal(a.liver_mask, [s.liver_mask for s in ticks])  # PNG: lossless
    err = np.abs(a.ultrasound.astype(int) - np.array([s.ultrasound for s in ticks], dtype=int))
    assert err.mean() < 6.0  # JPEG quality 90
    np.testing.assert_allclose(a.image_state, [image_state(s.liver_mask) for s in ticks])
    assert a.landmarks_base is not None and a.T_base_W is not None
    info = a.info
    assert (info.kind, info.source, info.outcome) == ("demo", "scripted", "good")
    assert (info.operator, info.notes, info.model_ids) == ("dr. test", "round trip", ("m1",))
    assert info.ticks == 30 and info.dropped_ticks == 0 and not info.recovered
    assert info.duration_s == pytest.approx(1.5)
    assert info.effective_hz == pytest.approx(20.0)
    assert info.force_n_mean == pytest.approx(np.linalg.norm([0.1, -0.1, 14.0]), abs=1e-4)
    assert info.schema_version == schema.SCHEMA_VERSION
    # the sidecar and the MCAP metadata record say the same
    assert read_info(path, use_sidecar=False) == read_info(path)


def test_the_mcap_library_validates_the_file(session: tuple[Path, list[Any]]) -> None:
    path, _ = session
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n = sum(1 for _ in reader.iter_messages())  # chunk CRCs checked
        assert n == summary.statistics.message_count > 0
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count >= 1
        names = [m.name for m in reader.iter_metadata()]
        assert schema.METADATA_START in names and schema.METADATA_SESSION in names
        assert reader.get_header().library.startswith("liverscan-studio/")
    with open(path, "rb") as f:  # a linear read over the whole file, footer and magic included
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == n


def test_schemas_are_foxglove_ones_and_every_message_conforms(
    session: tuple[Path, list[Any]],
) -> None:
    path, _ = session
    seen: set[str] = set()
    with open(path, "rb") as f:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            rec = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and rec.encoding == "jsonschema"
            assert schema.TOPIC_SCHEMAS[schema.Topic(ch.topic)] == rec.name
        for schema_rec, channel, message in reader.iter_messages():
            assert schema_rec is not None
            doc = json.loads(schema_rec.data)
            msg = json.loads(message.data)
            _validate(msg, doc, channel.topic)
            seen.add(schema_rec.name)
            if schema_rec.name in FOXGLOVE_REQUIRED:
                assert doc["title"] == schema_rec.name
                assert doc["required"] == FOXGLOVE_REQUIRED[schema_rec.name]
            if schema_rec.name == "foxglove.CompressedImage":
                assert msg["format"] in ("jpeg", "png")
                assert base64.b64decode(msg["data"], validate=True)
            stamp = msg["timestamp"]
            assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == message.log_time
    assert {"foxglove.CompressedImage", "foxglove.PoseInFrame", "foxglove.FrameTransform"} <= seen


def test_topic_list_of_a_demo(session: tuple[Path, list[Any]]) -> None:
    path, _ = session
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    by_topic = {c.topic: counts.get(cid, 0) for cid, c in summary.channels.items()}
    for topic in (
        schema.Topic.TICK,
        schema.Topic.PROBE_POSE,
        schema.Topic.ULTRASOUND,
        schema.Topic.MASK,
    ):
        assert by_topic[topic] == 30
    assert by_topic[schema.Topic.LANDMARKS] == 1
    assert by_topic[schema.Topic.TF_STATIC] >= 2  # base->W at start and again a second later


def test_quaternion_conversion_matches_the_matrix_at_every_branch() -> None:
    rng = np.random.default_rng(3)
    Rs = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        Rs.append(q * np.sign(np.linalg.det(q)))
    for R in Rs:
        T = np.eye(4)
        T[:3, :3] = R
        msg = json.loads(codecs.encode_pose_in_frame(0, "base", T))
        assert msg["pose"]["orientation"]["w"] >= 0  # canonical: one of q, -q
        np.testing.assert_allclose(codecs.matrix_from_pose(msg["pose"]), T, atol=1e-12)
    # a pose with NaN is written as nulls and reads back as NaN
    T = np.eye(4)
    T[0, 0] = np.nan
    msg = json.loads(codecs.encode_pose_in_frame(0, "base", T))
    assert set(msg["pose"]["orientation"].values()) == {None}
    assert np.isnan(codecs.matrix_from_pose(msg["pose"])[:3, :3]).all()


def test_metadata_round_trip_and_bad_metadata() -> None:
    info = SessionInfo(
        id="x",
        kind=SessionKind.SCAN,
        source=SessionSource.AUTONOMOUS,
        phantom={"x_m": 0.1},
        model_ids=("a", "b"),
        seed=7,
    )
    assert SessionInfo.from_metadata(info.to_metadata()) == info
    assert SessionInfo.from_json(info.to_json()) == info
    with pytest.raises(InvalidSession, match="incomplete or malformed"):
        SessionInfo.from_json({"id": "x", "kind": "lecture", "source": "browser"})
    with pytest.raises(InvalidSession, match="not JSON"):
        SessionInfo.from_metadata({"id": "x", "kind": "demo", "source": "browser", "ticks": "many"})


def test_a_nan_pose_is_written_as_null_and_read_back_as_an_error(tmp_path: Path) -> None:
    ticks = samples(12, frames=False)
    bad = ticks[5]
    T = bad.T_base_probe.copy()
    T[0, 3] = np.nan
    ticks[5] = type(bad)(**{**bad.__dict__, "T_base_probe": T})
    done = record(tmp_path, ticks)
    with pytest.raises(InvalidSession, match=r"NaN or missing /probe/pose at tick 5"):
        load_session(done.path)


def test_masks_decode_exactly() -> None:
    m = ellipse_mask(3, 10)
    msg = json.loads(codecs.encode_compressed_image(0, "us", codecs.png_from_mask(m), "png"))
    np.testing.assert_array_equal(codecs.decode_image(msg) > 127, m)


def test_inline_writing_gives_the_same_file_content_as_the_writer_thread(tmp_path: Path) -> None:
    ticks = samples(25, seed=4)
    threaded = load_session(record(tmp_path / "t", ticks).path, frames=True)
    inline = load_session(record(tmp_path / "i", ticks, background=False).path, frames=True)
    for name in ("t_s", "T_base_probe", "wrench_raw", "image_state", "ultrasound", "liver_mask"):
        np.testing.assert_array_equal(getattr(inline, name), getattr(threaded, name), name)
    assert inline.info.ticks == threaded.info.ticks == 25


def _matrix_from_quat_xyzw_plain(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The scalar reader that session files were read with before the batch decoder."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_poses_read_bit_for_bit_as_with_the_plain_reader() -> None:
    """Files written earlier load exactly as before: the batch decoder equals its plain twin."""
    rng = np.random.default_rng(12)
    q = rng.normal(size=(2000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = np.round(q, 16)  # as JSON carries them: not exactly unit
    poses = [
        {"position": dict(zip("xyz", rng.normal(size=3).tolist(), strict=True)),
         "orientation": dict(zip("xyzw", row.tolist(), strict=True))}
        for row in q
    ]  # fmt: skip
    got = codecs.matrices_from_poses(poses)
    for T, row, pose in zip(got, q, poses, strict=True):
        assert np.array_equal(T[:3, :3], _matrix_from_quat_xyzw_plain(*row))
        assert list(T[:3, 3]) == [pose["position"][k] for k in "xyz"]
    assert np.array_equal(codecs.matrix_from_pose(poses[0]), got[0])
