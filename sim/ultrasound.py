"""Simulated B-mode ultrasound of a convex abdominal probe, with the ground-truth liver mask.

Pipeline per frame, all on the polar grid of `n_lines` beam lines × `n_samples`
depth samples, then one scan conversion with maps precomputed once:

1. geometry: the beam lines fan out from the convex face (radius ≈ 50 mm) of the probe; each
   line's face point is pressed some depth below the skin surface, which gives its acoustic
   coupling (none when the face does not touch, full from `full_coupling_m` of indentation);
   the superficial tissue is pushed ahead of the face (compression decaying with depth), so the
   bright skin line always sits at the face;
2. tissue: labels (and tissue-fixed coordinates, breathing included) sampled from the phantom;
3. echo: per-tissue backscatter times a tissue-fixed complex random field (speckle that moves
   with the anatomy), specular reflection at impedance steps, cumulative two-way transmission
   (attenuation per tissue and reflection losses: shadows behind bone and gas, enhancement behind
   fluid), reverberation behind gas, PSF blur of the complex echo, the receiver's noise (a new
   band-limited complex field every frame, added after the coupling: an uncoupled line shows
   only it), envelope, time-gain compensation, log compression;
4. scan conversion (`cv2.remap`) to a 256 × 256 image.

The ground-truth liver mask is what an annotator outlines: the liver the image shows (within
`VISIBLE_DB` of normal liver brightness, so not the liver hidden in a rib or gas shadow or on
an uncoupled line), with the vessels it encloses (a liver region, as in the paper's Fig. 5).

Image convention: row 0 is the face centre (the skin), rows increase with depth along z_P;
columns increase with +x_P (the array direction); square pixels of `UltrasoundSim.mm_per_px`,
the fan apex lies `radius_m` above row 0 on the centre column. Pixels outside the fan are 0.

Receiver noise: a real scanner's image is never constant, even with the probe in the air: the
receiver's thermal noise, amplified by the same TGC as the echoes, shows as faint speckle at
depth that changes from frame to frame (`ProbeConfig.receiver_noise`, 0 for none). Where there
is tissue it is a fraction of a grey level on average (far below the echoes, visible only in
deep anechoic regions); off the skin it is the whole image: black down to ~11 cm, a faint
flicker below. It is drawn from the simulator's seed and the frame's time, so a seed still
reproduces every frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from sim.anatomy import Tissue
from sim.errors import SimError
from sim.phantom import Phantom

__all__ = ["TISSUE_ACOUSTICS", "ProbeConfig", "UltrasoundFrame", "UltrasoundSim"]


@dataclass(frozen=True)
class ProbeConfig:
    """Convex abdominal probe and display settings (≈3.5 MHz, 60° sector, 16 cm depth)."""

    radius_m: float = 0.05
    sector_deg: float = 60.0
    depth_m: float = 0.16
    frequency_mhz: float = 3.5
    n_lines: int = 128
    n_samples: int = 256
    image_px: int = 256
    dynamic_range_db: float = 45.0
    liver_grey: float = 140.0  # mean grey level of liver parenchyma at the focus
    tgc_db_per_cm_mhz: float = 0.5  # time-gain compensation (two-way, per cm of depth and MHz)
    full_coupling_m: float = 0.0015  # indentation for full coupling of a beam line
    min_coupling_m: float = 0.0002  # below this the line is dark
    compression_decay_m: float = 0.02  # how deep the pushed-in skin displacement reaches
    psf_lateral_lines: float = 0.9  # PSF sigma in lines
    psf_axial_samples: float = 0.8  # PSF sigma in samples
    speckle_cell_m: float = 0.00045
    # RMS envelope of the receiver's noise before the TGC, relative to the liver's echo (-82 dB;
    # the TGC's 56 dB at full depth bring it to -26 dB there, at the grey level ~0 of display)
    receiver_noise: float = 8e-5


@dataclass(frozen=True)
class TissueAcoustics:
    """Backscatter (amplitude, liver = 1), attenuation (dB/cm/MHz) and impedance (MRayl)."""

    echo: float
    atten: float
    impedance: float


TISSUE_ACOUSTICS: dict[Tissue, TissueAcoustics] = {
    Tissue.AIR: TissueAcoustics(0.0, 40.0, 0.0004),
    Tissue.SKIN: TissueAcoustics(4.5, 1.0, 1.99),
    Tissue.FAT: TissueAcoustics(0.12, 0.6, 1.38),
    Tissue.MUSCLE: TissueAcoustics(0.42, 1.1, 1.70),
    Tissue.FASCIA: TissueAcoustics(3.5, 1.0, 1.60),
    Tissue.LIVER: TissueAcoustics(1.0, 0.5, 1.65),
    Tissue.VESSEL: TissueAcoustics(0.012, 0.18, 1.61),
    Tissue.GALLBLADDER: TissueAcoustics(0.006, 0.05, 1.55),
    Tissue.AORTA: TissueAcoustics(0.012, 0.18, 1.61),
    Tissue.BONE: TissueAcoustics(10.0, 15.0, 7.8),
    Tissue.CARTILAGE: TissueAcoustics(0.12, 1.6, 1.85),
    Tissue.BOWEL_GAS: TissueAcoustics(12.0, 40.0, 0.0004),
    Tissue.VISCERA: TissueAcoustics(2.6, 0.6, 1.52),
    Tissue.FLUID: TissueAcoustics(0.05, 0.05, 1.52),
    Tissue.LUNG: TissueAcoustics(10.0, 40.0, 0.0004),
}
_SPECULAR_GAIN = 30.0  # amplitude of a unit-reflectance interface, relative to liver = 1
_CAPSULE_ECHO = 3.0  # extra specular amplitude of the liver capsule
VISIBLE_DB = 20.0  # the ground-truth mask: liver shown within this of its normal brightness
# vessel lumens and walls: inside the liver they belong to the organ an annotator outlines
_INTRAHEPATIC = np.zeros(16, dtype=bool)
_INTRAHEPATIC[[Tissue.VESSEL, Tissue.FASCIA]] = True
_VISIBLE_AMPLITUDE = float(10 ** (-VISIBLE_DB / 20))


#: Receiver noise fields stored per simulator; each frame shows one of them, shifted.
NOISE_FIELDS = 8
_NOISE_STREAM = 0x4E015E  # the noise's own random stream beside the speckle's


def _lut(attr: str) -> np.ndarray:
    lut = np.zeros(256, dtype=np.float32)
    for t, a in TISSUE_ACOUSTICS.items():
        lut[int(t)] = getattr(a, attr)
    return lut


def _fill_enclosed(region: np.ndarray, fillable: np.ndarray) -> np.ndarray:
    """`region` (L, S) plus each hole in it (a 4-connected component of the rest that does
    not reach the grid's border) made of `fillable` cells only."""
    if not fillable.any():
        return region
    n, comp = cv2.connectedComponents((~region).view(np.uint8), connectivity=4)
    if n <= 1:
        return region
    grid = comp
    fill = np.bincount(grid[~fillable], minlength=n) == 0  # no cell that may not be filled
    fill[grid[0]] = fill[grid[-1]] = fill[grid[:, 0]] = fill[grid[:, -1]] = False
    fill[0] = False  # label 0: the region itself
    return region | fill[grid]


@dataclass(frozen=True)
class UltrasoundFrame:
    """One B-mode frame and its ground truth."""

    image: np.ndarray  # (256, 256) uint8, 0 outside the fan; uncoupled lines: receiver noise
    liver_mask: np.ndarray  # (256, 256) bool, the visible liver (with its vessels) in the fan
    coupled_fraction: float  # fraction of beam lines with acoustic contact, in [0, 1]
    coupling: np.ndarray = field(repr=False)  # (n_lines,) per-line coupling in [0, 1]
    polar: np.ndarray = field(repr=False)  # (n_lines, n_samples) uint8 before scan conversion


class UltrasoundSim:
    """B-mode frames of a phantom for any probe pose.

    Args:
        phantom: the phantom to image.
        config: probe and display settings.
        seed: seed of the tissue-fixed speckle field and of the receiver's noise (same seed
            and time → same frame).
    """

    def __init__(
        self, phantom: Phantom, *, config: ProbeConfig | None = None, seed: int = 0
    ) -> None:
        self.phantom = phantom
        self.config = cfg = config or ProbeConfig()
        if cfg.n_lines < 8 or cfg.n_samples < 16 or cfg.image_px < 16:
            raise SimError("ProbeConfig: need n_lines >= 8, n_samples >= 16, image_px >= 16")
        half = math.radians(cfg.sector_deg) / 2
        self.theta = np.linspace(-half, half, cfg.n_lines)
        self.depth_m = np.linspace(0.0, cfg.depth_m, cfg.n_samples)
        self.dr_m = cfg.depth_m / (cfg.n_samples - 1)
        R = cfg.radius_m
        self._dir_p = np.stack(
            [np.sin(self.theta), np.zeros_like(self.theta), np.cos(self.theta)], axis=1
        )  # (L, 3) beam directions in P
        self._face_p = R * self._dir_p - np.array([0.0, 0.0, R])  # (L, 3) face points in P
        # compression profile (displacement of the tissue ahead of the face, per unit indentation)
        self._push = np.exp(-self.depth_m / cfg.compression_decay_m)  # (S,)
        self._sample_idx = np.arange(cfg.n_samples)[None, :]
        # luts
        self._echo = _lut("echo")
        self._atten_np = _lut("atten") * np.float32(
            2.0 * cfg.frequency_mhz * self.dr_m * 100.0 * math.log(10) / 20.0
        )  # two-way amplitude attenuation per sample, nepers
        self._Z = _lut("impedance")
        gas = np.zeros(256, dtype=bool)
        gas[[Tissue.BOWEL_GAS, Tissue.LUNG, Tissue.AIR]] = True
        self._gas = gas
        # per (previous, current) label pair: specular amplitude and the loss in nepers
        n_t = 16
        Zc, Zp = self._Z[:n_t][None, :], self._Z[:n_t][:, None]
        refl = ((Zc - Zp) / (Zc + Zp + 1e-6)) ** 2  # intensity reflectance at the step
        spec = _SPECULAR_GAIN * np.sqrt(refl)
        # the liver capsule (Glisson's): a bright line wherever the liver meets non-vessel tissue
        others = [t for t in range(n_t) if t not in (Tissue.LIVER, Tissue.VESSEL)]
        spec[Tissue.LIVER, others] += _CAPSULE_ECHO
        spec[others, Tissue.LIVER] += _CAPSULE_ECHO
        self._pair_spec = spec.astype(np.float32).reshape(-1)
        self._pair_loss = (
            (self._atten_np[:n_t][None, :] - np.log(np.maximum(1.0 - refl, 1e-6)))
            .astype(np.float32)
            .reshape(-1)
        )
        # reverberation ("dirty shadow") profile behind gas, by samples after the gas
        after = np.arange(cfg.n_samples) * self.dr_m
        rev = 0.5 * np.exp(-after / 0.015) * (0.6 + 0.4 * np.cos(after * 700.0))
        rev[0] = 0.0
        self._rev_profile = np.append(rev, 0.0).astype(np.float32)
        d_cm = self.depth_m * 100
        tgc_db = 2 * cfg.tgc_db_per_cm_mhz * cfg.frequency_mhz * d_cm
        focus = 1.0 + 0.25 * np.exp(-(((self.depth_m - 0.07) / 0.05) ** 2))
        self._tgc = (10 ** (tgc_db / 20) * focus).astype(np.float32)  # (S,)
        self._inv_tgc = (1.0 / self._tgc)[None, :]
        # speckle: a stored tissue-fixed complex Gaussian field on a periodic grid
        rng = np.random.default_rng(seed)
        self._seed = int(seed) % (1 << 63)
        self._speckle_bits = (7, 7, 6)  # a (128, 128, 64) periodic field: index by bit masks
        n = 1 << sum(self._speckle_bits)
        self._speckle_re = rng.standard_normal(n).astype(np.float32)
        self._speckle_im = rng.standard_normal(n).astype(np.float32)
        # normalise so that blurred unit-echo speckle has unit RMS envelope
        probe = rng.standard_normal((cfg.n_lines, cfg.n_samples)).astype(np.float32)
        self._blur_gain = float(1.0 / (np.sqrt(2.0) * self._blur(probe).std()))
        if cfg.receiver_noise > 0:
            self._build_noise_bank(np.random.default_rng([seed, _NOISE_STREAM]))
        # log compression: echo amplitude 1 (liver) maps to `liver_grey`
        self._top_db = cfg.dynamic_range_db * (1.0 - cfg.liver_grey / 255.0)
        self._build_scan_conversion()

    # ---- geometry ------------------------------------------------------------------------
    @property
    def mm_per_px(self) -> float:
        """Size of one (square) image pixel in mm."""
        return self._px_m * 1e3

    def _build_scan_conversion(self) -> None:
        cfg = self.config
        R, D = cfg.radius_m, cfg.depth_m
        half = math.radians(cfg.sector_deg) / 2
        width = 2 * (R + D) * math.sin(half)
        self._px_m = px = max(width, D) / cfg.image_px
        cols = (np.arange(cfg.image_px) + 0.5 - cfg.image_px / 2) * px
        rows = (np.arange(cfg.image_px) + 0.5) * px
        X, Z = np.meshgrid(cols, rows)  # (H, W): lateral x_P, depth z_P below the face centre
        rho = np.hypot(X, Z + R)
        th = np.arctan2(X, Z + R)
        line = (th + half) / (2 * half) * (cfg.n_lines - 1)
        samp = (rho - R) / self.dr_m
        inside = (line >= 0) & (line <= cfg.n_lines - 1) & (samp >= 0) & (samp <= cfg.n_samples - 1)
        map_x = np.where(inside, samp, -10).astype(np.float32)
        map_y = np.where(inside, line, -10).astype(np.float32)
        self._map1, self._map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        li = np.clip(np.rint(line), 0, cfg.n_lines - 1).astype(np.int64)
        si = np.clip(np.rint(samp), 0, cfg.n_samples - 1).astype(np.int64)
        self._nearest = (li * cfg.n_samples + si).reshape(-1)  # (H*W,) polar flat index
        self._inside = inside  # (H, W) bool: within the fan

    def _blur(self, a: np.ndarray) -> np.ndarray:
        cfg = self.config
        return cv2.GaussianBlur(
            a,
            (0, 0),
            sigmaX=cfg.psf_axial_samples,
            sigmaY=cfg.psf_lateral_lines,
            borderType=cv2.BORDER_REPLICATE,
        )

    def _check_pose(self, T_base_probe: np.ndarray) -> np.ndarray:
        T = np.asarray(T_base_probe, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise SimError(f"T_base_probe must be a finite (4, 4) matrix, got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-4:
            raise SimError("T_base_probe rotation is not orthonormal")
        return T

    def _polar_geometry(
        self, T_base_probe: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Coupling (L,), indentation (L,), effective depths (L, S), face and beam directions."""
        cfg = self.config
        T = self._check_pose(T_base_probe)
        R, t = T[:3, :3], T[:3, 3]
        face = self._face_p @ R.T + t  # (L, 3) base
        dirs = self._dir_p @ R.T  # (L, 3) base
        ph = self.phantom
        face_ph = face @ ph.T_phantom_base[:3, :3].T + ph.T_phantom_base[:3, 3]
        h = ph.skin_height_phantom(face_ph[:, 0], face_ph[:, 1])
        indent = np.where(h > 0, h - face_ph[:, 2], -1.0)  # vertical indentation of each line
        coupling = np.clip(
            (indent - cfg.min_coupling_m) / (cfg.full_coupling_m - cfg.min_coupling_m), 0.0, 1.0
        )
        dz_ph = dirs @ ph.T_phantom_base[:3, :3].T  # beam direction in the phantom frame
        # along the beam; 1 mm short of the undeformed skin so the first sample is in the skin
        along = np.clip(indent - 0.001, 0.0, None) / np.maximum(-dz_ph[:, 2], 0.3)
        d_eff = self.depth_m[None, :] - along[:, None] * self._push[None, :]  # (L, S)
        return coupling, indent, d_eff, face, dirs

    def coupling_and_points(
        self, T_base_probe: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-line coupling, indentation and the base-frame tissue points of the polar grid.

        Returns:
            coupling (L,) in [0, 1], indentation_m (L,), points_base (L, S, 3).
        """
        coupling, indent, d_eff, face, dirs = self._polar_geometry(T_base_probe)
        return coupling, indent, face[:, None, :] + d_eff[..., None] * dirs[:, None, :]

    def pixel_points_base(self, T_base_probe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Base-frame tissue point shown at each pixel (nearest polar sample) and the fan mask.

        Returns:
            points (H, W, 3) and inside (H, W) bool; the liver mask of `frame` is the part of
            `labels_at_base(points) == LIVER` on coupled fan pixels that the image shows, plus
            the vessels it encloses.
        """
        _, _, pts = self.coupling_and_points(T_base_probe)
        n = self.config.image_px
        return pts.reshape(-1, 3)[self._nearest].reshape(n, n, 3), self._inside.copy()

    # ---- imaging ---------------------------------------------------------------------------
    def _polar_labels(
        self, T_base_probe: np.ndarray, t_s: float
    ) -> tuple[np.ndarray, np.ndarray | None, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
        """Coupling (L,), labels (L, S) and tissue coordinates; None, None when uncoupled."""
        coupling, _, d_eff, face, dirs = self._polar_geometry(T_base_probe)
        if not np.any(coupling > 0):
            return coupling, None, None
        # the polar grid straight in the unit phantom frame (the same points as
        # `coupling_and_points`, one transform fewer)
        ph = self.phantom
        face_u = ph.unit_from_base(face)
        dirs_u = dirs @ (ph.T_phantom_base[:3, :3].T / ph.scale)
        x, y, z = (face_u[:, a, None] + d_eff * dirs_u[:, a, None] for a in range(3))  # (L, S)
        lab, tissue = ph.sample_unit_axes(x, y, z, t_s)
        return coupling, lab, tissue

    def _transmission(self, lab: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gel-filled labels, label pairs and the two-way transmission reaching each sample."""
        # coupling gel: air between the face and the (voxelised) skin reads as skin
        lead = self._sample_idx < np.argmax(lab != Tissue.AIR, axis=1)[:, None]
        lab = np.where(lead, np.uint8(Tissue.SKIN), lab)
        # transmission: attenuation and reflection losses accumulated along each line
        lab16 = np.minimum(lab, 15).astype(np.intp)
        prev = np.concatenate([lab16[:, :1], lab16[:, :-1]], axis=1)
        pair = prev * 16 + lab16
        loss = self._pair_loss[pair]
        cum = np.cumsum(loss, axis=1, dtype=np.float32)
        cum -= loss  # loss up to (not including) each sample
        return lab16, pair, np.exp(-cum)

    def _scan_mask(self, lab16: np.ndarray, coupling: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """The visible liver: the liver displayed within `VISIBLE_DB` of normal liver brightness.

        Liver hidden in a rib or gas shadow, or on a line too weakly coupled to show anything,
        is not in the mask: an annotator marks the liver that the image shows. Vessels (lumen
        and wall) enclosed by that liver are in it, as in a sonographer's outline of the organ
        (the paper's annotated masks, Fig. 5): the mask is the liver region, not its
        parenchyma; the gallbladder, or a shadow, enclosed by liver stays out.
        """
        n_px = self.config.image_px
        level = (self._echo[Tissue.LIVER] * trans) * self._tgc[None, :]
        level *= (coupling**2).astype(np.float32)[:, None]
        shown = level >= _VISIBLE_AMPLITUDE
        liver_polar = _fill_enclosed((lab16 == Tissue.LIVER) & shown, _INTRAHEPATIC[lab16] & shown)
        return liver_polar.reshape(-1)[self._nearest].reshape(n_px, n_px) & self._inside

    def liver_mask(self, T_base_probe: np.ndarray, *, t_s: float = 0.0) -> np.ndarray:
        """(256, 256) bool ground-truth liver mask alone: `frame(...).liver_mask`, faster."""
        coupling, lab, _ = self._polar_labels(T_base_probe, t_s)
        if lab is None:
            return np.zeros((self.config.image_px,) * 2, dtype=bool)
        lab16, _, trans = self._transmission(lab)
        return self._scan_mask(lab16, coupling, trans)

    def _build_noise_bank(self, rng: np.random.Generator) -> None:
        """`NOISE_FIELDS` band-limited complex noise fields (the receiver's, before the TGC),
        each stored twice over in both directions so that any cyclic shift of it is a view."""
        cfg = self.config
        L, S = cfg.n_lines, cfg.n_samples
        z = rng.standard_normal((NOISE_FIELDS, 2, L, S), dtype=np.float32)
        z *= np.float32(cfg.receiver_noise * self._blur_gain)
        for f in z.reshape(-1, L, S):  # blurred periodically: the middle of 3 × 3 copies
            f[...] = self._blur(np.tile(f, (3, 3)))[L : 2 * L, S : 2 * S]
        self._noise_bank = np.tile(z, (1, 1, 2, 2))  # (K, 2, 2L, 2S)

    def _receiver_noise(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The receiver's complex noise (L, S) of the frame at time `t_s`: one stored field,
        cyclically shifted, picked by the seed and the time (the same frame for the same time,
        another for every other), so that a frame costs no fresh draw of L·S normals."""
        cfg = self.config
        L, S = cfg.n_lines, cfg.n_samples
        key = round(float(t_s) * 1e4) % (1 << 63)
        k, dl, ds = np.random.default_rng([self._seed, _NOISE_STREAM, key]).integers(
            (NOISE_FIELDS, L, S)
        )
        field = self._noise_bank[k, :, dl : dl + L, ds : ds + S]
        return field[0], field[1]

    def _display(self, env: np.ndarray) -> np.ndarray:
        """Log compression of an envelope (L, S) after the TGC to grey levels (in place)."""
        cfg = self.config
        np.maximum(env, 1e-6, out=env)
        db = np.log10(env)
        db *= np.float32(20.0 * 255.0 / cfg.dynamic_range_db)
        db += np.float32(255.0 * (1.0 - self._top_db / cfg.dynamic_range_db))
        return np.clip(db, 0, 255).astype(np.uint8)

    def frame(self, T_base_probe: np.ndarray, *, t_s: float = 0.0) -> UltrasoundFrame:
        """Image the phantom with the probe at `T_base_probe` at time `t_s`.

        Raises:
            SimError: for a malformed pose.
        """
        cfg = self.config
        L, S = cfg.n_lines, cfg.n_samples
        coupling, lab_or_none, tissue = self._polar_labels(T_base_probe, t_s)
        n_px = cfg.image_px
        if lab_or_none is None or tissue is None:
            none = np.zeros((n_px, n_px), dtype=bool)
            if cfg.receiver_noise <= 0:
                black = np.zeros((n_px, n_px), dtype=np.uint8)
                return UltrasoundFrame(black, none, 0.0, coupling, np.zeros((L, S), np.uint8))
            # no line coupled: the image is the receiver's noise alone
            env: np.ndarray = cv2.magnitude(*self._receiver_noise(t_s))
            env *= self._tgc[None, :]
            polar = self._display(env)
            image = cv2.remap(polar, self._map1, self._map2, cv2.INTER_LINEAR, borderValue=0)
            return UltrasoundFrame(image, none, 0.0, coupling, polar)
        lab16, pair, trans = self._transmission(lab_or_none)
        tx, ty, tz = tissue
        # tissue-fixed speckle: a stored complex Gaussian field at the tissue coordinates
        bx, by, bz = self._speckle_bits
        inv = 1.0 / cfg.speckle_cell_m
        flat = (tx * inv).astype(np.int64) & ((1 << bx) - 1)
        flat <<= by + bz
        flat |= ((ty * inv).astype(np.int64) & ((1 << by) - 1)) << bz
        flat |= (tz * inv).astype(np.int64) & ((1 << bz) - 1)
        g_re = self._speckle_re[flat]
        g_im = self._speckle_im[flat]
        amp = self._echo[lab16] * trans
        spec = self._pair_spec[pair] * trans
        # reverberation behind the first gas on each line
        is_gas = self._gas[lab16]
        first = np.where(is_gas.any(axis=1), is_gas.argmax(axis=1), S)
        k = np.clip(self._sample_idx - first[:, None], 0, S)
        # reverberation is given as displayed (after TGC), relative to liver = 1
        rev = self._rev_profile[k]
        rev *= self._inv_tgc
        amp += rev
        amp *= self._blur_gain
        c_re = amp * g_re + spec * self._blur_gain
        c_im = amp * g_im
        e_re = self._blur(c_re)
        e_im = self._blur(c_im)
        if cfg.receiver_noise > 0:
            # the receiver's noise adds to the coupled echo (an uncoupled line shows it alone)
            c2 = (coupling**2).astype(np.float32)[:, None]
            n_re, n_im = self._receiver_noise(t_s)
            e_re *= c2
            e_im *= c2
            e_re += n_re
            e_im += n_im
            env = np.asarray(cv2.magnitude(e_re, e_im), dtype=np.float32)
            env *= self._tgc[None, :]
        else:
            env = cv2.magnitude(e_re, e_im).astype(np.float32)
            env *= self._tgc[None, :]
            env *= (coupling**2).astype(np.float32)[:, None]
        polar = self._display(env)
        image = cv2.remap(polar, self._map1, self._map2, cv2.INTER_LINEAR, borderValue=0)
        mask = self._scan_mask(lab16, coupling, trans)
        return UltrasoundFrame(image, mask, float(np.mean(coupling)), coupling, polar)
