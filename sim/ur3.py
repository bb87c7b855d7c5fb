"""The UR3 arm with a flange-mounted F/T sensor and a convex ultrasound probe.

The arm comes from `example-robot-data`'s `ur_description` (real UR3 meshes). Its URDF effort
and speed limits are replaced by the UR3 data-sheet values, and two links are appended to the
flange (`tool0`): a 6-axis F/T sensor (ATI Mini40-like, 30 mm thick) and a convex probe
(120 mm long). The tool frame P sits at the centre of the probe face with z pointing out of the
face into the patient's body; the flange frame E is the UR `tool0` frame.

The simulator's world frame is the UR controller's *base* frame (the URDF's `base` link, which
is `base_link` turned by 180° about z), so forward kinematics agree with the official DH table.
"""

from __future__ import annotations

import functools
import importlib.metadata
import math
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb

from sim.probe_geometry import (
    FT_SENSOR_LENGTH_M,
    FT_SENSOR_RADIUS_M,
    PROBE_FACE_WIDTH_M,
    PROBE_LENGTH_M,
)

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)

# UR3 data sheet (CB3 / e-Series): base, shoulder, elbow 56 N·m and 180°/s; wrists 12 N·m and
# 360°/s; every joint ±360°.
EFFORT_LIMITS_NM = np.array([56.0, 56.0, 56.0, 12.0, 12.0, 12.0])
SPEED_LIMITS_RAD_S = np.radians([180.0, 180.0, 180.0, 360.0, 360.0, 360.0])
JOINT_LOWER_RAD = np.full(6, -2.0 * math.pi)
JOINT_UPPER_RAD = np.full(6, 2.0 * math.pi)

# Official UR3 DH parameters (standard DH convention), metres and radians.
DH_D = np.array([0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819])
DH_A = np.array([0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])


T_flange_probe = np.eye(4)
T_flange_probe[2, 3] = FT_SENSOR_LENGTH_M + PROBE_LENGTH_M

# Probe pointing down 12 cm above the skin over the midline of placement A (x_ph = 0.12): the
# start pose; REST_JOINTS_RAD (5 cm above) is the IK null-space attractor (elbow up, wrist down).
HOME_JOINTS_RAD = np.array([1.9547, -1.5724, -2.0148, -1.1252, 1.5708, 0.3839])
REST_JOINTS_RAD = np.array([1.9547, -1.7713, -2.1979, -0.7432, 1.5708, 0.3839])


