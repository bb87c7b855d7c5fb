"""Stage S1, initial positioning (Sec. 2.1, Algorithm 1 lines 6–19).

The three ArUco markers (navel, left and right nipple) are found in the RGB image, lifted to 3D
with the depth image and the calibrated ``T_base_camera``, and frame W is built from them
(Sec. 1.1). The search path runs from the navel to the nipple midpoint by linear interpolation in
the camera image plane; each waypoint's height comes from the point cloud, and every waypoint
carries the reference orientation q_r, so S2 starts from the demos' orientation. At each waypoint
the liver mask's image state ξ is tested against ξ_r by Eq. (1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import median_filter, uniform_filter1d

from learner.errors import LearnerError
from learner.frames import phantom_frame
from learner.image_state import image_state_error
from learner.manifold import matrix_from_quat
from learner.rig import RGBDFrame
from learner.scan.calibration import ARUCO_DICTIONARY, back_project, depth_at, detect_markers

FloatArray = NDArray[np.float64]

#: ArUco ids of the skin landmarks (the phantom's printed markers).
LANDMARK_IDS: dict[str, int] = {"navel": 0, "left_nipple": 1, "right_nipple": 2}


class MarkerNotFound(LearnerError):
    """A landmark marker is missing from the camera image (or has no valid depth)."""


class PathOffPhantom(LearnerError):
    """The planned search path leaves the phantom's surface (no depth, or bed height)."""


@dataclass(frozen=True)
class Landmarks:
    """The three landmarks in the base frame and in the image.

    Attributes:
        base: {name: (3,) position in the base frame}.
        pixels: {name: (2,) marker centre (u, v)}.
        T_base_W: (4, 4) frame W built from them (Sec. 1.1).
    """

    base: dict[str, FloatArray]
    pixels: dict[str, FloatArray]
    T_base_W: FloatArray


@dataclass(frozen=True)
class SearchPath:
    """The S1 search path (Sec. 2.1).

    Attributes:
        pixels: (M, 2) waypoints in the camera image.
        points_base: (M, 3) skin points under them in the base frame (smoothed heights).
        T_base_probe: (M, 4, 4) probe poses: the skin point with orientation q_r.
    """

    pixels: FloatArray
    points_base: FloatArray
    T_base_probe: FloatArray

    def __len__(self) -> int:
        return len(self.pixels)


def lift(frame: RGBDFrame, u: float, v: float, T_base_camera: np.ndarray) -> FloatArray:
    """(3,) base-frame point seen at pixel (u, v); NaN where the depth is invalid."""
    d = depth_at(np.asarray(frame.depth_m), u, v)
    p_cam = back_project(u, v, d, np.asarray(frame.K, dtype=float))
    return np.asarray(T_base_camera[:3, :3] @ p_cam + T_base_camera[:3, 3], dtype=float)


def find_landmarks(
    frame: RGBDFrame,
    T_base_camera: np.ndarray,
    *,
    ids: dict[str, int] | None = None,
    dictionary: int = ARUCO_DICTIONARY,
) -> Landmarks:
    """Detect the landmark markers, lift them to 3D and build frame W.

    Raises:
        MarkerNotFound: a marker is not detected or its depth is invalid.
    """
    ids = LANDMARK_IDS if ids is None else ids
    found = detect_markers(np.asarray(frame.rgb), dictionary=dictionary)
    missing = [name for name, i in ids.items() if i not in found]
    if missing:
        raise MarkerNotFound(
            f"marker(s) {', '.join(missing)} not found in the camera image "
            f"(saw ids {sorted(found)}): is the phantom in view and uncovered?"
        )
    pixels = {name: found[i].mean(axis=0) for name, i in ids.items()}
    base = {name: lift(frame, px[0], px[1], T_base_camera) for name, px in pixels.items()}
    bad = [name for name, p in base.items() if not np.all(np.isfinite(p))]
    if bad:
        raise MarkerNotFound(f"no valid depth at marker(s) {', '.join(bad)}")
    T_base_W = phantom_frame(base["navel"], base["left_nipple"], base["right_nipple"])
    return Landmarks(base=base, pixels=pixels, T_base_W=T_base_W)


