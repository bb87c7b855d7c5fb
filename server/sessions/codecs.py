"""Encoders and decoders of the session messages, and the image codecs.

Each ``encode_*`` builds the JSON of one schema of :mod:`server.sessions.schema` (compact, no
NaN: a non-finite number is written as null and reads back as NaN). Poses go on the wire as
Foxglove's position and scalar-last quaternion; the conversions are :mod:`learner.rotations`'.
Images are JPEG (ultrasound, RGB), PNG (masks) and 16-bit PNG in millimetres (depth).
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from learner.rotations import matrix_from_quat, quat_from_matrix, wxyz_from_xyzw, xyzw_from_wxyz
from server.sessions.schema import IMAGE_STATE_NAMES, JOINT_NAMES, Frame

# ---- numbers and poses -----------------------------------------------------------------------


def stamp(time_ns: int) -> dict[str, int]:
    """Foxglove time ``{sec, nsec}`` from nanoseconds."""
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _num(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None  # JSON has no NaN; null reads back as NaN


def _nums(a: Any) -> list[float | None]:
    return [_num(v) for v in np.asarray(a, dtype=float).ravel()]


def _orientation(R: np.ndarray) -> dict[str, float | None]:
    """Foxglove's ``Quaternion`` (scalar last) of a rotation matrix; nulls if not finite."""
    m = np.asarray(R, dtype=float)
    if not np.all(np.isfinite(m)):
        return {"x": None, "y": None, "z": None, "w": None}
    x, y, z, w = (float(c) for c in xyzw_from_wxyz(quat_from_matrix(m, check=False)))
    return {"x": x, "y": y, "z": z, "w": w}


def _pose(T: np.ndarray) -> dict[str, Any]:
    T = np.asarray(T, dtype=float)
    x, y, z = _nums(T[:3, 3])
    return {"position": {"x": x, "y": y, "z": z}, "orientation": _orientation(T[:3, :3])}


def matrices_from_poses(poses: Sequence[dict[str, Any]]) -> np.ndarray:
    """(N, 4, 4) homogeneous matrices from ``foxglove.Pose``-shaped dicts, converted as a batch.

    A null coordinate reads as NaN; a null, non-finite or zero quaternion gives a NaN rotation.
    """
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    if not poses:
        return T
    pos = np.array([floats([d["position"][k] for k in "xyz"]) for d in poses])  # (N, 3)
    q_xyzw = np.array([floats([d["orientation"][k] for k in "xyzw"]) for d in poses])  # (N, 4)
    ok = np.isfinite(q_xyzw).all(axis=1)
    ok[ok] = np.linalg.norm(q_xyzw[ok], axis=1) > 1e-12
    T[:, :3, 3] = pos
    T[:, :3, :3] = np.nan
    T[ok, :3, :3] = matrix_from_quat(wxyz_from_xyzw(q_xyzw[ok]))
    return T


def matrix_from_pose(pose: dict[str, Any]) -> np.ndarray:
    """(4, 4) homogeneous matrix from a ``foxglove.Pose``-shaped dict (NaN for nulls)."""
    return matrices_from_poses([pose])[0]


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
