"""What one application tick records (:class:`TickSample`, :class:`CameraFrame`) and the
messages it becomes, in the order they are written.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.sessions import codecs
from server.sessions.codecs import ScanState
from server.sessions.schema import Frame, Topic

Message = tuple[Topic, bytes]


@dataclass(frozen=True)
class TickSample:
    """Everything recorded at one application tick; None means "not available".

    Arrays: poses (4, 4), wrenches (6,) [f, tau] in the probe frame, joints (6,), ultrasound
    (H, W) uint8, liver_mask (H, W) bool, image_state (6,).
    """

    t_s: float
    T_base_probe: np.ndarray
    T_base_flange: np.ndarray
    wrench_raw: np.ndarray | None = None
    wrench_filtered: np.ndarray | None = None
    joint_positions: np.ndarray | None = None
    joint_velocities: np.ndarray | None = None
    ultrasound: np.ndarray | None = None
    in_contact: bool = False
    coupled_fraction: float | None = None
    liver_mask: np.ndarray | None = None
    image_state: np.ndarray | None = None
    pose_command: np.ndarray | None = None
    admittance_force_n: float | None = None  # admittance target when on, None when off
    scan_state: ScanState | None = None

    @classmethod
    def from_observation(cls, obs: Any, **extra: Any) -> TickSample:
        """From a rig observation (`learner.rig.RigObservation`; the simulator's
        `liver_mask_truth` and `coupled_fraction` are used when present) plus `extra` fields."""
        kw: dict[str, Any] = {
            "t_s": float(obs.t_s),
            "T_base_probe": obs.T_base_probe,
            "T_base_flange": obs.T_base_flange,
            "in_contact": bool(getattr(obs, "in_contact", False)),
        }
        for name in (
            "wrench_raw",
            "wrench_filtered",
            "joint_positions",
            "joint_velocities",
            "ultrasound",
            "coupled_fraction",
        ):
            kw[name] = getattr(obs, name, None)
        kw["liver_mask"] = getattr(obs, "liver_mask_truth", None)
        kw.update(extra)
        return cls(**kw)


@dataclass(frozen=True)
class CameraFrame:
    """One RGB-D frame and the *estimated* camera pose, recorded once at session start."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, NaN where invalid
    K: np.ndarray  # (3, 3)
    T_base_camera: np.ndarray | None = None  # (4, 4) from hand-eye calibration


def tick_messages(
    ns: int, tick: int, dropped: int, s: Mapping[str, Any], mask_source: str
) -> Iterator[Message]:
    """The messages of one tick at time `ns` from a `TickSample`'s fields `s`, in write order.

    The image state ξ is computed from the mask when the sample carries a mask and no ξ.
    """
    yield Topic.TICK, codecs.encode_tick(ns, tick, s["t_s"], dropped)
    yield Topic.PROBE_POSE, codecs.encode_pose_in_frame(ns, Frame.BASE, s["T_base_probe"])
    probe_tf = codecs.encode_frame_transform(ns, Frame.BASE, Frame.PROBE, s["T_base_probe"])
    yield Topic.TF, probe_tf
    yield Topic.FLANGE_POSE, codecs.encode_pose_in_frame(ns, Frame.BASE, s["T_base_flange"])
    yield Topic.CONTACT, codecs.encode_contact(ns, s["in_contact"], s["coupled_fraction"])
    if s["wrench_raw"] is not None:
        yield Topic.WRENCH_RAW, codecs.encode_wrench(ns, s["wrench_raw"])
    if s["wrench_filtered"] is not None:
        yield Topic.WRENCH_FILTERED, codecs.encode_wrench(ns, s["wrench_filtered"])
    if s["joint_positions"] is not None:
        vel = s["joint_velocities"]
        vel = np.full(6, np.nan) if vel is None else vel
        yield Topic.JOINTS, codecs.encode_joint_state(ns, s["joint_positions"], vel)
    if s["ultrasound"] is not None:
        jpeg = codecs.jpeg_from_image(np.asarray(s["ultrasound"], dtype=np.uint8))
        yield Topic.ULTRASOUND, codecs.encode_compressed_image(ns, Frame.ULTRASOUND, jpeg, "jpeg")
    xi = s["image_state"]
    if s["liver_mask"] is not None:
        mask = np.asarray(s["liver_mask"], dtype=bool)
        png = codecs.png_from_mask(mask)
        yield Topic.MASK, codecs.encode_compressed_image(ns, Frame.ULTRASOUND, png, "png")
        if xi is None:
            xi = _image_state(mask)
    if xi is not None:
        yield Topic.IMAGE_STATE, codecs.encode_image_state(ns, xi, mask_source)
    if s["pose_command"] is not None:
        force_n = s["admittance_force_n"]
        yield (
            Topic.POSE_COMMAND,
            codecs.encode_pose_command(
                ns,
                s["pose_command"],
                admittance=force_n is not None,
                force_n=math.nan if force_n is None else force_n,
            ),
        )
    if s["scan_state"] is not None:
        yield Topic.SCAN_STATE, codecs.encode_scan_state(ns, s["scan_state"])


def camera_messages(ns: int, cam: CameraFrame) -> Iterator[Message]:
    """The RGB image, depth image and calibration of a camera frame."""
    h, w = np.asarray(cam.depth_m).shape[:2]
    rgb = codecs.jpeg_from_image(np.asarray(cam.rgb, dtype=np.uint8))
    yield Topic.CAMERA_RGB, codecs.encode_compressed_image(ns, Frame.CAMERA, rgb, "jpeg")
    depth = codecs.png_from_depth(cam.depth_m)
    yield Topic.CAMERA_DEPTH, codecs.encode_compressed_image(ns, Frame.CAMERA, depth, "png")
    yield Topic.CAMERA_CALIBRATION, codecs.encode_camera_calibration(ns, cam.K, w, h)


def frame_w(landmarks: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """(4, 4) frame W built from the landmarks (Eq. 18), or None for degenerate ones."""
    try:
        from learner.frames import phantom_frame

        return phantom_frame(
            landmarks["navel"], landmarks["left_nipple"], landmarks["right_nipple"]
        )
    except Exception:  # degenerate landmarks: record them, no frame W
        return None


def _image_state(mask: np.ndarray) -> np.ndarray:
    from learner.image_state import image_state

    return image_state(mask)
