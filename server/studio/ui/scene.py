"""The shared 3D scene: UR3 (same URDF and meshes as the simulator), phantom, markers, frame W,
camera, the live B-mode fan under the probe, the force arrow and the S1 / enBIP paths.

Scene frame = the robot base frame. All updates come from the UI thread (`update`), never from
the sim thread, so a slow browser cannot delay a tick.
"""

from __future__ import annotations

import functools
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import viser

from learner.rotations import quat_from_matrix
from server.studio.ui.us_view import FanGeometry, fan_geometry, fan_rgba

SKIN_RGB = (232, 190, 160)
SEARCH_RGB = (0, 150, 170)  # S1 search path and waypoints
PREDICTED_RGB = (200, 40, 160)  # enBIP predicted future probe path
MEMBER_RGB = (235, 170, 220)  # its ensemble members: pale, reads as a translucent band
SPREAD_SPHERES = 6  # spheres of radius sigma along the predicted path
BED_RGB = (70, 90, 110)
FORCE_N_PER_M = 100.0  # force arrow length scale: 10 N -> 0.1 m


@functools.cache
def _urdf_path() -> Path:
    from sim.ur3 import ur3_urdf_text

    folder = Path(tempfile.mkdtemp(prefix="liverscan_view_"))
    path = folder / "ur3_probe.urdf"
    path.write_text(ur3_urdf_text())
    return path


def load_ur3_model() -> Any:
    """The UR3 + F/T sensor + probe as a `yourdfpy.URDF` with visual meshes (the sim's URDF)."""
    import yourdfpy

    return yourdfpy.URDF.load(
        str(_urdf_path()),
        build_collision_scene_graph=False,
        load_collision_meshes=False,
    )


def wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion wxyz of a (3, 3) rotation; NaN for a matrix with NaN (nothing drawn)."""
    m = np.asarray(R, dtype=float)
    if not np.all(np.isfinite(m)):
        return np.full(4, np.nan)
    return quat_from_matrix(m, check=False)


# The fan image lies in the probe's x-z plane. viser draws an image's first row at local -y and
# its first column at local -x: so local x = probe x (lateral), local y = probe z (depth, rows
# grow into the body), local z = x × y = -probe y. Columns of R are those axes in P.
R_PROBE_IMAGE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class StudioScene:
    """Scene nodes shared by every browser.

    Args:
        server: the viser server.
    """

    def __init__(self, server: viser.ViserServer) -> None:
        from viser.extras import ViserUrdf

        self.server = server
        self.fan: FanGeometry = fan_geometry()
        scene = server.scene
        scene.set_up_direction("+z")
        # Plain lights instead of the image-based environment: software WebGL (no GPU) renders
        # about twice as fast without it, and the ultrasound view waits for those renders.
        scene.configure_environment_map(None)
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        scene.add_light_ambient("/lights/ambient", intensity=0.9)
        scene.add_light_directional(
            "/lights/key", intensity=1.6, position=(1.0, -1.0, 2.0), cast_shadow=False
        )
        # URDF root = base_link; the UR controller base frame is base_link turned by pi about z
        self._robot_root = scene.add_frame(
            "/ur3", show_axes=False, wxyz=wxyz_from_matrix(_rz(math.pi))
        )
        self.urdf = ViserUrdf(server, load_ur3_model(), root_node_name="/ur3")
        self._pedestal = scene.add_cylinder(
            "/pedestal", radius=0.07, height=0.25, color=(60, 60, 66), position=(0, 0, -0.125)
        )
        self.probe = scene.add_frame("/probe", show_axes=True, axes_length=0.05, axes_radius=0.002)
        self.fan_image = scene.add_image(
            "/probe/fan",
            np.zeros((8, 8, 4), np.uint8),
            render_width=self.fan.width_m,
            render_height=self.fan.depth_m,
            format="png",
            position=(0.0, 0.0, self.fan.top_m + self.fan.depth_m / 2),
            wxyz=wxyz_from_matrix(R_PROBE_IMAGE),
            cast_shadow=False,
            receive_shadow=False,
        )
        self._last_force = 0.0
        self.force_arrow = scene.add_arrows(
            "/probe/force",
            np.zeros((1, 2, 3)),
            (230, 60, 40),
            shaft_radius=0.004,
            head_radius=0.009,
            head_length=0.02,
        )
        self._phantom_nodes: list[Any] = []
        self._path_nodes: dict[str, list[Any]] = {}  # each path's chunks (`extend_path`)
        self._path_drawn: dict[str, tuple[int, np.ndarray]] = {}  # points drawn, the first one
        self.plan_nodes: dict[str, Any] = {}  # S1 search path, enBIP prediction (see set_plan)
        self._plan_waypoints: np.ndarray | None = None
        self._last_q: np.ndarray | None = None

    # ---- static geometry -------------------------------------------------------------------
    def set_phantom(self, rig: Any) -> None:
        """(Re)draw the phantom, its markers, frame W and the camera for the rig's placement."""
        for node in reversed(self._phantom_nodes):  # children before their parents
            node.remove()
        self._phantom_nodes = []
        phantom = getattr(rig, "phantom", None)
        if phantom is None:
            return
        scene = self.server.scene
        T = np.asarray(phantom.T_base_phantom)
        root = scene.add_frame(
            "/phantom", show_axes=False, wxyz=wxyz_from_matrix(T[:3, :3]), position=T[:3, 3]
        )
        self._phantom_nodes.append(root)
        vertices, faces = phantom.skin_mesh_phantom()
        self._phantom_nodes.append(
            scene.add_mesh_simple(
                "/phantom/skin", vertices, faces, color=SKIN_RGB, side="double", opacity=0.6
            )
        )
        self._phantom_nodes.append(
            scene.add_box(
                "/phantom/bed",
                color=BED_RGB,
                dimensions=(1.0, 0.6, 0.02),
                position=(0.1, 0.0, -0.011),
            )
        )
        markers = phantom.markers_base()
        for name, p in markers.items():
            self._phantom_nodes.append(
                scene.add_box(
                    f"/markers/{name}",
                    color=(20, 20, 20),
                    dimensions=(0.04, 0.04, 0.002),
                    position=np.asarray(p),
                )
            )
            self._phantom_nodes.append(
                scene.add_label(
                    f"/markers/{name}/label", name.replace("_", " "), position=(0.0, 0.0, 0.03)
                )
            )
        try:
            from learner.frames import phantom_frame

            T_W = phantom_frame(markers["navel"], markers["left_nipple"], markers["right_nipple"])
            self._phantom_nodes.append(
                scene.add_frame(
                    "/frame_W",
                    axes_length=0.08,
                    axes_radius=0.003,
                    wxyz=wxyz_from_matrix(T_W[:3, :3]),
                    position=T_W[:3, 3],
                )
            )
        except Exception:  # W needs all three markers; the scene is fine without it
            pass
        T_cam = _camera_pose(rig)
        if T_cam is not None:
            self._phantom_nodes.append(
                scene.add_camera_frustum(
                    "/camera",
                    fov=math.radians(60),
                    aspect=4 / 3,
                    scale=0.05,
                    thickness=0.004,
                    color=(40, 40, 200),
                    wxyz=wxyz_from_matrix(T_cam[:3, :3]),
                    position=T_cam[:3, 3],
                )
            )

    # ---- live state ------------------------------------------------------------------------
    def update(self, obs: Any, *, mask: np.ndarray | None = None, fan: bool = True) -> None:
        """Move the arm, probe, fan and force arrow to an observation, as one atomic update
        (the browser renders once for all of it)."""
        q = np.asarray(obs.joint_positions, dtype=float)
        T = np.asarray(obs.T_base_probe, dtype=float)
        force = float(np.asarray(obs.wrench_filtered, dtype=float)[2])
        with self.server.atomic():
            if self._last_q is None or np.max(np.abs(q - self._last_q)) > 1e-4:
                self.urdf.update_cfg(q)
                self._last_q = q.copy()
                self.probe.wxyz = wxyz_from_matrix(T[:3, :3])
                self.probe.position = T[:3, 3]
            if abs(force - self._last_force) > 0.5:  # the skin pushes back along -z of P
                self._last_force = force
                self.force_arrow.visible = force > 0.5
                self.force_arrow.points = np.array(
                    [[[0.0, 0.0, 0.0], [0.0, 0.0, -force / FORCE_N_PER_M]]]
                )
            if fan:
                self.fan_image.image = fan_rgba(np.asarray(obs.ultrasound), mask)

    def extend_path(
        self, key: str, points: np.ndarray | None, *, color: tuple[int, int, int]
    ) -> None:
        """Draw the polyline `key` (the commanded S1 or S2 probe path) through (N, 3) `points`,
        sending only what is new since the last call: each call adds one node with the new
        segments. A whole redraw went to every browser once a second, ~4000 points at the end
        of a scan. Points that do not start where the drawn ones did (a new scan) redraw it;
        None or fewer than two points clear it."""
        pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=float)
        chunks = self._path_nodes.setdefault(key, [])
        drawn, first = self._path_drawn.get(key, (0, None))
        if len(pts) < max(drawn, 2) or first is None or not np.array_equal(pts[0], first):
            for node in chunks:
                node.remove()
            chunks.clear()
            drawn = 0
        if len(pts) < 2:
            self._path_drawn.pop(key, None)
            return
        if len(pts) > drawn:
            new = pts[max(drawn - 1, 0) :]  # from the last point drawn: the line stays joined
            chunks.append(
                self.server.scene.add_line_segments(
                    f"/paths/{key}/{len(chunks)}", _segments(new), color, thickness=0.003
                )
            )
        self._path_drawn[key] = (len(pts), pts[0].copy())

    def set_plan(self, plan: Any) -> None:
        """Draw a `server.studio.plan.ScanPlan`: the S1 search path (polyline + waypoint dots)
        and enBIP's predicted future probe path (line), its ensemble members (pale lines) and
        spheres of radius σ along it. Parts the plan does not have are hidden."""
        scene = self.server.scene
        nodes = self.plan_nodes
        waypoints = plan.waypoints_m
        if waypoints is None or len(waypoints) < 2:
            for key in ("s1_search", "s1_waypoints"):
                if key in nodes:
                    nodes[key].visible = False
            self._plan_waypoints = None
        elif self._plan_waypoints is None or not np.array_equal(waypoints, self._plan_waypoints):
            pts = np.asarray(waypoints, dtype=float)
            for key in ("s1_search", "s1_waypoints"):
                old = nodes.pop(key, None)
                if old is not None:
                    old.remove()
            nodes["s1_search"] = scene.add_line_segments(
                "/plan/s1_search", _segments(pts), SEARCH_RGB, thickness=0.002
            )
            nodes["s1_waypoints"] = scene.add_point_cloud(
                "/plan/s1_waypoints",
                pts,
                SEARCH_RGB,
                point_size=0.004,
                point_shape="circle",
                precision="float32",
            )
            self._plan_waypoints = np.array(waypoints, dtype=float)
        future = plan.future
        keys = ["enbip_mean", "enbip_members", "enbip_spread"]
        if future is None:
            for key in keys:
                if key in nodes:
                    nodes[key].visible = False
            return
        members = np.asarray(future.members_m, dtype=float)  # (M, K, 3)
        member_segs = np.concatenate([_segments(m) for m in members], axis=0)
        mean_segs = _segments(np.asarray(future.mean_m, dtype=float))
        # the number of members and points is fixed for a scan: update the handles in place
        if "enbip_mean" in nodes and nodes["enbip_members"].points.shape == member_segs.shape:
            nodes["enbip_mean"].points = mean_segs
            nodes["enbip_members"].points = member_segs
        else:
            for key in ("enbip_mean", "enbip_members"):
                old = nodes.pop(key, None)
                if old is not None:
                    old.remove()
            nodes["enbip_mean"] = scene.add_line_segments(
                "/plan/enbip_mean", mean_segs, PREDICTED_RGB, thickness=0.003
            )
            nodes["enbip_members"] = scene.add_line_segments(
                "/plan/enbip_members", member_segs, MEMBER_RGB, thickness=0.001
            )
        nodes["enbip_mean"].visible = True
        nodes["enbip_members"].visible = True
        at = np.linspace(0, len(future.mean_m) - 1, SPREAD_SPHERES).round().astype(int)
        centres = np.asarray(future.mean_m, dtype=float)[at]
        radii = np.maximum(np.asarray(future.std_m, dtype=float)[at], 1e-4)
        if "enbip_spread" not in nodes:  # one node for every sphere: two messages per update
            vertices, faces = _unit_icosphere()
            nodes["enbip_spread"] = scene.add_batched_meshes_simple(
                "/plan/enbip_spread",
                vertices,
                faces,
                batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (SPREAD_SPHERES, 1)),
                batched_positions=centres,
                batched_scales=radii,
                batched_colors=PREDICTED_RGB,
                opacity=0.18,
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
        node = nodes["enbip_spread"]
        node.batched_positions = centres
        node.batched_scales = radii
        node.visible = True


@functools.cache
def _unit_icosphere() -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and faces (F, 3) of a radius-1 icosphere (two subdivisions)."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int32)


def _segments(points: np.ndarray) -> np.ndarray:
    """(N, 3) polyline -> (N-1, 2, 3) line segments."""
    return np.stack([points[:-1], points[1:]], axis=1)


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _camera_pose(rig: Any) -> np.ndarray | None:
    """The true camera pose, when the rig exposes it (display only; never used for control)."""
    for owner in (rig, getattr(rig, "camera", None)):
        for name in ("T_base_camera_truth", "T_base_camera"):
            value = getattr(owner, name, None) if owner is not None else None
            if value is not None:
                value = value() if callable(value) else value
                arr = np.asarray(value, dtype=float)
                if arr.shape == (4, 4):
                    return arr
    return None
