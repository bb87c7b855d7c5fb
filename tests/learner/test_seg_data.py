"""Dataset storage round trip, augmentation and synthetic frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from learner.errors import LearnerError
from learner.seg.data import (
    AugmentConfig,
    SegDatasetWriter,
    augment,
    load_dataset,
    synthetic_frames,
)


def test_writer_round_trip_over_several_shards(tmp_path):
    data = synthetic_frames(7, rng=np.random.default_rng(0), size=64)
    writer = SegDatasetWriter(tmp_path / "ds", meta={"source": "test"}, shard_size=3)
    for i in range(len(data)):
        writer.add(data.images[i], data.masks[i], group=i // 2, kind="x")
    root = writer.close()
    meta = json.loads((root / "dataset.json").read_text())
    assert meta["count"] == 7 and len(meta["shards"]) == 3 and meta["source"] == "test"
    back = load_dataset(root)
    assert np.array_equal(back.images, data.images)
    assert np.array_equal(back.masks, data.masks) and back.masks.dtype == bool
    assert back.extra["group"].tolist() == [0, 0, 1, 1, 2, 2, 3]
    assert len(back.subset(np.array([1, 4]))) == 2


def test_writer_refuses_to_overwrite_and_bad_frames(tmp_path):
    writer = SegDatasetWriter(tmp_path, shard_size=4)
    with pytest.raises(LearnerError, match="uint8"):
        writer.add(np.zeros((8, 8), np.float32), np.zeros((8, 8), bool))
    writer.add(np.zeros((8, 8), np.uint8), np.zeros((8, 8), bool))
    writer.close()
    with pytest.raises(LearnerError, match="already holds a dataset"):
        SegDatasetWriter(tmp_path)
    SegDatasetWriter(tmp_path, overwrite=True).close()


def test_load_errors_say_how_to_make_a_dataset(tmp_path):
    with pytest.raises(LearnerError, match="liverscan seg-dataset"):
        load_dataset(tmp_path / "nothing")
    (tmp_path / "dataset.json").write_text(json.dumps({"shards": ["shard-0000.npz"]}))
    (tmp_path / "shard-0000.npz").write_bytes(b"not a zip")
    with pytest.raises(LearnerError, match="unreadable shard"):
        load_dataset(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps({"shards": []}))
    with pytest.raises(LearnerError, match="no frames"):
        load_dataset(tmp_path)


def test_augment_moves_image_and_mask_together_and_never_flips():
    data = synthetic_frames(1, rng=np.random.default_rng(3), size=64, empty_fraction=0.0)
    img, mask = data.images[0], data.masks[0]
    still = AugmentConfig(gain_db=0, attenuation=0, speckle=0, gamma=0, shift_px=0)
    out, m = augment(img, mask, np.random.default_rng(0), still)
    assert np.array_equal(m, mask) and np.abs(out.astype(int) - img).max() <= 1
    shifted = AugmentConfig(gain_db=0, attenuation=0, speckle=0, gamma=0, shift_px=6)
    for seed in range(5):
        out, m = augment(img, mask, np.random.default_rng(seed), shifted)
        ys, xs = np.nonzero(m)
        y0, x0 = np.nonzero(mask)
        dy, dx = ys.mean() - y0.mean(), xs.mean() - x0.mean()
        assert abs(dy) <= 6.5 and abs(dx) <= 6.5  # a shift, not a mirror image
        # the liver pixels of the shifted image are the shifted liver pixels of the original
        assert out[m].mean() == pytest.approx(img[mask].mean(), rel=0.15)
    full = augment(img, mask, np.random.default_rng(1), AugmentConfig())
    assert full[0].dtype == np.uint8 and full[0].shape == img.shape and full[1].dtype == bool


def test_synthetic_frames_are_seeded_and_have_empty_frames():
    a = synthetic_frames(20, rng=np.random.default_rng(5), size=64, empty_fraction=0.3)
    b = synthetic_frames(20, rng=np.random.default_rng(5), size=64, empty_fraction=0.3)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.masks, b.masks)
    assert 0 < (~a.extra["has_liver"]).sum() < 20
