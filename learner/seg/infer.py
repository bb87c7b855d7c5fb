"""Segmentation inference API and model checkpoints (Sec. 2.1: frame → liver mask → ξ).

A model folder `<data>/models/seg-<arch>-<version>/` holds `model.pt` (a torch state_dict of
tensors only, loaded with `weights_only=True`) and `model.json` (architecture and its options,
input size, threshold, training data and metrics). `Segmenter.load(path).predict(frame)` is the
one call the scan policy and the studio make.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, cast, get_args

import cv2
import numpy as np
import torch
from torch import nn

from learner.errors import LearnerError
from learner.seg.unet import UNet
from learner.seg.uvmunet import UltraLightVMUNet

__all__ = [
    "Arch",
    "SegModelError",
    "Segmenter",
    "build_model",
    "latest_model",
    "load_model",
    "save_model",
]

Arch = Literal["uvmunet", "unet"]
ARCHS: tuple[str, ...] = get_args(Arch)
MODEL_PT = "model.pt"
MODEL_JSON = "model.json"
FORMAT_VERSION = 1
INPUT_SIZE = 256
_HOW_TO_TRAIN = (
    "train one with `liverscan train seg` (it writes <data>/models/seg-<arch>-<version>/)"
)


class SegModelError(LearnerError):
    """A segmentation model is missing, unreadable or does not match its metadata."""


def build_model(
    arch: Arch | str, *, seed: int = 0, options: Mapping[str, Any] | None = None
) -> nn.Module:
    """A freshly initialised network, seeded without touching the global torch RNG.

    Args:
        arch: `uvmunet` (UltraLight VM-UNet) or `unet`.
        seed: Seed of the weight initialisation.
        options: Architecture options (`base`, `depth` for the UNet).

    Raises:
        SegModelError: for an unknown architecture or option.
    """
    opts = dict(options or {})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            if arch == "uvmunet":
                return UltraLightVMUNet(**opts)
            if arch == "unet":
                return UNet(**opts)
        except TypeError as exc:
            raise SegModelError(f"bad options {opts} for architecture {arch!r}: {exc}") from exc
    raise SegModelError(f"unknown segmentation architecture {arch!r}; use one of {ARCHS}")


def channels_last(model: nn.Module) -> nn.Module:
    """The model with channels-last weights (several times faster on a CPU for thin convs)."""
    return model.to(memory_format=torch.channels_last)  # type: ignore[call-overload, no-any-return]


def param_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def save_model(
    model: nn.Module,
    folder: Path,
    *,
    arch: Arch | str,
    options: Mapping[str, Any] | None,
    extra: Mapping[str, Any] | None = None,
    threshold: float = 0.5,
) -> Path:
    """Write `model.pt` and `model.json` into `folder` (created); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    torch.save(state, folder / MODEL_PT)
    meta = {
        "kind": "seg",
        "format": FORMAT_VERSION,
        "arch": arch,
        "options": dict(options or {}),
        "input_size": INPUT_SIZE,
        "threshold": threshold,
        "params": param_count(model),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        **dict(extra or {}),
    }
    (folder / MODEL_JSON).write_text(json.dumps(meta, indent=2))
    return folder


def load_model(path: Path | str) -> tuple[nn.Module, dict[str, Any]]:
    """Read a model folder (or its `model.pt`) back; the network is in eval mode.

    Raises:
        SegModelError: if it is missing, corrupt or does not match its metadata.
    """
    folder = Path(path)
    if folder.name in (MODEL_PT, MODEL_JSON):
        folder = folder.parent
    pt, js = folder / MODEL_PT, folder / MODEL_JSON
    if not pt.is_file() or not js.is_file():
        raise SegModelError(
            f"{folder}: no segmentation model here (needs {MODEL_PT} and "
            f"{MODEL_JSON}); {_HOW_TO_TRAIN}"
        )
    try:
        meta = json.loads(js.read_text())
        state = torch.load(pt, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        why = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else ""
        raise SegModelError(
            f"{folder}: the checkpoint is corrupt ({type(exc).__name__}: {why}); {_HOW_TO_TRAIN}"
        ) from exc
    if not isinstance(meta, dict) or meta.get("kind") != "seg" or not isinstance(state, dict):
        raise SegModelError(f"{folder}: not a segmentation checkpoint; {_HOW_TO_TRAIN}")
    if meta.get("format") != FORMAT_VERSION:
        raise SegModelError(
            f"{folder}: checkpoint format {meta.get('format')} is not "
            f"{FORMAT_VERSION}; {_HOW_TO_TRAIN}"
        )
    model = build_model(str(meta.get("arch")), options=meta.get("options"))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0:3]
        raise SegModelError(
            f"{folder}: the weights do not match architecture "
            f"{meta.get('arch')!r} {meta.get('options')} ({' '.join(first)}); "
            f"{_HOW_TO_TRAIN}"
        ) from exc
    return model.eval(), meta


