"""Table 2's metrics against hand-computed confusion matrices."""

from __future__ import annotations

import numpy as np
import pytest

from learner.errors import LearnerError
from learner.seg.metrics import Confusion, confusion, metrics_from_confusion


def test_confusion_counts_by_hand():
    pred = np.array([[1, 1, 0, 0], [1, 0, 0, 0]], bool)
    truth = np.array([[1, 0, 1, 0], [1, 0, 0, 0]], bool)
    assert confusion(pred, truth) == Confusion(tp=2, fp=1, fn=1, tn=4)


def test_metrics_by_hand():
    m = metrics_from_confusion(Confusion(tp=2, fp=1, fn=1, tn=4))
    assert m.dice == pytest.approx(4 / 6)
    assert m.miou == pytest.approx((2 / 4 + 4 / 6) / 2)
    assert m.acc == pytest.approx(6 / 8)
    assert m.spe == pytest.approx(4 / 5)
    assert m.sen == pytest.approx(2 / 3)


def test_perfect_and_empty_masks():
    truth = np.zeros((3, 5, 5), bool)
    truth[0, 1:3, 1:4] = True
    perfect = metrics_from_confusion(confusion(truth, truth))
    assert perfect.as_dict() == {"miou": 1.0, "dice": 1.0, "acc": 1.0, "spe": 1.0, "sen": 1.0}
    empty = metrics_from_confusion(confusion(np.zeros(4, bool), np.zeros(4, bool)))
    assert empty.dice == 1.0 and empty.sen == 1.0
    all_wrong = metrics_from_confusion(confusion(~truth, truth))
    assert all_wrong.dice == 0.0 and all_wrong.acc == 0.0


def test_pooled_confusion_is_the_sum_of_per_frame_confusions():
    rng = np.random.default_rng(0)
    pred, truth = rng.random((2, 4, 6, 6)) > 0.5
    total = Confusion(0, 0, 0, 0)
    for p, t in zip(pred, truth, strict=True):
        total = total + confusion(p, t)
    assert total == confusion(pred, truth)


def test_shape_mismatch_is_rejected():
    with pytest.raises(LearnerError, match="differs from ground truth"):
        confusion(np.zeros((2, 2), bool), np.zeros((2, 3), bool))
