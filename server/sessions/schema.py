"""The one schema source of the session file format (DESIGN.md §5, issue 6).

A session is one MCAP file with JSON-encoded messages and JSON schemas. Foxglove's well-known
schemas (``foxglove.CompressedImage``, ``foxglove.PoseInFrame``, ``foxglove.FrameTransform``,
``foxglove.CameraCalibration``; field names and ``required`` lists as in
github.com/foxglove/foxglove-sdk ``schemas/jsonschema``) are used wherever one exists, so
Foxglove or Lichtblick show images, poses and frames without configuration: stamps are
``{sec, nsec}``, image ``data`` is base64, ``format`` is ``jpeg`` or ``png``. Project schemas
(``liverscan.*``) cover the rest. This module owns the topic names, the schemas,
:data:`SCHEMA_VERSION`, the session metadata record and the message encoders and decoders;
nothing else spells a topic name.
"""

from __future__ import annotations

import base64
import json
import math
import os
from dataclasses import asdict, dataclass, field, fields, replace
from enum import StrEnum
from importlib import metadata as _importlib_metadata
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from server.errors import InvalidSession

SCHEMA_VERSION = "1"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
PROFILE = ""  # no ROS profile: plain JSON messages
METADATA_SESSION = "liverscan.session"  # final record, written by finish() or salvage
METADATA_START = "liverscan.session_start"  # written at start, so a crash keeps what it is
RATE_HZ = 20.0  # the application tick (paper Sec. 3.1.3)

try:
    SOFTWARE_VERSION = _importlib_metadata.version("liverscan-studio")
except _importlib_metadata.PackageNotFoundError:  # running from a bare checkout
    SOFTWARE_VERSION = "0+unknown"
LIBRARY = f"liverscan-studio/{SOFTWARE_VERSION}"


class SessionKind(StrEnum):
    DEMO = "demo"
    SCAN = "scan"


class SessionSource(StrEnum):
    BROWSER = "browser"
    SCRIPTED = "scripted"
    AUTONOMOUS = "autonomous"


class Outcome(StrEnum):
    GOOD = "good"
    BAD = "bad"
    UNLABELLED = "unlabelled"


class MaskSource(StrEnum):
    """Where the recorded liver mask and ξ came from."""

    TRUTH = "ground_truth"  # the simulator's label volume
    SEGMENTATION = "segmentation"  # a segmentation model at record time


class LandmarkSource(StrEnum):
    PHANTOM_TRUTH = "phantom_truth"  # the simulator's true marker positions
    ARUCO = "aruco"  # detected in the RGB-D frame


class Frame(StrEnum):
    BASE = "base"
    PROBE = "probe"
    FLANGE = "flange"
    W = "phantom_w"
    CAMERA = "camera"
    ULTRASOUND = "ultrasound"


class Topic(StrEnum):
    TICK = "/tick"
    ULTRASOUND = "/ultrasound/image"
    MASK = "/ultrasound/mask"
    IMAGE_STATE = "/ultrasound/image_state"
    PROBE_POSE = "/probe/pose"
    FLANGE_POSE = "/probe/flange_pose"
    POSE_COMMAND = "/probe/command"
    CONTACT = "/probe/contact"
    WRENCH_RAW = "/wrench/raw"
    WRENCH_FILTERED = "/wrench/filtered"
    JOINTS = "/joint_states"
    SCAN_STATE = "/scan/state"
    TF = "/tf"  # base -> probe every tick
    TF_STATIC = "/tf_static"  # base -> W and base -> camera, repeated once a second
    LANDMARKS = "/landmarks"
    CAMERA_RGB = "/camera/rgb"
    CAMERA_DEPTH = "/camera/depth"
    CAMERA_CALIBRATION = "/camera/calibration"


#: Topics a session must have to be loaded as arrays.
REQUIRED_TOPICS: tuple[Topic, ...] = (Topic.TICK, Topic.PROBE_POSE, Topic.FLANGE_POSE)
#: Topics written at the start (and, for /tf, repeated); a trim keeps them whatever their time.
STATIC_TOPICS: tuple[Topic, ...] = (
    Topic.TF_STATIC,
    Topic.LANDMARKS,
    Topic.CAMERA_RGB,
    Topic.CAMERA_DEPTH,
    Topic.CAMERA_CALIBRATION,
)

