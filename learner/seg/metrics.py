"""Segmentation metrics of the paper's Table 2: mIoU, Dice, Acc, Spe, Sen (Sec. 3.2).

All are computed from one confusion matrix accumulated over the pixels of a set of frames
(as the reference code of [16] does), so an empty ground truth in one frame is not a special
case. mIoU is the mean of the liver IoU and the background IoU, as in the UltraLight VM-UNet
evaluation; Dice, sensitivity and specificity are for the liver class.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from learner.errors import LearnerError

__all__ = ["Confusion", "SegMetrics", "confusion", "metrics_from_confusion"]


@dataclass(frozen=True)
class Confusion:
    """Pixel counts: true/false positives/negatives of the liver class."""

    tp: int
    fp: int
    fn: int
    tn: int

    def __add__(self, other: Confusion) -> Confusion:
        return Confusion(
            self.tp + other.tp, self.fp + other.fp, self.fn + other.fn, self.tn + other.tn
        )


@dataclass(frozen=True)
class SegMetrics:
    """Table 2's metrics; each in [0, 1]."""

    miou: float
    dice: float
    acc: float
    spe: float
    sen: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def confusion(pred: np.ndarray, truth: np.ndarray) -> Confusion:
    """Confusion counts of boolean masks of the same shape (any number of frames).

    Raises:
        LearnerError: if the shapes differ.
    """
    pred = np.asarray(pred)
    truth = np.asarray(truth)
    if pred.shape != truth.shape:
        raise LearnerError(f"prediction shape {pred.shape} differs from ground truth {truth.shape}")
    p = pred.astype(bool)
    t = truth.astype(bool)
    tp = int(np.count_nonzero(p & t))
    fp = int(np.count_nonzero(p & ~t))
    fn = int(np.count_nonzero(~p & t))
    return Confusion(tp, fp, fn, p.size - tp - fp - fn)


def _ratio(num: int, den: int) -> float:
    # 0/0 (e.g. no liver anywhere and none predicted) is a perfect score, not NaN.
    return 1.0 if den == 0 else num / den


def metrics_from_confusion(c: Confusion) -> SegMetrics:
    """mIoU, Dice, accuracy, specificity and sensitivity of a confusion matrix.

    Dice = 2TP / (2TP + FP + FN); IoU_liver = TP / (TP + FP + FN);
    IoU_bg = TN / (TN + FN + FP); mIoU = (IoU_liver + IoU_bg) / 2;
    Acc = (TP + TN) / all; Spe = TN / (TN + FP); Sen = TP / (TP + FN).
    """
    iou_fg = _ratio(c.tp, c.tp + c.fp + c.fn)
    iou_bg = _ratio(c.tn, c.tn + c.fp + c.fn)
    return SegMetrics(
        miou=(iou_fg + iou_bg) / 2.0,
        dice=_ratio(2 * c.tp, 2 * c.tp + c.fp + c.fn),
        acc=_ratio(c.tp + c.tn, c.tp + c.tn + c.fp + c.fn),
        spe=_ratio(c.tn, c.tn + c.fp),
        sen=_ratio(c.tp, c.tp + c.fn),
    )
