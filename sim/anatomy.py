"""Procedural adult abdomen: tissue labels voxelised at 1 mm in the unit phantom frame.

The unit phantom frame is the phantom frame F of `sim.phantom` at patient scale 1: origin on the
bed top beneath the navel, x cranial, y patient's left, z anterior, metres. A scaled patient is
the same anatomy scaled about the origin (`Phantom` divides query points by the scale).

Two label volumes share one grid:

* the *fixed* volume holds what does not move with breathing: air outside the body, skin,
  subcutaneous fat (with septa), the abdominal wall muscles (rectus with striations, linea alba,
  sheaths), ribs, costal cartilage, sternum, xiphoid, spine and aorta; everywhere else it holds
  the sentinel `CAVITY`;
* the *organ* volume holds the contents of the body cavity, which breathing shifts: liver (right
  and left lobes, the left lobe under the xiphoid reaching across the midline), hepatic and portal
  veins, IVC, gallbladder, stomach, bowel loops with gas, heart and lung above the diaphragm.

Sizes follow standard adult values: xiphoid 0.17 m cranial of the navel, nipple line 0.27 m,
abdominal wall ≈ 2.5 cm in the epigastrium, left lobe anterior surface 2–4 cm under the skin and
5–7 cm thick (antero-posterior), aorta 2.2 cm wide in front of the spine.

Building both volumes takes a few seconds; they are cached in memory (per process) and on disk
under `$LIVERSCAN_CACHE` or `~/.cache/liverscan` (keyed by `ANATOMY_VERSION` and the grid), and
rebuilt whenever the cache is missing or unreadable.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import numpy as np

ANATOMY_VERSION = 12  # bump whenever the anatomy below changes: it keys the disk cache
CAVITY = 255  # sentinel in the fixed volume: "look up the organ volume here"


class Tissue(IntEnum):
    """Tissue labels of the phantom (uint8 values of every label volume and mask)."""

    AIR = 0  # outside the body (BACKGROUND)
    SKIN = 1
    FAT = 2  # subcutaneous and pre-peritoneal fat
    MUSCLE = 3  # rectus, obliques, intercostals, paraspinal
    FASCIA = 4  # fat septa, rectus sheaths, linea alba, perimysium, vessel walls
    LIVER = 5
    VESSEL = 6  # hepatic and portal veins, IVC
    GALLBLADDER = 7
    AORTA = 8
    BONE = 9  # ribs, sternum, vertebrae
    CARTILAGE = 10  # costal cartilage, xiphoid, intervertebral discs
    BOWEL_GAS = 11  # gas in stomach and bowel
    VISCERA = 12  # bowel wall, mesentery, stomach wall, heart muscle, retroperitoneum
    FLUID = 13  # bowel and stomach contents, heart chambers
    LUNG = 14  # aerated lung above the diaphragm

    BACKGROUND = 0  # alias of AIR


@dataclass(frozen=True)
class SkinShape:
    """Analytic skin: a superelliptic cylinder along x whose height grows cranially.

    The cross-section at x is `(|y|/W)^p + (z/H(x))^p = 1` with W the half width and H(x) the
    skin height at the midline, smoothly rising from the navel to the chest.
    """

    x_min_m: float = -0.16  # pubic end
    x_max_m: float = 0.36  # chest end
    half_width_m: float = 0.17
    height_navel_m: float = 0.19  # skin above the bed at the navel
    height_chest_m: float = 0.215
    exponent: float = 2.6  # > 2 flattens the anterior abdominal wall

    def midline_height(self, x: np.ndarray) -> np.ndarray:
        """H(x): skin height at the midline (unit frame, m)."""
        u = np.minimum(np.maximum(np.asarray(x, dtype=float) / 0.25, 0.0), 1.0)  # clip, cheaper
        return self.height_navel_m + (self.height_chest_m - self.height_navel_m) * u * u * (
            3 - 2 * u
        )

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Skin height z above (x, y) (unit frame, m); 0 outside the body."""
        x = np.asarray(x, dtype=float)
        r = np.minimum(np.abs(np.asarray(y, dtype=float)) / self.half_width_m, 1.0)  # >= 0
        profile = (1.0 - r**self.exponent) ** (1.0 / self.exponent)
        inside = (x >= self.x_min_m) & (x <= self.x_max_m)
        return np.where(inside, self.midline_height(x) * profile, 0.0)

    def depth(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Approximate distance below the skin (m, negative outside), first order in the level.

        Uses the superellipse level rho (1 on the skin): depth = (1 - rho) / |grad rho|.
        """
        p = self.exponent
        H = self.midline_height(x)
        a = np.abs(y) / self.half_width_m + 1e-9
        b = np.clip(z, 1e-9, None) / H
        rho = (a**p + b**p) ** (1.0 / p)
        g = rho ** (1.0 - p)
        gy = g * a ** (p - 1) / self.half_width_m
        gz = g * b ** (p - 1) / H
        return (1.0 - rho) / np.sqrt(gy * gy + gz * gz)


@dataclass(frozen=True)
class Grid:
    """A regular voxel grid: voxel (i, j, k) covers origin + [i, i+1) * spacing."""

    origin_m: tuple[float, float, float] = (-0.162, -0.176, -0.001)
    spacing_m: float = 0.001
    shape: tuple[int, int, int] = (524, 352, 232)

    def centres(self, axis: int) -> np.ndarray:
        """Voxel centre coordinates along one axis."""
        return self.origin_m[axis] + (np.arange(self.shape[axis]) + 0.5) * self.spacing_m

    def flat_index(self, points: np.ndarray) -> np.ndarray:
        """Flat voxel index of (N, 3) points, clamped to the grid (its border voxels are AIR)."""
        return self.flat_index_axes(points[..., 0], points[..., 1], points[..., 2])

    def flat_index_axes(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Flat voxel index of points given by coordinate arrays of one shape (faster)."""
        nx, ny, nz = self.shape
        ox, oy, oz = self.origin_m
        inv = 1.0 / self.spacing_m
        i = np.clip((x - ox) * inv, 0, nx - 1).astype(np.int32)
        j = np.clip((y - oy) * inv, 0, ny - 1).astype(np.int32)
        k = np.clip((z - oz) * inv, 0, nz - 1).astype(np.int32)
        i *= ny * nz
        j *= nz
        i += j
        i += k
        return i


# ---- landmarks of the unit phantom (m) -----------------------------------------------------
XIPHOID_X_M = 0.17  # xiphoid tip, cranial of the navel
XIPHISTERNAL_X_M = 0.20
NIPPLE_X_M = 0.27
NIPPLE_Y_M = 0.10
AORTA_Y_M, AORTA_Z_M, AORTA_R_M = 0.015, 0.092, 0.011
SPINE_Z_M, SPINE_R_M = 0.056, 0.021
# The left-lobe longitudinal standard plane: sagittal, through the left lobe and the aorta just
# left of the midline, probe face centre below the xiphoid, beam tilted cranially under it.
STANDARD_PLANE_X_M = 0.155  # probe face centre (skin contact), unit frame
STANDARD_PLANE_Y_M = 0.02
STANDARD_PLANE_TILT_DEG = 10.0  # beam tilted towards the head about the probe's elevation axis


def fat_thickness(x: np.ndarray, y: np.ndarray, sh: SkinShape) -> np.ndarray:
    """Subcutaneous fat thickness (m): ≈1 cm in the epigastrium, thicker caudally and laterally."""
    lower = np.clip((0.12 - x) / 0.25, 0.0, 1.0)
    return 0.0095 + 0.009 * lower + 0.006 * (np.abs(y) / sh.half_width_m) ** 2


def muscle_thickness(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Abdominal wall muscle thickness (m): rectus ≈ 9 mm beside the midline, obliques ≈ 12 mm."""
    ay = np.abs(y)
    rectus = 0.0095 - 0.002 * np.clip((x - 0.12) / 0.1, 0.0, 1.0)
    oblique = 0.012
    w = np.clip((ay - 0.07) / 0.015, 0.0, 1.0)
    return rectus * (1 - w) + oblique * w


def wall_thickness(x: np.ndarray, y: np.ndarray, sh: SkinShape) -> np.ndarray:
    """Skin + fat + muscle + pre-peritoneal fat (m) where there are no ribs."""
    return 0.002 + fat_thickness(x, y, sh) + muscle_thickness(x, y) + 0.002


# Ribs 5..10: x of the rib centreline at the mid-clavicular (phi = 0.5 rad) and mid-axillary
# (phi = pi/2) lines; phi is the angle around the body cross-section from the midline.
_RIB_X_MCL = (0.285, 0.25, 0.215, 0.182, 0.15, 0.12)
_RIB_X_MAL = (0.235, 0.198, 0.162, 0.128, 0.094, 0.062)
_RIB_JOIN_PHI = (0.09, 0.09, 0.09, 0.24, 0.36, 0.46)  # where each rib's medial end stops
_RIB_CARTILAGE_PHI = (0.33, 0.36, 0.42, 0.55, 0.6, 0.65)  # bony part lateral of this


def _rib_centre_x(k: int, phi: np.ndarray) -> np.ndarray:
    """x of rib k's centreline at cross-section angle phi (unit frame)."""
    x_mcl, x_mal = _RIB_X_MCL[k], _RIB_X_MAL[k]
    lateral = x_mcl + (x_mal - x_mcl) * (phi - 0.5) / (np.pi / 2 - 0.5)
    if k < 3:
        medial = x_mcl + 0.03 * (0.5 - phi)
    else:  # the lower cartilages rise to join the rib above: the costal arch
        above = _rib_centre_x(k - 1, np.asarray(_RIB_JOIN_PHI[k]))
        slope = (float(above) - x_mcl) / (0.5 - _RIB_JOIN_PHI[k])
        medial = x_mcl + slope * (0.5 - phi)
    return np.where(phi >= 0.5, lateral, medial)


def _smooth_noise(shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std Gaussian-filtered white noise."""
    from scipy.ndimage import gaussian_filter

    n = gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma, mode="wrap")
    return (n / (n.std() + 1e-12)).astype(np.float32)


def build_fixed(grid: Grid, sh: SkinShape) -> np.ndarray:
    """The fixed (non-breathing) label volume: wall, bones, aorta; CAVITY elsewhere in the body."""
    rng = np.random.default_rng(20260614)
    nx, ny, nz = grid.shape
    xs, ys, zs = grid.centres(0), grid.centres(1), grid.centres(2)
    vol = np.zeros(grid.shape, dtype=np.uint8)
    # Fat septa: thin sheets where a smooth 3D noise field crosses zero (tissue-fixed, periodic).
    septa_field = _smooth_noise((64, 64, 32), 2.2, rng)
    Y, Z = np.meshgrid(ys, zs, indexing="ij")  # (ny, nz)
    phi = np.arctan2(np.abs(Y) / sh.half_width_m, Z / sh.midline_height(np.asarray(0.1)))
    jj = np.arange(ny)[:, None] % 64
    kk = np.arange(nz)[None, :] % 32
    striation_jitter = _smooth_noise((nx, ny), 6.0, rng) * 0.0012
    for i, x in enumerate(xs):
        X = np.full_like(Y, x)
        if not (sh.x_min_m <= x <= sh.x_max_m):
            continue
        D = sh.depth(X, Y, Z)
        inside = (D > 0) & (Z > 0)
        f = fat_thickness(X, Y, sh)
        m = muscle_thickness(X, Y)
        sl = np.full(Y.shape, CAVITY, dtype=np.uint8)
        d_fat = 0.002 + f
        d_mus = d_fat + m
        sl[D < d_mus + 0.002] = Tissue.FAT  # pre-peritoneal fat under the muscles
        mus = (D >= d_fat) & (D < d_mus)
        sl[mus] = Tissue.MUSCLE
        # perimysium: echogenic striations parallel to the skin, ~3 mm apart
        u = (D - d_fat + striation_jitter[i][:, None]) / 0.003
        stri = mus & ((u - np.floor(u)) < 0.28) & (D > d_fat + 0.0015) & (D < d_mus - 0.0015)
        sl[stri] = Tissue.FASCIA
        sheath = (np.abs(D - d_fat) < 0.0006) | (np.abs(D - d_mus) < 0.0007)
        sl[sheath] = Tissue.FASCIA
        sl[mus & (np.abs(Y) < 0.003)] = Tissue.FASCIA  # linea alba
        fat = (D >= 0.002) & (D < d_fat)
        sl[fat] = Tissue.FAT
        sep = septa_field[i % 64][jj, kk]
        sl[fat & (np.abs(sep) < 0.035) & (D > 0.0035)] = Tissue.FASCIA
        sl[D < 0.002] = Tissue.SKIN
        # ribs, costal cartilage and intercostal muscle
        d_rib = d_mus + 0.004
        for k in range(len(_RIB_X_MCL)):
            cx = _rib_centre_x(k, phi)
            present = phi >= _RIB_JOIN_PHI[k]
            bone = phi >= _RIB_CARTILAGE_PHI[k]
            a = np.where(bone, 0.0065, 0.0075)
            b = np.where(bone, 0.0042, 0.0050)
            r = ((x - cx) / a) ** 2 + ((D - d_rib) / b) ** 2
            rib = present & (r < 1.0) & inside
            sl[rib & bone] = Tissue.BONE
            sl[rib & ~bone] = Tissue.CARTILAGE
        lowest = _rib_centre_x(len(_RIB_X_MCL) - 1, phi)
        in_cage = (x > np.minimum(lowest, 1.0) - 0.007) & (phi >= _RIB_JOIN_PHI[-1])
        in_cage |= (x > XIPHISTERNAL_X_M - 0.01) & (np.abs(Y) < 0.06)
        ic = in_cage & (D >= d_mus) & (D < d_rib + 0.006) & (sl == CAVITY)
        sl[ic | (in_cage & (D >= d_mus) & (D < d_rib + 0.006) & (sl == Tissue.FAT))] = Tissue.MUSCLE
        # sternum and xiphoid
        if x >= XIPHOID_X_M:
            is_bone = x >= XIPHISTERNAL_X_M
            half_w = 0.016 if is_bone else 0.011 * (0.4 + 0.6 * (x - XIPHOID_X_M) / 0.03)
            th = 0.010 if is_bone else 0.005
            st = (np.abs(Y) < half_w) & (D > d_fat + 0.001) & (D < d_fat + 0.001 + th)
            sl[st] = Tissue.BONE if is_bone else Tissue.CARTILAGE
        # spine: vertebral bodies with discs, posterior elements; paraspinal muscle
        body = (Y / 0.024) ** 2 + ((Z - SPINE_Z_M) / 0.019) ** 2 < 1.0
        disc = ((x + 0.01) % 0.034) < 0.008
        sl[body] = Tissue.CARTILAGE if disc else Tissue.BONE
        post = (np.abs(Y) < 0.03) & (Z < SPINE_Z_M - 0.015) & (Z > 0.012)
        sl[post & (np.abs(Y) < 0.006)] = Tissue.BONE
        sl[(Z < 0.04) & (np.abs(Y) < 0.07) & ~body & (sl == CAVITY)] = Tissue.MUSCLE
        # aorta in front of the spine, left of the midline
        if -0.02 <= x <= 0.30:
            sl[((Y - AORTA_Y_M) ** 2 + (Z - AORTA_Z_M) ** 2) < AORTA_R_M**2] = Tissue.AORTA
        sl[~inside] = Tissue.AIR
        vol[i] = sl
    return vol


def _paint_ellipsoid(
    vol: np.ndarray,
    grid: Grid,
    centre: tuple[float, float, float],
    axes: tuple[float, float, float],
    label: int,
) -> None:
    """Set `label` inside an axis-aligned ellipsoid."""
    sl, coords = _bbox(grid, np.asarray(centre) - axes, np.asarray(centre) + axes)
    if sl is None:
        return
    X, Y, Z = coords
    inside = ((X - centre[0]) / axes[0]) ** 2 + ((Y - centre[1]) / axes[1]) ** 2 + (
        (Z - centre[2]) / axes[2]
    ) ** 2 < 1.0
    vol[sl][inside] = label  # basic slicing: a view into vol


def _bbox(
    grid: Grid, lo: np.ndarray, hi: np.ndarray
) -> tuple[tuple[slice, slice, slice] | None, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Index slices of the voxels within [lo, hi] and their centre coordinates."""
    idx = []
    cs = []
    for a in range(3):
        c = grid.centres(a)
        i0 = int(np.searchsorted(c, lo[a]))
        i1 = int(np.searchsorted(c, hi[a]))
        if i1 <= i0:
            empty = np.zeros((0, 0, 0))
            return None, (empty, empty, empty)
        idx.append(slice(i0, i1))
        cs.append(c[i0:i1])
    X, Y, Z = np.meshgrid(*cs, indexing="ij", sparse=True)
    return (idx[0], idx[1], idx[2]), (X, Y, Z)


def _paint_capsule(
    vol: np.ndarray,
    grid: Grid,
    p0: tuple[float, float, float],
    p1: tuple[float, float, float],
    r0: float,
    r1: float,
    label: int,
    *,
    wall_m: float = 0.0,
    wall_label: int = Tissue.FASCIA,
    within: tuple[int, ...] | None = None,
) -> None:
    """Paint a tapered tube from p0 (radius r0) to p1 (radius r1), with an optional wall."""
    a, b = np.asarray(p0), np.asarray(p1)
    rmax = max(r0, r1) + wall_m
    sl, (X, Y, Z) = _bbox(grid, np.minimum(a, b) - rmax, np.maximum(a, b) + rmax)
    if sl is None:
        return
    ab = b - a
    L2 = float(ab @ ab)
    t = np.clip(((X - a[0]) * ab[0] + (Y - a[1]) * ab[1] + (Z - a[2]) * ab[2]) / L2, 0.0, 1.0)
    d2 = (X - a[0] - t * ab[0]) ** 2 + (Y - a[1] - t * ab[1]) ** 2 + (Z - a[2] - t * ab[2]) ** 2
    r = r0 + (r1 - r0) * t
    block = vol[sl]
    ok = np.ones(block.shape, dtype=bool) if within is None else np.isin(block, within)
    if wall_m > 0:
        block[ok & (d2 < (r + wall_m) ** 2) & (block != label)] = wall_label
    block[ok & (d2 < r**2)] = label
    vol[sl] = block


def below_diaphragm(X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Inside the diaphragm dome (abdomen side); higher on the right, lower under the heart."""
    ax = np.interp(Y, [-0.03, 0.03, 0.1], [0.20, 0.158, 0.13])
    return ((X - 0.08) / ax) ** 2 + ((Z - 0.10) / 0.13) ** 2 + ((Y + 0.04) / 0.30) ** 2 < 1.0


def liver_inside(X: np.ndarray, Y: np.ndarray, Z: np.ndarray, sh: SkinShape) -> np.ndarray:
    """Liver occupancy (unit frame): right lobe and the left lobe across the midline.

    The anterior surface lies under the abdominal wall; the inferior surface slopes back from a
    sharp inferior edge; the superior surface follows the diaphragm dome; the left lobe is limited
    to T(y) ≈ 6 cm antero-posterior thickness left of the midline, thinning to its lateral tip.
    """
    z_ant = sh.height(X, Y) - wall_thickness(X, Y, sh)
    x_inf = np.interp(
        Y,
        [-0.17, -0.10, -0.04, 0.0, 0.03, 0.07, 0.11],
        [0.12, 0.072, 0.085, 0.104, 0.112, 0.13, 0.16],
    )
    slope = np.interp(Y, [-0.17, -0.05, -0.02, 0.01], [0.42, 0.5, 0.9, 1.15])
    below_edge = (X - x_inf) > slope * (z_ant - Z)
    dome = below_diaphragm(X, Y, Z)
    T = np.interp(
        Y, [-0.17, -0.06, -0.025, 0.0, 0.03, 0.07, 0.11], [0.2, 0.2, 0.1, 0.067, 0.06, 0.035, 0.004]
    )
    thick = Z > z_ant - T
    return below_edge & dome & thick & (Z > 0.035) & (Z < z_ant + 0.004) & (Y < 0.115)


def build_organs(grid: Grid, sh: SkinShape) -> np.ndarray:
    """The organ (breathing) label volume: cavity contents at end-expiration."""
    rng = np.random.default_rng(20260615)
    vol = np.full(grid.shape, Tissue.VISCERA, dtype=np.uint8)
    # mesentery and collapsed bowel: heterogeneous, with hypoechoic fluid-filled patches
    noise = _smooth_noise((128, 128, 64), 2.0, rng)
    ii = np.arange(grid.shape[0]) % 128
    jj = np.arange(grid.shape[1]) % 128
    kk = np.arange(grid.shape[2]) % 64
    for i in range(grid.shape[0]):
        vol[i][noise[ii[i]][jj][:, kk] > 1.5] = Tissue.FLUID
    # lung above the diaphragm dome (the dome also bounds the liver), heart on the left dome
    sl, (X, Y, Z) = _bbox(grid, np.array([0.14, -0.18, 0.0]), np.array([0.37, 0.18, 0.24]))
    assert sl is not None
    dome = below_diaphragm(X, Y, Z)
    block = vol[sl]
    block[np.broadcast_to(~dome, block.shape)] = Tissue.LUNG
    heart = ((X - 0.30) / 0.075) ** 2 + ((Y - 0.03) / 0.07) ** 2 + ((Z - 0.125) / 0.055) ** 2
    block[(heart < 1.0) & ~dome] = Tissue.VISCERA
    block[(heart < 0.45) & ~dome] = Tissue.FLUID
    vol[sl] = block
    # bowel: transverse colon below the liver edge, small-bowel loops, with gas anteriorly
    for t in np.linspace(0.0, 1.0, 14):
        y = -0.13 + 0.26 * t
        x = 0.08 - 0.02 * np.sin(np.pi * t) + 0.004 * rng.standard_normal()
        c = (x, y, 0.135)
        _paint_ellipsoid(vol, grid, c, (0.022, 0.016, 0.021), Tissue.VISCERA)
        _paint_ellipsoid(vol, grid, c, (0.018, 0.012, 0.017), Tissue.FLUID)
        _paint_ellipsoid(vol, grid, (x, y, 0.145), (0.016, 0.011, 0.009), Tissue.BOWEL_GAS)
    for _ in range(34):
        c = (
            float(rng.uniform(-0.14, 0.06)),
            float(rng.uniform(-0.13, 0.13)),
            float(rng.uniform(0.07, 0.155)),
        )
        r = float(rng.uniform(0.011, 0.017))
        _paint_ellipsoid(vol, grid, c, (r, r * 0.9, r * 0.8), Tissue.VISCERA)
        _paint_ellipsoid(vol, grid, c, (r - 0.003, r * 0.9 - 0.003, r * 0.8 - 0.003), Tissue.FLUID)
        if rng.uniform() < 0.55:
            g = (c[0], c[1], c[2] + 0.35 * r)
            _paint_ellipsoid(vol, grid, g, (r - 0.004, r * 0.9 - 0.004, 0.4 * r), Tissue.BOWEL_GAS)
    # stomach behind and left of the left lobe, gas in its anterior part
    st_c, st_a = (0.165, 0.09, 0.112), (0.065, 0.045, 0.045)
    _paint_ellipsoid(vol, grid, st_c, st_a, Tissue.VISCERA)
    _paint_ellipsoid(vol, grid, st_c, (0.06, 0.04, 0.04), Tissue.FLUID)
    _paint_ellipsoid(vol, grid, (0.165, 0.09, 0.142), (0.05, 0.032, 0.012), Tissue.BOWEL_GAS)
    # liver
    sl, (X, Y, Z) = _bbox(grid, np.array([0.05, -0.175, 0.02]), np.array([0.31, 0.13, 0.23]))
    assert sl is not None
    liv = liver_inside(X, Y, Z, sh)
    block = vol[sl]
    block[liv] = Tissue.LIVER
    vol[sl] = block
    inliver = (Tissue.LIVER,)
    # IVC behind the liver, hepatic veins converging on it
    _paint_capsule(
        vol, grid, (-0.02, -0.022, 0.092), (0.26, -0.022, 0.098), 0.010, 0.012, Tissue.VESSEL
    )
    hv0 = (0.245, -0.02, 0.102)
    for end, r0, r1 in (
        ((0.19, 0.045, 0.152), 0.0055, 0.0022),  # left hepatic vein, into the left lobe
        ((0.16, -0.035, 0.17), 0.006, 0.0025),  # middle
        ((0.17, -0.12, 0.14), 0.0065, 0.0028),  # right
    ):
        _paint_capsule(
            vol, grid, hv0, end, r0, r1, Tissue.VESSEL, within=(Tissue.LIVER, Tissue.VESSEL)
        )
    # portal vein: main trunk to the porta hepatis, right and left branches with echogenic walls
    ph = (0.125, -0.05, 0.112)
    segments = (
        ((0.07, -0.025, 0.10), ph, 0.0068, 0.0068),
        (ph, (0.155, -0.10, 0.112), 0.0055, 0.0045),
        ((0.155, -0.10, 0.112), (0.20, -0.13, 0.14), 0.0042, 0.0022),
        ((0.155, -0.10, 0.112), (0.12, -0.135, 0.10), 0.0040, 0.0022),
        (ph, (0.13, 0.005, 0.122), 0.0048, 0.0042),  # left portal vein, transverse part
        ((0.13, 0.005, 0.122), (0.118, 0.022, 0.158), 0.0042, 0.0035),  # umbilical part
        ((0.118, 0.022, 0.158), (0.16, 0.055, 0.16), 0.0030, 0.0018),  # segment 2/3 branches
        ((0.118, 0.022, 0.158), (0.12, 0.06, 0.15), 0.0028, 0.0016),
        ((0.13, 0.005, 0.122), (0.175, 0.03, 0.13), 0.0028, 0.0016),
    )
    for k, (a, b, r0, r1) in enumerate(segments):
        within = None if k == 0 else (*inliver, Tissue.VESSEL, Tissue.FASCIA)
        _paint_capsule(vol, grid, a, b, r0, r1, Tissue.VESSEL, wall_m=0.0012, within=within)
    # peripheral branches: short tapered tubes scattered through the parenchyma, portal ones
    # (bright walls) and hepatic-venous ones (no walls)
    for _ in range(700):
        pa = np.array([rng.uniform(0.09, 0.27), rng.uniform(-0.16, 0.09), rng.uniform(0.05, 0.19)])
        d = rng.standard_normal(3)
        pb = pa + 0.03 * rng.uniform(0.6, 1.3) * d / np.linalg.norm(d)
        r = float(rng.uniform(0.0015, 0.0034))
        wall = 0.0008 if rng.uniform() < 0.5 else 0.0
        _paint_capsule(
            vol,
            grid,
            (float(pa[0]), float(pa[1]), float(pa[2])),
            (float(pb[0]), float(pb[1]), float(pb[2])),
            r,
            0.6 * r,
            Tissue.VESSEL,
            wall_m=wall,
            within=(*inliver, Tissue.VESSEL, Tissue.FASCIA),
        )
    # gallbladder in its fossa under the right lobe, fundus at the inferior edge
    gb_c, gb_a = (0.098, -0.062, 0.128), (0.036, 0.015, 0.016)
    _paint_ellipsoid(
        vol, grid, gb_c, (gb_a[0] + 0.0015, gb_a[1] + 0.0015, gb_a[2] + 0.0015), Tissue.FASCIA
    )
    _paint_ellipsoid(vol, grid, gb_c, gb_a, Tissue.GALLBLADDER)
    return vol


def _cache_dir() -> Path:
    root = os.environ.get("LIVERSCAN_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "liverscan"


def _cache_key(grid: Grid, sh: SkinShape) -> str:
    text = repr((ANATOMY_VERSION, grid, sh))
    return hashlib.sha1(text.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Anatomy:
    """Both label volumes of the unit phantom on one grid."""

    grid: Grid
    skin: SkinShape
    fixed: np.ndarray  # (nx, ny, nz) uint8, CAVITY where the organ volume applies
    organs: np.ndarray  # (nx, ny, nz) uint8

    def sample(
        self, points: np.ndarray, organ_shift_m: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Labels of (N, 3) unit-frame points and whether each lies in a moving organ.

        Args:
            points: (N, 3) unit-frame points.
            organ_shift_m: (3,) displacement of the cavity contents (breathing); None for rest.

        Returns:
            labels (N,) uint8 and moving (N,) bool (True where the organ volume answered).
        """
        return self.sample_axes(points[:, 0], points[:, 1], points[:, 2], organ_shift_m)

    def sample_axes(
        self,
        x: np.ndarray,
        y: np.ndarray,
        z: np.ndarray,
        organ_shift_m: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """`sample` for points given as coordinate arrays of one shape."""
        flat = self.grid.flat_index_axes(x, y, z)
        fixed = self.fixed.reshape(-1)[flat]
        moving = fixed == CAVITY
        if organ_shift_m is not None and np.any(organ_shift_m):
            sx, sy, sz = organ_shift_m
            flat = self.grid.flat_index_axes(x - sx, y - sy, z - sz)
        organ = self.organs.reshape(-1)[flat]
        return np.where(moving, organ, fixed), moving


def build_anatomy(grid: Grid | None = None, sh: SkinShape | None = None) -> Anatomy:
    """Voxelise the anatomy (a few seconds); no caching."""
    grid = grid or Grid()
    sh = sh or SkinShape()
    return Anatomy(grid, sh, build_fixed(grid, sh), build_organs(grid, sh))


def load_anatomy(grid: Grid | None = None, sh: SkinShape | None = None) -> Anatomy:
    """The anatomy, from the per-process cache, the disk cache, or built (and then cached)."""
    return _load_cached(grid or Grid(), sh or SkinShape())


def clear_anatomy_cache() -> None:
    """Forget the in-process copies (the disk cache stays)."""
    _load_cached.cache_clear()


@functools.lru_cache(maxsize=2)
def _load_cached(grid: Grid, sh: SkinShape) -> Anatomy:
    path = _cache_dir() / f"anatomy-v{ANATOMY_VERSION}-{_cache_key(grid, sh)}.npz"
    try:
        with np.load(path) as data:
            fixed, organs = data["fixed"], data["organs"]
        if fixed.shape == grid.shape and organs.shape == grid.shape:
            return Anatomy(grid, sh, fixed, organs)
    except (OSError, KeyError, ValueError):
        pass
    anatomy = build_anatomy(grid, sh)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, fixed=anatomy.fixed, organs=anatomy.organs)
        os.replace(tmp, path)
        for old in path.parent.glob("anatomy-v*.npz"):
            if old.name != path.name and not old.name.startswith(f"anatomy-v{ANATOMY_VERSION}-"):
                old.unlink(missing_ok=True)  # superseded versions
    except OSError:
        pass  # a read-only home still works, only slower
    return anatomy