# ---- JSON schemas ----------------------------------------------------------------------------


def _time(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "description": description,
    }


def _xyz(title: str, description: str) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {k: {"type": "number"} for k in "xyz"},
        "required": ["x", "y", "z"],
    }


def _quat(description: str) -> dict[str, Any]:
    return {
        "title": "foxglove.Quaternion",
        "description": description,
        "type": "object",
        "properties": {k: {"type": "number"} for k in "xyzw"},
        "required": ["x", "y", "z", "w"],
    }


def _numbers(n: int | None, description: str) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": {"type": ["number", "null"]}}
    if n is not None:
        out |= {"minItems": n, "maxItems": n}
    return out | {"description": description}


def _object(title: str, description: str, props: dict[str, Any]) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": list(props),
    }


_STR = {"type": "string"}
_NUM = {"type": ["number", "null"]}
_POSE = {
    "title": "foxglove.Pose",
    "description": "Pose in 3D space",
    "type": "object",
    "properties": {
        "position": _xyz("foxglove.Vector3", "Point denoting position in 3D space"),
        "orientation": _quat("Quaternion denoting orientation in 3D space"),
    },
    "required": ["position", "orientation"],
}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": _object(
        "foxglove.CompressedImage",
        "A compressed image",
        {
            "timestamp": _time("Timestamp of image"),
            "frame_id": _STR,
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": _STR,
        },
    ),
    "foxglove.PoseInFrame": _object(
        "foxglove.PoseInFrame",
        "A timestamped pose for an object or reference frame in 3D space",
        {"timestamp": _time("Timestamp of pose"), "frame_id": _STR, "pose": _POSE},
    ),
    "foxglove.FrameTransform": _object(
        "foxglove.FrameTransform",
        "A transform between two reference frames in 3D space",
        {
            "timestamp": _time("Timestamp of transform"),
            "parent_frame_id": _STR,
            "child_frame_id": _STR,
            "translation": _xyz("foxglove.Vector3", "Child origin in the parent frame"),
            "rotation": _quat("Orientation of the child frame in the parent frame"),
        },
    ),
    "foxglove.CameraCalibration": _object(
        "foxglove.CameraCalibration",
        "Camera calibration parameters",
        {
            "timestamp": _time("Timestamp of calibration data"),
            "frame_id": _STR,
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "distortion_model": _STR,
            "D": {"type": "array", "items": {"type": "number"}},
            "K": _numbers(9, "Intrinsic camera matrix (3x3 row-major)"),
            "R": _numbers(9, "Rectification matrix (3x3 row-major)"),
            "P": _numbers(12, "Projection matrix (3x4 row-major)"),
        },
    ),
    "liverscan.Tick": _object(
        "liverscan.Tick",
        "One 20 Hz application tick; dropped counts ticks lost before this one in total",
        {
            "timestamp": _time("Tick time"),
            "tick": {"type": "integer"},
            "t_s": _NUM,
            "dropped": {"type": "integer"},
        },
    ),
    "liverscan.Wrench": _object(
        "liverscan.Wrench",
        "Force (N) and torque (N·m) in the probe frame, z into the body",
        {
            "timestamp": _time("Sample time"),
            "frame_id": _STR,
            "force": _xyz("liverscan.Vector3", "Force in N"),
            "torque": _xyz("liverscan.Vector3", "Torque in N·m"),
        },
    ),
    "liverscan.JointState": _object(
        "liverscan.JointState",
        "UR3 joint positions (rad) and velocities (rad/s)",
        {
            "timestamp": _time("Sample time"),
            "name": {"type": "array", "items": _STR},
            "position": _numbers(None, "rad"),
            "velocity": _numbers(None, "rad/s"),
        },
    ),
    "liverscan.ProbeContact": _object(
        "liverscan.ProbeContact",
        "Whether the probe touches the skin and the acoustically coupled fraction of its face",
        {
            "timestamp": _time("Sample time"),
            "in_contact": {"type": "boolean"},
            "coupled_fraction": _NUM,
        },
    ),
    "liverscan.ImageState": _object(
        "liverscan.ImageState",
        "Ultrasound image state xi = [s, c_x, c_y, theta, l, b] of the liver mask (Sec. 2.1)",
        {
            "timestamp": _time("Frame time"),
            "names": {"type": "array", "items": _STR},
            "xi": _numbers(6, "normalised image state"),
            "source": _STR,
        },
    ),
    "liverscan.ScanState": _object(
        "liverscan.ScanState",
        "Autonomous scan state: stage S1/S2, enBIP phase and phase velocity, image-state error",
        {
            "timestamp": _time("Tick time"),
            "stage": _STR,
            "phase": _NUM,
            "phase_velocity": _NUM,
            "image_state_error": _NUM,
            "waypoint": {"type": ["integer", "null"]},
        },
    ),
    "liverscan.PoseCommand": _object(
        "liverscan.PoseCommand",
        "The probe pose commanded at this tick, and whether admittance control was on",
        {
            "timestamp": _time("Command time"),
            "frame_id": _STR,
            "pose": _POSE,
            "admittance": {"type": "boolean"},
            "force_n": _NUM,
        },
    ),
    "liverscan.Landmarks": _object(
        "liverscan.Landmarks",
        "Navel and nipple landmark positions (m) in the base frame, and how they were obtained",
        {
            "timestamp": _time("Observation time"),
            "frame_id": _STR,
            "source": _STR,
            "navel": _numbers(3, "m"),
            "left_nipple": _numbers(3, "m"),
            "right_nipple": _numbers(3, "m"),
        },
    ),
}