def dh_frames(q: np.ndarray) -> list[np.ndarray]:
    """The 7 DH frames T_0 (base) ... T_6 (flange) for joints q (6,), official UR3 table.

    Standard DH: T = prod_i Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
    """
    frames = [np.eye(4)]
    T = np.eye(4)
    for qi, d, a, al in zip(np.asarray(q, dtype=float), DH_D, DH_A, DH_ALPHA, strict=True):
        cq, sq, ca, sa = math.cos(qi), math.sin(qi), math.cos(al), math.sin(al)
        T = T @ np.array(
            [
                [cq, -sq * ca, sq * sa, a * cq],
                [sq, cq * ca, -cq * sa, a * sq],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        frames.append(T)
    return frames


def dh_forward_kinematics(q: np.ndarray) -> np.ndarray:
    """(4, 4) pose of the flange (`tool0`) in the base frame from the official UR3 DH table."""
    return dh_frames(q)[-1]


def ur_description_dir() -> Path:
    """The `ur_description` folder shipped by the `example-robot-data` wheel."""
    dist = importlib.metadata.distribution("example-robot-data")
    share = "cmeel.prefix/share/example-robot-data/robots/ur_description"
    path = Path(str(dist.locate_file(share)))
    if not (path / "urdf" / "ur3_robot.urdf").exists():
        raise FileNotFoundError(f"{path}: no urdf/ur3_robot.urdf; reinstall example-robot-data")
    return path


_TOOL_LINKS = """
  <joint name="tool0-ft_sensor_joint" type="fixed">
    <parent link="tool0"/><child link="ft_sensor"/><origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="ft_sensor">
    <visual><origin xyz="0 0 {ft_half}"/><geometry><cylinder radius="{ft_r}" length="{ft_len}"/>
    </geometry><material name="ft_grey"><color rgba="0.6 0.6 0.62 1"/></material></visual>
    <collision><origin xyz="0 0 {ft_half}"/><geometry><cylinder radius="{ft_r}"
    length="{ft_len}"/></geometry></collision>
    <inertial><mass value="0.05"/><origin xyz="0 0 {ft_half}"/>
    <inertia ixx="1e-5" iyy="1e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="ft_sensor-probe_joint" type="fixed">
    <parent link="ft_sensor"/><child link="probe"/><origin xyz="0 0 {probe_z}" rpy="0 0 0"/>
  </joint>
  <link name="probe">
    <visual><origin xyz="0 0 {handle_z}"/><geometry><box size="0.034 0.026 {handle_len}"/>
    </geometry><material name="probe_white"><color rgba="0.92 0.92 0.9 1"/></material></visual>
    <visual><origin xyz="0 0 {head_z}"/><geometry><box size="{face_w} 0.02 {head_len}"/>
    </geometry><material name="probe_blue"><color rgba="0.25 0.35 0.55 1"/></material></visual>
    <collision><origin xyz="0 0 {handle_z}"/><geometry><box size="0.034 0.026 {handle_len}"/>
    </geometry></collision>
    <collision><origin xyz="0 0 {head_z}"/><geometry><box size="{face_w} 0.02 {head_len}"/>
    </geometry></collision>
    <inertial><mass value="0.25"/><origin xyz="0 0 {handle_z}"/>
    <inertia ixx="3e-4" iyy="3e-4" izz="5e-5" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
"""


def ur3_urdf_text() -> str:
    """The UR3 URDF with data-sheet limits, absolute mesh paths, F/T sensor and probe links."""
    root = ur_description_dir()
    text = (root / "urdf" / "ur3_robot.urdf").read_text()
    text = text.replace("package://example-robot-data/robots/ur_description/", f"{root}/")
    for name, effort, speed, lo, hi in zip(
        JOINT_NAMES,
        EFFORT_LIMITS_NM,
        SPEED_LIMITS_RAD_S,
        JOINT_LOWER_RAD,
        JOINT_UPPER_RAD,
        strict=True,
    ):
        pattern = re.compile(rf'(<joint name="{name}".*?)<limit [^>]*/>', re.S)
        limit = (
            f'<limit effort="{effort:g}" lower="{lo:.11f}" upper="{hi:.11f}" '
            f'velocity="{speed:.6f}"/>'
        )
        text, n = pattern.subn(r"\g<1>" + limit, text, count=1)
        if n != 1:
            raise ValueError(f"ur3_robot.urdf: no <limit> for joint {name}")
    head_len = 0.03
    tools = _TOOL_LINKS.format(
        ft_r=FT_SENSOR_RADIUS_M,
        ft_len=FT_SENSOR_LENGTH_M,
        ft_half=FT_SENSOR_LENGTH_M / 2,
        probe_z=FT_SENSOR_LENGTH_M + PROBE_LENGTH_M,
        handle_len=PROBE_LENGTH_M - head_len,
        handle_z=-PROBE_LENGTH_M + (PROBE_LENGTH_M - head_len) / 2,
        head_len=head_len,
        head_z=-head_len / 2,
        face_w=PROBE_FACE_WIDTH_M,
    )
    return text.replace("</robot>", tools + "</robot>")


@functools.cache
def _urdf_file() -> str:
    folder = Path(tempfile.mkdtemp(prefix="liverscan_ur3_"))
    path = folder / "ur3_probe.urdf"
    path.write_text(ur3_urdf_text())
    return str(path)


@dataclass(frozen=True)
class UR3Handles:
    """pybullet ids of the loaded arm."""

    body: int
    joints: tuple[int, ...]  # pybullet joint indices in JOINT_NAMES order
    flange_link: int  # tool0
    probe_link: int  # probe face frame P


def load_ur3(client: int, *, q0: np.ndarray | None = None) -> UR3Handles:
    """Load the UR3 + F/T sensor + probe into a pybullet client, world frame = UR base frame.

    Args:
        client: pybullet physics client id.
        q0: (6,) initial joint positions (defaults to `HOME_JOINTS_RAD`).
    """
    # `base` = `base_link` * Rz(pi): put base_link at Rz(pi) so that `base` is the world frame.
    body = pb.loadURDF(
        _urdf_file(),
        basePosition=[0.0, 0.0, 0.0],
        baseOrientation=pb.getQuaternionFromEuler([0.0, 0.0, math.pi]),
        useFixedBase=True,
        flags=pb.URDF_USE_INERTIA_FROM_FILE,
        physicsClientId=client,
    )
    by_name: dict[str, int] = {}
    links: dict[str, int] = {}
    for j in range(pb.getNumJoints(body, physicsClientId=client)):
        info = pb.getJointInfo(body, j, physicsClientId=client)
        by_name[info[1].decode()] = j
        links[info[12].decode()] = j
    joints = tuple(by_name[n] for n in JOINT_NAMES)
    # Tissue contact is modelled analytically (sim.contact); the arm collides with nothing.
    for link in range(-1, pb.getNumJoints(body, physicsClientId=client)):
        pb.setCollisionFilterGroupMask(body, link, 0, 0, physicsClientId=client)
        pb.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
    q = HOME_JOINTS_RAD if q0 is None else np.asarray(q0, dtype=float)
    for j, qi in zip(joints, q, strict=True):
        pb.resetJointState(body, j, float(qi), 0.0, physicsClientId=client)
    return UR3Handles(
        body=body, joints=joints, flange_link=links["tool0"], probe_link=links["probe"]
    )


def link_pose(client: int, body: int, link: int) -> np.ndarray:
    """(4, 4) world pose of a link frame (pybullet's URDF link frame, not its inertial frame)."""
    state = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    return pose_from_pb(state[4], state[5])


def pose_from_pb(pos: tuple[float, ...] | np.ndarray, quat_xyzw: tuple[float, ...]) -> np.ndarray:
    """(4, 4) pose from a pybullet position and `xyzw` quaternion."""
    T = np.eye(4)
    T[:3, :3] = np.array(pb.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3)
    T[:3, 3] = pos
    return T


def pb_from_pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    """pybullet position and `xyzw` quaternion of a (4, 4) pose."""
    R = np.asarray(T, dtype=float)[:3, :3]
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return [float(v) for v in T[:3, 3]], [x / n, y / n, z / n, w / n]
