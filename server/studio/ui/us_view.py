"""How a B-mode frame is shown: the panel view with the liver mask overlaid, and the RGBA fan
drawn in place under the probe."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

MASK_RGB = np.array([40, 220, 90], dtype=np.float32)
MASK_ALPHA = 0.35


@dataclass(frozen=True)
class FanGeometry:
    """Where the 256x256 frame lies in the probe frame P (x lateral, z into the body).

    The image spans `width_m` along probe x, centred, and `depth_m` along probe z starting at
    `top_m` (negative: the image's first row lies behind the face, at the sector apex).
    """

    width_m: float = 0.226
    depth_m: float = 0.21
    top_m: float = -0.05


def fan_geometry() -> FanGeometry:
    """The fan geometry of the simulator's probe (`sim.ultrasound.ProbeConfig` scan conversion:
    square pixels, the image spanning 2 (R + D) sin(sector / 2) from the face centre down)."""
    try:
        from sim.ultrasound import ProbeConfig
    except Exception:  # the simulator's ultrasound model is optional for the view
        return FanGeometry()
    cfg = ProbeConfig()
    width = 2 * (cfg.radius_m + cfg.depth_m) * math.sin(math.radians(cfg.sector_deg) / 2)
    side = max(width, cfg.depth_m)
    return FanGeometry(width_m=side, depth_m=side, top_m=0.0)


def set_value(handle: Any, value: Any) -> None:
    """Assign a GUI input's value (viser's setter is invisible to the type checker)."""
    handle.value = value


def overlay_mask(image: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) uint8 view of a grey B-mode frame with the mask tinted green.

    Args:
        image: (H, W) uint8 B-mode frame.
        mask: (H, W) liver mask (nonzero = liver) or None.
    """
    grey = np.asarray(image, dtype=np.uint8)
    rgb = np.repeat(grey[..., None], 3, axis=-1)
    if mask is None:
        return rgb
    m = np.asarray(mask) > 0
    if m.shape != grey.shape or not m.any():
        return rgb
    out = rgb.astype(np.float32)
    out[m] = (1 - MASK_ALPHA) * out[m] + MASK_ALPHA * MASK_RGB
    return out.astype(np.uint8)


def fan_rgba(image: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(H/2, W/2, 4) uint8 fan for the scene: transparent where the frame is black (outside the
    sector or uncoupled), half the resolution to keep the stream light."""
    grey = np.asarray(image, dtype=np.uint8)[::2, ::2]
    m = None if mask is None else np.asarray(mask)[::2, ::2]
    rgb = overlay_mask(grey, m)
    alpha = np.where(grey > 3, 235, 0).astype(np.uint8)
    return np.concatenate([rgb, alpha[..., None]], axis=-1)