TOPIC_SCHEMAS: dict[Topic, str] = {
    Topic.TICK: "liverscan.Tick",
    Topic.ULTRASOUND: "foxglove.CompressedImage",
    Topic.MASK: "foxglove.CompressedImage",
    Topic.IMAGE_STATE: "liverscan.ImageState",
    Topic.PROBE_POSE: "foxglove.PoseInFrame",
    Topic.FLANGE_POSE: "foxglove.PoseInFrame",
    Topic.POSE_COMMAND: "liverscan.PoseCommand",
    Topic.CONTACT: "liverscan.ProbeContact",
    Topic.WRENCH_RAW: "liverscan.Wrench",
    Topic.WRENCH_FILTERED: "liverscan.Wrench",
    Topic.JOINTS: "liverscan.JointState",
    Topic.SCAN_STATE: "liverscan.ScanState",
    Topic.TF: "foxglove.FrameTransform",
    Topic.TF_STATIC: "foxglove.FrameTransform",
    Topic.LANDMARKS: "liverscan.Landmarks",
    Topic.CAMERA_RGB: "foxglove.CompressedImage",
    Topic.CAMERA_DEPTH: "foxglove.CompressedImage",
    Topic.CAMERA_CALIBRATION: "foxglove.CameraCalibration",
}

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
IMAGE_STATE_NAMES: tuple[str, ...] = ("s", "c_x", "c_y", "theta", "l", "b")


def schema_bytes(name: str) -> bytes:
    """The JSON schema registered in the file for schema `name`."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()


# ---- encoders ---------------------------------------------------------------------------------


def stamp(time_ns: int) -> dict[str, int]:
    """Foxglove time ``{sec, nsec}`` from nanoseconds."""
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _num(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None  # JSON has no NaN; null reads back as NaN


def _nums(a: Any) -> list[float | None]:
    return [_num(v) for v in np.asarray(a, dtype=float).ravel()]


def quat_xyzw_from_matrix(R: np.ndarray) -> list[float | None]:
    """Foxglove's quaternion order (x, y, z, w) from a rotation matrix; nulls if not finite."""
    m = np.asarray(R, dtype=float)
    if not np.all(np.isfinite(m)):
        return [None, None, None, None]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    # Shepperd's method: branch on the largest of (trace, diagonal) for accuracy.
    k = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if k == 0:
        w = math.sqrt(max(1.0 + tr, 0.0)) / 2
        q = [
            (m[2, 1] - m[1, 2]) / (4 * w),
            (m[0, 2] - m[2, 0]) / (4 * w),
            (m[1, 0] - m[0, 1]) / (4 * w),
            w,
        ]
    else:
        i, j, l = (k - 1, k % 3, (k + 1) % 3)
        s = math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[l, l], 0.0)) * 2
        q = [0.0, 0.0, 0.0, (m[l, j] - m[j, l]) / s]
        q[i] = s / 4
        q[j] = (m[j, i] + m[i, j]) / s
        q[l] = (m[l, i] + m[i, l]) / s
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[3] < 0 else 1.0
    return [sign * c / n for c in q]


