"""RGB-D camera: markers visible at A and B, geometry consistent with the hidden camera pose."""

import cv2
import numpy as np
import pytest

from sim.camera import CameraConfig, intrinsics, point_cloud
from sim.phantom import MARKER_IDS
from sim.rig import SimRig


@pytest.fixture(scope="module", params=["A", "B"])
def rig_frame(request):
    rig = SimRig(request.param, seed=0, ultrasound=False)
    frame = rig.rgbd()
    yield rig, frame
    rig.close()


def test_camera_sees_all_three_markers(rig_frame):
    rig, frame = rig_frame
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
    )
    corners, ids, _ = detector.detectMarkers(frame.rgb)
    assert ids is not None
    assert sorted(ids.ravel().tolist()) == sorted(MARKER_IDS.values())
    # detected centres agree with the true marker positions projected through K and the pose
    T_camera_base = np.linalg.inv(rig.T_base_camera_truth)
    by_id = {int(i): c[0].mean(axis=0) for c, i in zip(corners, ids.ravel(), strict=True)}
    for name, p in rig.phantom.markers_base().items():
        pc = T_camera_base @ np.r_[p, 1.0]
        uv = (frame.K @ pc[:3])[:2] / pc[2]
        assert np.linalg.norm(by_id[MARKER_IDS[name]] - uv) < 2.0


def test_depth_and_point_cloud_match_the_skin(rig_frame):
    rig, frame = rig_frame
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
    assert np.isfinite(frame.depth_m).mean() > 0.6  # the bed fills most of the view
    pts, _ = point_cloud(frame.depth_m, frame.K, stride=4)
    pts_base = pts @ rig.T_base_camera_truth[:3, :3].T + rig.T_base_camera_truth[:3, 3]
    # points over the phantom midline lie on the skin (the mesh chords sit <= 2 mm below it)
    ph = rig.phantom
    xy_ph = (ph.T_phantom_base[:2, :2] @ pts_base[:, :2].T).T + ph.T_phantom_base[:2, 3]
    on_midline = (np.abs(xy_ph[:, 1]) < 0.04) & (xy_ph[:, 0] > -0.1) & (xy_ph[:, 0] < -0.02)
    assert on_midline.sum() > 50
    z_skin, _ = ph.skin_surface_base(pts_base[on_midline, :2])
    err = pts_base[on_midline, 2] - z_skin
    assert abs(np.median(err)) < 0.003
    assert np.percentile(np.abs(err), 90) < 0.008


def test_intrinsics_follow_the_field_of_view():
    K = intrinsics(CameraConfig())
    assert K[1, 1] == pytest.approx(240.0 / np.tan(np.radians(22.5)))
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)


def test_same_seed_same_frame_and_noise_present():
    a, b = SimRig("A", seed=3, ultrasound=False), SimRig("A", seed=3, ultrasound=False)
    try:
        fa, fb = a.rgbd(), b.rgbd()
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth_m, fb.depth_m)
        fa2 = a.rgbd()
        assert np.abs(fa2.rgb.astype(int) - fa.rgb).mean() > 0.5  # fresh colour noise per frame
    finally:
        a.close()
        b.close()