def plan_search_path(
    frame: RGBDFrame,
    T_base_camera: np.ndarray,
    landmarks: Landmarks,
    R_W_probe: np.ndarray,
    *,
    spacing_m: float = 0.001,
    max_drop_m: float = 0.05,
    max_rise_m: float = 0.04,
    smooth: int = 9,
) -> SearchPath:
    """Waypoints from the navel to the nipple midpoint (Sec. 2.1).

    Linear interpolation of the marker pixels in the image plane; each waypoint's height from
    the depth image (median filtered, then smoothed along the path); orientation
    ``R_base_W · R_W_probe`` at every waypoint.

    Args:
        frame: RGB-D frame the landmarks were found in.
        T_base_camera: (4, 4) calibrated camera pose.
        landmarks: from :func:`find_landmarks`.
        R_W_probe: (3, 3) probe orientation in W (from q_r).
        spacing_m: approximate waypoint spacing on the skin.
        max_drop_m: a waypoint more than this below the navel is off the phantom.
        max_rise_m: a waypoint more than this above both ends is hidden by something (the arm)
            standing between the camera and the skin.
        smooth: moving-average length (waypoints) for the heights.

    Raises:
        PathOffPhantom: a waypoint has no depth or lies off the body.
    """
    start = landmarks.pixels["navel"]
    end = 0.5 * (landmarks.pixels["left_nipple"] + landmarks.pixels["right_nipple"])
    length_m = float(
        np.linalg.norm(
            0.5 * (landmarks.base["left_nipple"] + landmarks.base["right_nipple"])
            - landmarks.base["navel"]
        )
    )
    m = max(int(np.ceil(length_m / spacing_m)) + 1, 2)
    s = np.linspace(0.0, 1.0, m)[:, None]
    pixels = (1.0 - s) * start + s * end  # (M, 2)
    depth = median_filtered_near(np.asarray(frame.depth_m, dtype=float), pixels, size=5, reach=2)
    K = np.asarray(frame.K, dtype=float)
    points = np.empty((m, 3))
    for k, (u, v) in enumerate(pixels):
        d = depth_at(depth, u, v)
        if not np.isfinite(d):
            raise PathOffPhantom(
                f"search path waypoint {k} at pixel ({u:.0f}, {v:.0f}) has no depth"
            )
        points[k] = T_base_camera[:3, :3] @ back_project(u, v, d, K) + T_base_camera[:3, 3]
    z_navel = landmarks.base["navel"][2]
    low = np.nonzero(points[:, 2] < z_navel - max_drop_m)[0]
    if low.size:
        raise PathOffPhantom(
            f"search path waypoint {int(low[0])} lies {1e3 * (z_navel - points[low[0], 2]):.0f} "
            "mm below the navel: the path leaves the phantom"
        )
    z_top = max(points[0, 2], points[-1, 2])
    high = np.nonzero(points[:, 2] > z_top + max_rise_m)[0]
    if high.size:
        raise PathOffPhantom(
            f"search path waypoint {int(high[0])} lies {1e3 * (points[high[0], 2] - z_top):.0f} "
            "mm above the path's ends: something hides the skin from the camera (move the arm "
            "out of view)"
        )
    points[:, 2] = uniform_filter1d(points[:, 2], size=min(smooth, m), mode="nearest")
    R = landmarks.T_base_W[:3, :3] @ R_W_probe
    T = np.tile(np.eye(4), (m, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = points
    return SearchPath(pixels=pixels, points_base=points, T_base_probe=T)


def median_filtered_near(
    image: np.ndarray, pixels: np.ndarray, *, size: int, reach: int
) -> FloatArray:
    """`median_filter(image, size, mode="nearest")` where it is read, NaN elsewhere.

    The values within `reach` pixels of the (N, 2) (u, v) `pixels` are exactly those of the
    whole-image filter: the filter runs on a crop that extends `size // 2` pixels further (or to
    the image's edge, where "nearest" repeats the same pixels either way). A search path covers
    a few percent of the camera image, so this takes milliseconds instead of ~0.13 s, which
    kept the 20 Hz loop from its slot.
    """
    h, w = image.shape
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    out = np.full((h, w), np.nan)
    finite = px[np.all(np.isfinite(px), axis=1)]
    if not finite.size:
        return out
    pad = int(reach) + 1  # +1: depth_at rounds the pixel, floor/ceil bound the rounding
    u0, v0 = np.floor(finite.min(axis=0)).astype(int) - pad
    u1, v1 = np.ceil(finite.max(axis=0)).astype(int) + pad + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)  # the region read
    if u0 >= u1 or v0 >= v1:
        return out
    m = size // 2
    cu0, cv0, cu1, cv1 = max(u0 - m, 0), max(v0 - m, 0), min(u1 + m, w), min(v1 + m, h)
    filtered = median_filter(image[cv0:cv1, cu0:cu1], size=size, mode="nearest")
    out[v0:v1, u0:u1] = filtered[v0 - cv0 : v1 - cv0, u0 - cu0 : u1 - cu0]
    return out


def R_from_q(q_wxyz: np.ndarray) -> FloatArray:
    """(3, 3) rotation matrix of a wxyz quaternion."""
    return np.asarray(matrix_from_quat(np.asarray(q_wxyz, dtype=float)), dtype=float)


def switch_condition(
    xi: np.ndarray, xi_r: np.ndarray, *, e_c: float = 0.025, omega: np.ndarray | None = None
) -> tuple[bool, float]:
    """Eq. (1): ``e = ‖ξ - ξ_r‖_Ω ≤ e_c``; returns (switch, e)."""
    e = image_state_error(xi, xi_r, omega)
    return e <= e_c, e