def matrix_from_quat_xyzw(q: Any) -> np.ndarray:
    """(3, 3) rotation from Foxglove's (x, y, z, w); NaN where the quaternion is null."""
    x, y, z, w = (np.nan if c is None else float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w) if all(map(math.isfinite, (x, y, z, w))) else 0
    if not n:
        return np.full((3, 3), np.nan)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _pose(T: np.ndarray) -> dict[str, Any]:
    T = np.asarray(T, dtype=float)
    x, y, z = _nums(T[:3, 3])
    qx, qy, qz, qw = quat_xyzw_from_matrix(T[:3, :3])
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
    }


def matrix_from_pose(pose: dict[str, Any]) -> np.ndarray:
    """(4, 4) homogeneous matrix from a ``foxglove.Pose``-shaped dict (NaN for nulls)."""
    p, o = pose["position"], pose["orientation"]
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat_xyzw([o["x"], o["y"], o["z"], o["w"]])
    T[:3, 3] = [np.nan if p[k] is None else p[k] for k in "xyz"]
    return T


def _dump(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_pose_in_frame(time_ns: int, frame_id: str, T: np.ndarray) -> bytes:
    return _dump({"timestamp": stamp(time_ns), "frame_id": frame_id, "pose": _pose(T)})


def encode_frame_transform(time_ns: int, parent: str, child: str, T: np.ndarray) -> bytes:
    """``foxglove.FrameTransform``: `T` is the pose of `child` in `parent`."""
    pose = _pose(T)
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "parent_frame_id": parent,
            "child_frame_id": child,
            "translation": pose["position"],
            "rotation": pose["orientation"],
        }
    )


def encode_compressed_image(time_ns: int, frame_id: str, data: bytes, fmt: str) -> bytes:
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "frame_id": frame_id,
            "data": base64.b64encode(data).decode("ascii"),
            "format": fmt,
        }
    )


def jpeg_from_image(image: np.ndarray, *, quality: int = 90) -> bytes:
    """JPEG bytes of a (H, W) uint8 grey or (H, W, 3) uint8 RGB image."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"could not JPEG-encode an image of shape {img.shape}")
    return buf.tobytes()


def png_from_mask(mask: np.ndarray) -> bytes:
    """Lossless PNG of a (H, W) bool mask (0 / 255)."""
    ok, buf = cv2.imencode(".png", np.asarray(mask, dtype=bool).astype(np.uint8) * 255)
    if not ok:
        raise ValueError("could not PNG-encode the mask")
    return buf.tobytes()


def png_from_depth(depth_m: np.ndarray) -> bytes:
    """16-bit PNG of a depth image in millimetres (0 where invalid)."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=float) * 1000.0, nan=0.0)
    ok, buf = cv2.imencode(".png", np.clip(d, 0, 65535).astype(np.uint16))
    if not ok:
        raise ValueError("could not PNG-encode the depth image")
    return buf.tobytes()


def decode_image(msg: dict[str, Any]) -> np.ndarray:
    """Pixels of a ``foxglove.CompressedImage`` dict: grey (H, W), RGB (H, W, 3) or uint16."""
    buf = np.frombuffer(base64.b64decode(msg["data"]), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"undecodable {msg.get('format')!r} image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def encode_tick(time_ns: int, tick: int, t_s: float, dropped: int) -> bytes:
    return _dump({"timestamp": stamp(time_ns), "tick": tick, "t_s": _num(t_s), "dropped": dropped})


def encode_wrench(time_ns: int, wrench: np.ndarray) -> bytes:
    f = _nums(wrench)
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "frame_id": Frame.PROBE,
            "force": dict(zip("xyz", f[:3], strict=True)),
            "torque": dict(zip("xyz", f[3:6], strict=True)),
        }
    )


def encode_joint_state(time_ns: int, position: np.ndarray, velocity: np.ndarray) -> bytes:
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "name": list(JOINT_NAMES),
            "position": _nums(position),
            "velocity": _nums(velocity),
        }
    )


