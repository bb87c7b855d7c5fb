"""Segmentation datasets on disk, ultrasound augmentation and synthetic test frames.

A dataset is a folder (by convention `<data>/datasets/seg/<name>/`) holding `dataset.json`
(what made it, how many frames) and shards `shard-0000.npz`, ... written with
`numpy.savez_compressed`: `images` uint8 (N, H, W), `masks` uint8 (N, H, W) in {0, 1} and
optional per-frame arrays (e.g. `has_liver`, `coupled`, `group`). The paper trains on 489
labelled B-mode frames resized to 256×256 (Sec. 3.1); ours are simulated with exact masks.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from learner.errors import LearnerError

__all__ = [
    "AugmentConfig",
    "SegData",
    "SegDatasetWriter",
    "augment",
    "load_dataset",
    "synthetic_frames",
]

DATASET_JSON = "dataset.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class SegData:
    """Frames and masks held in memory.

    Attributes:
        images: (N, H, W) uint8 B-mode frames.
        masks: (N, H, W) bool liver masks.
        extra: Per-frame arrays of length N (e.g. `group` for sweep ids).
        meta: What `dataset.json` says.
    """

    images: np.ndarray
    masks: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def subset(self, index: np.ndarray) -> SegData:
        """The frames at `index` (integer array)."""
        return SegData(
            self.images[index],
            self.masks[index],
            {k: v[index] for k, v in self.extra.items()},
            self.meta,
        )


class SegDatasetWriter:
    """Writes frames to a dataset folder in shards; `close()` writes `dataset.json`.

    Args:
        root: Dataset folder (created; must not already hold a dataset unless `overwrite`).
        meta: JSON-serialisable description stored in `dataset.json`.
        shard_size: Frames per shard.
        overwrite: Replace an existing dataset in `root`.
    """

    def __init__(
        self,
        root: Path,
        *,
        meta: dict[str, Any] | None = None,
        shard_size: int = 256,
        overwrite: bool = False,
    ) -> None:
        self.root = Path(root)
        if (self.root / DATASET_JSON).exists() and not overwrite:
            raise LearnerError(f"{self.root} already holds a dataset; pass overwrite to replace it")
        self.root.mkdir(parents=True, exist_ok=True)
        for old in self.root.glob("shard-*.npz"):
            old.unlink()
        self.meta = dict(meta or {})
        self.shard_size = shard_size
        self._images: list[np.ndarray] = []
        self._masks: list[np.ndarray] = []
        self._extra: dict[str, list[Any]] = {}
        self._shards: list[str] = []
        self.count = 0

    def add(self, image: np.ndarray, mask: np.ndarray, **extra: Any) -> None:
        """Append one frame: image uint8 (H, W), mask bool (H, W), scalar per-frame tags."""
        if image.dtype != np.uint8 or image.ndim != 2 or mask.shape != image.shape:
            raise LearnerError(
                f"a frame must be uint8 (H, W) with a mask of the same shape; got image "
                f"{image.dtype} {image.shape} and mask {mask.shape}"
            )
        self._images.append(image)
        self._masks.append(mask.astype(np.uint8))
        for key, value in extra.items():
            self._extra.setdefault(key, []).append(value)
        self.count += 1
        if len(self._images) >= self.shard_size:
            self._flush()

    def _flush(self) -> None:
        if not self._images:
            return
        name = f"shard-{len(self._shards):04d}.npz"
        arrays: dict[str, Any] = {k: np.asarray(v) for k, v in self._extra.items()}
        arrays["images"] = np.stack(self._images)
        arrays["masks"] = np.stack(self._masks)
        np.savez_compressed(self.root / name, **arrays)
        self._shards.append(name)
        self._images, self._masks, self._extra = [], [], {}

    def close(self) -> Path:
        """Write the last shard and `dataset.json`; returns the dataset folder."""
        self._flush()
        meta = {**self.meta, "format": FORMAT_VERSION, "count": self.count, "shards": self._shards}
        (self.root / DATASET_JSON).write_text(json.dumps(meta, indent=2))
        return self.root


def load_dataset(root: Path) -> SegData:
    """Read a dataset folder written by `SegDatasetWriter`.

    Raises:
        LearnerError: if the folder holds no dataset or a shard is unreadable.
    """
    root = Path(root)
    meta_path = root / DATASET_JSON
    if not meta_path.is_file():
        raise LearnerError(
            f"{root}: no segmentation dataset here (no {DATASET_JSON}); make one with "
            "`liverscan seg-dataset`"
        )
    meta = json.loads(meta_path.read_text())
    images: list[np.ndarray] = []
    masks: list[np.ndarray] = []
    extra: dict[str, list[np.ndarray]] = {}
    for name in meta.get("shards", []):
        try:
            with np.load(root / name) as npz:
                images.append(npz["images"])
                masks.append(npz["masks"].astype(bool))
                for key in npz.files:
                    if key not in ("images", "masks"):
                        extra.setdefault(key, []).append(npz[key])
        except (OSError, ValueError, KeyError) as exc:
            raise LearnerError(
                f"{root / name}: unreadable shard ({exc}); regenerate the dataset"
            ) from exc
    if not images:
        raise LearnerError(f"{root}: the dataset holds no frames")
    return SegData(
        np.concatenate(images),
        np.concatenate(masks),
        {k: np.concatenate(v) for k, v in extra.items()},
        meta,
    )


@dataclass(frozen=True)
class AugmentConfig:
    """Ultrasound-plausible augmentation (no flips: anatomy orientation matters).

    Attributes:
        gain_db: Overall gain change drawn from ±gain_db.
        attenuation: Extra depth attenuation per image height, drawn from ±attenuation
            (a multiplicative exp(-α·depth) ramp, like mis-set time-gain compensation).
        speckle: Std of a smoothed multiplicative log-normal speckle texture.
        gamma: Log-compression change, gamma drawn from [1 - gamma, 1 + gamma].
        shift_px: Largest translation in pixels (image and mask together).
    """

    gain_db: float = 4.0
    attenuation: float = 0.6
    speckle: float = 0.25
    gamma: float = 0.2
    shift_px: int = 12


def augment(
    image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, config: AugmentConfig
) -> tuple[np.ndarray, np.ndarray]:
    """One augmented copy of a frame: image uint8 (H, W), mask bool (H, W)."""
    h, w = image.shape
    img: np.ndarray = image.astype(np.float32) / 255.0
    img = img ** float(rng.uniform(1.0 - config.gamma, 1.0 + config.gamma))
    gain = 10.0 ** (rng.uniform(-config.gain_db, config.gain_db) / 20.0)
    alpha = rng.uniform(-config.attenuation, config.attenuation)
    depth = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
    img = img * gain * np.exp(-alpha * (depth - 0.5))
    if config.speckle > 0:
        coarse = rng.standard_normal((h // 4, w // 4)).astype(np.float32)
        noise = np.asarray(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR))
        img = img * np.exp(config.speckle * noise)
    out: np.ndarray = np.clip(img * 255.0, 0, 255).astype(np.uint8)
    m: np.ndarray = mask.astype(np.uint8)
    if config.shift_px > 0:
        dx, dy = rng.integers(-config.shift_px, config.shift_px + 1, size=2)
        M = np.array([[1, 0, dx], [0, 1, dy]], dtype=np.float32)
        out = np.asarray(cv2.warpAffine(out, M, (w, h), flags=cv2.INTER_NEAREST, borderValue=0))
        m = np.asarray(cv2.warpAffine(m, M, (w, h), flags=cv2.INTER_NEAREST, borderValue=0))
    return out, m.astype(bool)


def synthetic_frames(
    n: int, *, rng: np.random.Generator, size: int = 256, empty_fraction: float = 0.1
) -> SegData:
    """Simple sector B-mode-like frames with a bright textured ellipse as "liver".

    For tests and benchmarks that must not need the simulator: a convex-probe sector, speckle,
    depth attenuation, an ellipse of random pose and size brighter than the background (its
    mask is the ground truth), plus a darker vessel inside. A fraction of frames have no liver.
    """
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    apex_y = -0.25 * size
    r = np.hypot(xx - size / 2, yy - apex_y)
    ang = np.arctan2(xx - size / 2, yy - apex_y)
    sector = (np.abs(ang) < math.radians(32)) & (r > 0.3 * size) & (r < 1.22 * size)
    images = np.zeros((n, size, size), np.uint8)
    masks = np.zeros((n, size, size), bool)
    for i in range(n):
        speckle: np.ndarray = rng.rayleigh(0.5, (size, size)).astype(np.float32)
        speckle = cv2.GaussianBlur(speckle, (3, 3), 0.8)
        tissue = 0.35 * np.ones((size, size), np.float32)
        liver = np.zeros((size, size), bool)
        if rng.random() >= empty_fraction:
            cx, cy = rng.uniform(0.25, 0.75) * size, rng.uniform(0.35, 0.75) * size
            a, b = rng.uniform(0.15, 0.35) * size, rng.uniform(0.1, 0.22) * size
            th = rng.uniform(-0.6, 0.6)
            u = ((xx - cx) * math.cos(th) + (yy - cy) * math.sin(th)) / a
            v = (-(xx - cx) * math.sin(th) + (yy - cy) * math.cos(th)) / b
            liver = (u**2 + v**2 < 1.0) & sector
            tissue[liver] = 0.6
            vessel = ((xx - cx) ** 2 + (yy - cy) ** 2) < (0.2 * b) ** 2
            tissue[vessel & liver] = 0.08
        atten = np.exp(-1.2 * yy / size)
        img = np.clip(tissue * speckle * atten * 2.2, 0, 1) * sector
        images[i] = (img * 255).astype(np.uint8)
        masks[i] = liver
    has_liver = np.asarray(masks.any(axis=(1, 2)))
    return SegData(images, masks, {"has_liver": has_liver}, {"source": "synthetic"})