def latest_model(models_dir: Path | str, *, arch: Arch | None = None) -> Path:
    """The newest `seg-*` model folder under `models_dir` (by name, then time).

    Raises:
        SegModelError: if there is none.
    """
    root = Path(models_dir)
    prefix = f"seg-{arch}-" if arch else "seg-"
    found = (
        [p for p in root.glob(f"{prefix}*") if (p / MODEL_JSON).is_file()] if root.is_dir() else []
    )
    if not found:
        raise SegModelError(
            f"no segmentation model{f' ({arch})' if arch else ''} under {root}; {_HOW_TO_TRAIN}"
        )
    return max(found, key=lambda p: ((p / MODEL_JSON).stat().st_mtime, p.name))


@dataclass
class Segmenter:
    """Liver segmentation of single B-mode frames at batch size 1 on the CPU.

    Build with `Segmenter.load(path)`. `threads` sets torch's intra-op thread count (the
    process-wide setting) when loading; the benchmark measures with the same setting.
    """

    model: nn.Module
    meta: dict[str, Any]
    threshold: float = 0.5

    @classmethod
    def load(cls, path: Path | str, *, threads: int | None = 2) -> Segmenter:
        """Load a model folder (or a models/ folder: its newest `seg-*` model)."""
        path = Path(path)
        if path.is_dir() and not (path / MODEL_JSON).exists() and any(path.glob("seg-*")):
            path = latest_model(path)
        if threads is not None:
            if threads < 1:
                raise SegModelError(f"threads must be >= 1, got {threads}")
            torch.set_num_threads(threads)
        model, meta = load_model(path)
        model = channels_last(model)
        return cls(model, meta, float(meta.get("threshold", 0.5)))

    @property
    def arch(self) -> str:
        return str(self.meta.get("arch"))

    def predict_proba(self, frame: np.ndarray) -> np.ndarray:
        """Liver probability per pixel, float32 (H, W), of a uint8 (H, W) frame."""
        frame = _check_frame(frame)
        if not frame.any():  # no acoustic coupling: a black frame shows no liver
            return np.zeros(frame.shape, np.float32)
        return self._proba_batch(frame[None])[0]

    def warm_up(self, passes: int = 2) -> None:
        """Run the network on a grey frame of its input size `passes` times, so that the first
        real frame does not pay torch's first-call set-up (~0.5 s on this machine's CPU)."""
        size = int(self.meta.get("input_size", INPUT_SIZE))
        grey = np.full((1, size, size), 128, np.uint8)
        for _ in range(max(0, int(passes))):
            self._proba_batch(grey)

    def predict(self, frame: np.ndarray) -> np.ndarray:
        """Binary liver mask, bool (H, W), of a uint8 (H, W) frame."""
        return self.predict_proba(frame) > self.threshold

    def predict_many(self, frames: np.ndarray, *, batch_size: int = 8) -> np.ndarray:
        """Binary liver masks, bool (N, H, W), of uint8 (N, H, W) frames, `batch_size` at a time.

        The same masks as `predict` frame by frame (black frames give empty masks), for less
        time per frame: the network runs on batches of the frames that are not black.

        Raises:
            SegModelError: for frames that are not uint8 (N, H, W) or a batch size below 1.
        """
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 3 or min(frames.shape[1:]) < 8:
            raise SegModelError(
                f"frames must be a uint8 (N, H, W) stack of B-mode images; got {frames.dtype} "
                f"{frames.shape}"
            )
        if batch_size < 1:
            raise SegModelError(f"batch_size must be >= 1, got {batch_size}")
        masks = np.zeros(frames.shape, bool)
        lit = np.flatnonzero(frames.reshape(len(frames), -1).any(axis=1))
        for start in range(0, len(lit), batch_size):
            idx = lit[start : start + batch_size]
            masks[idx] = self._proba_batch(frames[idx]) > self.threshold
        return masks

    def _proba_batch(self, frames: np.ndarray) -> np.ndarray:
        # (b, H, W) uint8 → (b, H, W) float32 probabilities, resized to and from the input size.
        _, h, w = frames.shape
        size = int(self.meta.get("input_size", INPUT_SIZE))
        imgs = (
            frames
            if (h, w) == (size, size)
            else np.stack(
                [cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames]
            )
        )
        x = torch.from_numpy(np.ascontiguousarray(imgs)).to(torch.float32).div_(255.0)[:, None]
        x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            prob = torch.sigmoid(self.model(x))[:, 0].contiguous().numpy()
        if (h, w) != (size, size):
            prob = np.stack([cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR) for p in prob])
        return cast(np.ndarray, prob)


def _check_frame(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 2 or min(frame.shape) < 8:
        raise SegModelError(
            f"a frame must be a uint8 (H, W) B-mode image; got {frame.dtype} {frame.shape}"
        )
    return frame