def encode_contact(time_ns: int, in_contact: bool, coupled_fraction: float | None) -> bytes:
    cf = None if coupled_fraction is None else _num(coupled_fraction)
    return _dump(
        {"timestamp": stamp(time_ns), "in_contact": bool(in_contact), "coupled_fraction": cf}
    )


def encode_image_state(time_ns: int, xi: np.ndarray, source: str) -> bytes:
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "names": list(IMAGE_STATE_NAMES),
            "xi": _nums(xi),
            "source": str(source),
        }
    )


@dataclass(frozen=True)
class ScanState:
    """What the autonomous scan policy reports each tick (Algorithm 1)."""

    stage: str  # "S1", "S2", "done", "stopped"
    phase: float = math.nan
    phase_velocity: float = math.nan
    image_state_error: float = math.nan
    waypoint: int | None = None


def encode_scan_state(time_ns: int, s: ScanState) -> bytes:
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "stage": s.stage,
            "phase": _num(s.phase),
            "phase_velocity": _num(s.phase_velocity),
            "image_state_error": _num(s.image_state_error),
            "waypoint": s.waypoint,
        }
    )


def encode_pose_command(time_ns: int, T: np.ndarray, *, admittance: bool, force_n: float) -> bytes:
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "frame_id": Frame.BASE,
            "pose": _pose(T),
            "admittance": bool(admittance),
            "force_n": _num(force_n),
        }
    )


def encode_landmarks(time_ns: int, landmarks: dict[str, np.ndarray], source: str) -> bytes:
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "frame_id": Frame.BASE,
            "source": str(source),
            **{k: _nums(landmarks[k]) for k in ("navel", "left_nipple", "right_nipple")},
        }
    )


def encode_camera_calibration(time_ns: int, K: np.ndarray, width: int, height: int) -> bytes:
    Km = np.asarray(K, dtype=float)
    P = np.hstack([Km, np.zeros((3, 1))])
    return _dump(
        {
            "timestamp": stamp(time_ns),
            "frame_id": Frame.CAMERA,
            "width": int(width),
            "height": int(height),
            "distortion_model": "plumb_bob",
            "D": [0.0] * 5,
            "K": _nums(Km),
            "R": _nums(np.eye(3)),
            "P": _nums(P),
        }
    )


def floats(values: Any) -> np.ndarray:
    """A JSON number list (nulls as NaN) as a float array."""
    return np.array([np.nan if v is None else v for v in values], dtype=float)


