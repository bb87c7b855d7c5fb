"""Liver segmentation (Sec. 2.1, 3.2, Table 2): UltraLight VM-UNet and UNet on the CPU."""

from learner.seg.data import AugmentConfig, SegData, SegDatasetWriter, load_dataset
from learner.seg.infer import Segmenter, SegModelError, build_model, latest_model, load_model
from learner.seg.metrics import SegMetrics, confusion, metrics_from_confusion
from learner.seg.scan import selective_scan, selective_scan_ref
from learner.seg.train import TrainConfig, TrainResult, evaluate, fit
from learner.seg.unet import UNet
from learner.seg.uvmunet import UltraLightVMUNet

__all__ = [
    "AugmentConfig",
    "SegData",
    "SegDatasetWriter",
    "SegMetrics",
    "SegModelError",
    "Segmenter",
    "TrainConfig",
    "TrainResult",
    "UNet",
    "UltraLightVMUNet",
    "build_model",
    "confusion",
    "evaluate",
    "fit",
    "latest_model",
    "load_dataset",
    "load_model",
    "metrics_from_confusion",
    "selective_scan",
    "selective_scan_ref",
]
