"""The pybullet world: bed, robot pedestal, phantom body, ArUco markers and the UR3.

The world frame is the UR3 base frame. Everything here is static except the arm. The phantom
is a visual-only mesh: tissue contact is the analytic model of `sim.contact`, evaluated on the
same skin surface the mesh is built from.
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pybullet as pb

from sim.phantom import BED_TOP_Z_BASE_M, MARKER_IDS, MARKER_SIDE_M, Phantom
from sim.ur3 import UR3Handles, load_ur3, pb_from_pose

PHYSICS_RATE_HZ = 250.0  # two substeps per 125 Hz servo step
MARKER_LIFT_M = 0.0015  # quads float this far above the analytic skin (the mesh lies below it)
MARKER_BORDER_FRACTION = 0.25  # white quiet zone around the marker, per side, of its side


@functools.cache
def marker_texture_file(marker_id: int, *, pixels: int = 240) -> str:
    """PNG of a DICT_4X4_50 marker with a white border (the printed label), cached on disk."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img = cv2.aruco.generateImageMarker(dictionary, int(marker_id), pixels)
    border = round(pixels * MARKER_BORDER_FRACTION)
    img = cv2.copyMakeBorder(img, border, border, border, border, cv2.BORDER_CONSTANT, value=255)
    rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    path = Path(tempfile.mkdtemp(prefix="liverscan_aruco_")) / f"aruco_4x4_{marker_id}.png"
    cv2.imwrite(str(path), rgb)
    return str(path)


@functools.cache
def _mesh_dir() -> Path:
    """This process's folder of skin meshes (removed when the process ends)."""
    path = Path(tempfile.mkdtemp(prefix="liverscan_mesh_"))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def skin_mesh_file(vertices: np.ndarray, faces: np.ndarray) -> str:
    """The skin mesh as a Wavefront OBJ file named by its content, written once per process.

    pybullet keeps every mesh given as `vertices=` after its client disconnects (~2 MB for the
    skin: a studio that builds a rig per scan grew by that much per scan), while a mesh file
    is loaded once and cached by name. The file carries what pybullet's in-memory path uses,
    so the camera renders the same pixels: normals = the normalised vertex positions and one
    uv (0.5, 0.5) for every vertex.

    Args:
        vertices: (V, 3) phantom-frame vertices.
        faces: (F, 3) vertex indices.
    """
    v = np.ascontiguousarray(vertices, dtype=float)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    digest = hashlib.sha1(v.tobytes() + f.tobytes()).hexdigest()[:16]
    path = _mesh_dir() / f"skin_{digest}.obj"
    if not path.exists():
        length = np.linalg.norm(v, axis=1, keepdims=True)
        # btVector3::safeNormalize: a zero vector becomes (1, 0, 0)
        n = np.where(length >= np.finfo(float).eps, v / np.maximum(length, 1e-300), [1.0, 0.0, 0.0])
        lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in n.tolist()]
        lines.append("vt 0.5 0.5")
        lines += [f"f {a}/1/{a} {b}/1/{b} {c}/1/{c}" for a, b, c in (f + 1).tolist()]
        path.parent.mkdir(parents=True, exist_ok=True)  # a forked child may have removed it
        tmp = path.with_suffix(f".{os.getpid()}.part")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)
    return str(path)


@dataclass(frozen=True)
class WorldHandles:
    """pybullet ids of the world's bodies."""

    client: int
    robot: UR3Handles
    bed: int
    phantom: int
    markers: dict[str, int]


def _frame_on_skin(phantom: Phantom, name: str) -> np.ndarray:
    """(4, 4) marker frame: origin on the skin, z along the skin normal, x along phantom x."""
    x_ph, y_ph = phantom.markers_phantom_xy()[name]
    p = phantom.skin_point_base(x_ph, y_ph)
    _, n = phantom.skin_surface_base(p[None, :2])
    z = n[0]
    x_dir = phantom.T_base_phantom[:3, 0]
    x = x_dir - (x_dir @ z) * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = p + MARKER_LIFT_M * z
    return T


def add_marker(client: int, T_base_marker: np.ndarray, marker_id: int) -> int:
    """A visual-only DICT_4X4_50 label (marker + white border) at T_base_marker, facing +z."""
    half = MARKER_SIDE_M * (0.5 + MARKER_BORDER_FRACTION)  # printed label incl. white border
    vertices = [[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]]
    # texture row 0 at the quad's -y edge: seen from above (normal towards the viewer) the
    # marker is not mirrored, so ArUco decodes it
    uvs = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    visual = pb.createVisualShape(
        pb.GEOM_MESH,
        vertices=vertices,
        indices=[0, 1, 2, 0, 2, 3],
        uvs=uvs,
        normals=[[0.0, 0.0, 1.0]] * 4,
        physicsClientId=client,
    )
    pos, quat = pb_from_pose(T_base_marker)
    body = pb.createMultiBody(
        baseMass=0.0,
        baseVisualShapeIndex=visual,
        basePosition=pos,
        baseOrientation=quat,
        physicsClientId=client,
    )
    texture = pb.loadTexture(marker_texture_file(marker_id), physicsClientId=client)
    pb.changeVisualShape(
        body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=client
    )
    return body


_add_marker = add_marker  # the name `sim.calib_target` imports


def build_world(phantom: Phantom, *, q0: np.ndarray | None = None) -> WorldHandles:
    """Connect a DIRECT pybullet client and build the lab around the given phantom."""
    client = pb.connect(pb.DIRECT)
    pb.setGravity(0.0, 0.0, -9.81, physicsClientId=client)
    pb.setTimeStep(1.0 / PHYSICS_RATE_HZ, physicsClientId=client)
    pb.setPhysicsEngineParameter(numSolverIterations=50, physicsClientId=client)

    bed_half = [0.9, 0.32, 0.3]
    bed_vis = pb.createVisualShape(
        pb.GEOM_BOX, halfExtents=bed_half, rgbaColor=[0.55, 0.62, 0.70, 1.0], physicsClientId=client
    )
    bed = pb.createMultiBody(
        baseMass=0.0,
        baseVisualShapeIndex=bed_vis,
        basePosition=[0.0, 0.44, BED_TOP_Z_BASE_M - bed_half[2]],
        physicsClientId=client,
    )
    ped_vis = pb.createVisualShape(
        pb.GEOM_CYLINDER,
        radius=0.08,
        length=0.55,
        rgbaColor=[0.3, 0.3, 0.32, 1.0],
        physicsClientId=client,
    )
    pb.createMultiBody(
        baseMass=0.0,
        baseVisualShapeIndex=ped_vis,
        basePosition=[0.0, 0.0, -0.275 - 0.005],
        physicsClientId=client,
    )

    vertices, faces = phantom.skin_mesh_phantom()
    skin_vis = pb.createVisualShape(
        pb.GEOM_MESH,
        fileName=skin_mesh_file(vertices, faces),
        rgbaColor=[0.93, 0.76, 0.66, 1.0],
        physicsClientId=client,
    )
    pos, quat = pb_from_pose(phantom.T_base_phantom)
    body = pb.createMultiBody(
        baseMass=0.0,
        baseVisualShapeIndex=skin_vis,
        basePosition=pos,
        baseOrientation=quat,
        physicsClientId=client,
    )
    markers = {
        name: add_marker(client, _frame_on_skin(phantom, name), MARKER_IDS[name])
        for name in MARKER_IDS
    }
    robot = load_ur3(client, q0=q0)
    return WorldHandles(client=client, robot=robot, bed=bed, phantom=body, markers=markers)