# ---- session metadata -------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionInfo:
    """What a session is and how good it is; the MCAP metadata record and the sidecar JSON.

    Quality figures (duration, effective rate, dropped ticks, force statistics) are filled in by
    `Recorder.finish` or by salvage; `force_n_*` are over ticks in contact, |F| of the filtered
    wrench.
    """

    id: str
    kind: SessionKind
    source: SessionSource
    operator: str = ""
    notes: str = ""
    outcome: Outcome = Outcome.UNLABELLED
    placement: str = "A"
    phantom: dict[str, Any] = field(default_factory=dict)
    model_ids: tuple[str, ...] = ()
    seed: int | None = None
    mask_source: MaskSource = MaskSource.TRUTH
    landmark_source: LandmarkSource = LandmarkSource.PHANTOM_TRUTH
    software_version: str = SOFTWARE_VERSION
    schema_version: str = SCHEMA_VERSION
    started_at: str = ""  # ISO 8601 UTC wall clock
    rate_hz: float = RATE_HZ
    effective_hz: float = 0.0
    duration_s: float = 0.0
    ticks: int = 0
    dropped_ticks: int = 0
    recovered: bool = False
    trimmed: bool = False
    force_n_mean: float = 0.0
    force_n_max: float = 0.0
    contact_fraction: float = 0.0

    def with_(self, **changes: Any) -> SessionInfo:
        """A copy with some fields changed."""
        return replace(self, **changes)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["model_ids"] = list(self.model_ids)
        return {k: (str(v) if isinstance(v, StrEnum) else v) for k, v in d.items()}

    def to_metadata(self) -> dict[str, str]:
        """Flat string key/values for the MCAP metadata record (JSON for non-strings)."""
        return {k: v if isinstance(v, str) else json.dumps(v) for k, v in self.to_json().items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SessionInfo:
        """Parse a sidecar or decoded metadata dict; unknown keys are ignored.

        Raises:
            InvalidSession: when `id`, `kind` or `source` is missing or not a known value.
        """
        try:
            kw: dict[str, Any] = {f.name: d[f.name] for f in fields(cls) if f.name in d}
            kw["kind"] = SessionKind(kw["kind"])
            kw["source"] = SessionSource(kw["source"])
            kw["outcome"] = Outcome(kw.get("outcome", Outcome.UNLABELLED))
            kw["mask_source"] = MaskSource(kw.get("mask_source", MaskSource.TRUTH))
            kw["landmark_source"] = LandmarkSource(
                kw.get("landmark_source", LandmarkSource.PHANTOM_TRUTH)
            )
            kw["model_ids"] = tuple(kw.get("model_ids", ()))
            str(kw["id"])
        except (KeyError, ValueError, TypeError) as exc:
            raise InvalidSession(f"session metadata is incomplete or malformed ({exc})") from None
        return cls(**kw)

    @classmethod
    def from_metadata(cls, md: dict[str, str]) -> SessionInfo:
        types = {f.name: f.type for f in fields(cls)}
        d: dict[str, Any] = {}
        for k, v in md.items():
            if k not in types:
                continue
            if types[k] in (
                "str",
                "SessionKind",
                "SessionSource",
                "Outcome",
                "MaskSource",
                "LandmarkSource",
            ):
                d[k] = v
            else:
                try:
                    d[k] = json.loads(v)
                except ValueError:
                    raise InvalidSession(f"metadata field {k}={v!r} is not JSON") from None
        return cls.from_json(d)


class QualityStats:
    """Running quality figures of a session, fed once per recorded tick."""

    def __init__(self, rate_hz: float = RATE_HZ) -> None:
        self.rate_hz = rate_hz
        self.ticks = 0
        self.first_t_s = math.nan
        self.last_t_s = math.nan
        self._contact = 0
        self._force_sum = 0.0
        self._force_max = 0.0

    def add(self, t_s: float, in_contact: bool, wrench_filtered: np.ndarray | None) -> None:
        if self.ticks == 0:
            self.first_t_s = t_s
        self.last_t_s = t_s
        self.ticks += 1
        if in_contact and wrench_filtered is not None:
            f = float(np.linalg.norm(np.asarray(wrench_filtered, dtype=float)[:3]))
            if math.isfinite(f):
                self._contact += 1
                self._force_sum += f
                self._force_max = max(self._force_max, f)

    def summary(self) -> dict[str, Any]:
        """`SessionInfo` fields: duration_s, effective_hz, ticks, force and contact figures."""
        duration = (self.last_t_s - self.first_t_s) + 1.0 / self.rate_hz if self.ticks else 0.0
        return {
            "ticks": self.ticks,
            "duration_s": round(float(duration), 6),
            "effective_hz": round(self.ticks / duration, 4) if duration > 0 else 0.0,
            "force_n_mean": round(self._force_sum / self._contact, 4) if self._contact else 0.0,
            "force_n_max": round(self._force_max, 4),
            "contact_fraction": round(self._contact / self.ticks, 4) if self.ticks else 0.0,
        }


# ---- sidecar ------------------------------------------------------------------------------------


def sidecar_path(mcap_path: Path) -> Path:
    """``NAME.json`` next to ``NAME.mcap``: the metadata mirrored for fast listing."""
    return mcap_path.with_suffix(".json")


def write_sidecar(mcap_path: Path, info: SessionInfo) -> None:
    """Write the sidecar atomically; it records the MCAP size so a stale one is detected."""
    doc = {
        "schema_version": SCHEMA_VERSION,
        "mcap_size_bytes": mcap_path.stat().st_size,
        "session": info.to_json(),
    }
    tmp = sidecar_path(mcap_path).with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, sidecar_path(mcap_path))


def read_sidecar(mcap_path: Path) -> SessionInfo | None:
    """The sidecar's metadata if it exists and matches the MCAP file's size, else None."""
    try:
        doc = json.loads(sidecar_path(mcap_path).read_text())
        if doc["mcap_size_bytes"] != mcap_path.stat().st_size:
            return None
        return SessionInfo.from_json(doc["session"])
    except (OSError, ValueError, KeyError, TypeError, InvalidSession):
        return None
