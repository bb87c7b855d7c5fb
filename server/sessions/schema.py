"""The one schema source of the session file format: topic names, JSON schemas, SCHEMA_VERSION.

A session is one MCAP file with JSON-encoded messages and JSON schemas (see ARCHITECTURE.md).
Foxglove's well-known schemas (``foxglove.CompressedImage``,
``foxglove.PoseInFrame``, ``foxglove.FrameTransform``, ``foxglove.CameraCalibration``; field names
and ``required`` lists as in github.com/foxglove/foxglove-sdk ``schemas/jsonschema``) are used
wherever one exists, so Foxglove or Lichtblick show images, poses and frames without
configuration: stamps are ``{sec, nsec}``, image ``data`` is base64, ``format`` is ``jpeg`` or
``png``. Project schemas (``liverscan.*``) cover the rest. Nothing else spells a topic name; the
messages are built by :mod:`server.sessions.codecs`, the session record by
:mod:`server.sessions.record`.
"""

from __future__ import annotations

import json
from enum import StrEnum
from importlib import metadata as _importlib_metadata
from typing import Any

SCHEMA_VERSION = "1"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
PROFILE = ""  # no ROS profile: plain JSON messages
METADATA_SESSION = "liverscan.session"  # final record, written by finish() or salvage
METADATA_START = "liverscan.session_start"  # written at start, so a crash keeps what it is
RATE_HZ = 20.0  # the application tick (paper Sec. 3.1.3)
PART_SUFFIX = ".mcap.part"  # a recording in progress, or one cut short by a crash

try:
    SOFTWARE_VERSION = _importlib_metadata.version("liverscan-studio")
except _importlib_metadata.PackageNotFoundError:  # running from a bare checkout
    SOFTWARE_VERSION = "0+unknown"
LIBRARY = f"liverscan-studio/{SOFTWARE_VERSION}"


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
