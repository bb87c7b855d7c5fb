"""Checkpoint round trip, the inference API and its error paths."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from learner.errors import LearnerError
from learner.seg.data import synthetic_frames
from learner.seg.infer import (
    Segmenter,
    SegModelError,
    build_model,
    latest_model,
    load_model,
    save_model,
)

pytestmark = pytest.mark.usefixtures("torch_threads")  # tests/conftest.py


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return synthetic_frames(1, rng=np.random.default_rng(0), empty_fraction=0.0).images[0]


def test_round_trip_gives_the_same_masks(tmp_path, frame):
    model = build_model("uvmunet", seed=1)
    folder = save_model(
        model,
        tmp_path / "seg-uvmunet-1",
        arch="uvmunet",
        options={},
        extra={"val_metrics": {"dice": 0.5}},
    )
    seg = Segmenter.load(folder, threads=1)
    x = torch.from_numpy(frame).float().div(255)[None, None]
    with torch.no_grad():
        expected = (model.eval()(x) > 0)[0, 0].numpy()
    mask = seg.predict(frame)
    assert mask.dtype == bool and mask.shape == frame.shape
    assert (mask != expected).mean() < 1e-3
    assert seg.arch == "uvmunet" and seg.meta["val_metrics"]["dice"] == 0.5
    assert torch.get_num_threads() == 1
    seg.warm_up()  # the segmentation process does this before it says it is ready
    np.testing.assert_array_equal(seg.predict(frame), mask)
    assert not seg.model.training


def test_other_frame_sizes_are_resized(tmp_path):
    folder = save_model(
        build_model("unet", options={"base": 4}), tmp_path / "m", arch="unet", options={"base": 4}
    )
    seg = Segmenter.load(folder, threads=2)
    mask = seg.predict(np.full((300, 200), 90, np.uint8))
    assert mask.shape == (300, 200)


def test_latest_model_picks_the_newest(tmp_path):
    a = save_model(
        build_model("unet", options={"base": 4}),
        tmp_path / "seg-unet-a",
        arch="unet",
        options={"base": 4},
    )
    b = save_model(build_model("uvmunet"), tmp_path / "seg-uvmunet-b", arch="uvmunet", options={})
    os.utime(a / "model.json", (1, 1))
    assert latest_model(tmp_path) == b
    assert latest_model(tmp_path, arch="unet") == a
    assert Segmenter.load(tmp_path, threads=2).arch == "uvmunet"


def test_missing_corrupt_and_mismatched_checkpoints(tmp_path, frame):
    with pytest.raises(SegModelError, match="liverscan train seg"):
        Segmenter.load(tmp_path / "none")
    with pytest.raises(SegModelError, match="no segmentation model under"):
        latest_model(tmp_path / "none")
    folder = save_model(build_model("uvmunet"), tmp_path / "m", arch="uvmunet", options={})
    (folder / "model.pt").write_bytes(b"\x00garbage")
    with pytest.raises(SegModelError, match=r"corrupt.*liverscan train seg"):
        load_model(folder)
    folder = save_model(build_model("uvmunet"), tmp_path / "m2", arch="uvmunet", options={})
    meta = json.loads((folder / "model.json").read_text())
    (folder / "model.json").write_text(json.dumps({**meta, "arch": "unet"}))
    with pytest.raises(SegModelError, match="do not match architecture 'unet'"):
        load_model(folder)
    (folder / "model.json").write_text(json.dumps({**meta, "arch": "transformer"}))
    with pytest.raises(SegModelError, match="unknown segmentation architecture"):
        load_model(folder)
    (folder / "model.json").write_text(json.dumps({**meta, "format": 99}))
    with pytest.raises(SegModelError, match="format 99"):
        load_model(folder)
    with pytest.raises(SegModelError, match="threads must be"):
        Segmenter.load(tmp_path / "m", threads=0)


def test_bad_frames_are_rejected(tmp_path):
    folder = save_model(
        build_model("unet", options={"base": 4}), tmp_path / "m", arch="unet", options={"base": 4}
    )
    seg = Segmenter.load(folder, threads=2)
    with pytest.raises(LearnerError, match="uint8"):
        seg.predict(np.zeros((64, 64), np.float32))
    with pytest.raises(LearnerError, match="uint8"):
        seg.predict(np.zeros((64, 64, 3), np.uint8))


def test_unknown_options_are_rejected():
    with pytest.raises(SegModelError, match="bad options"):
        build_model("unet", options={"width": 3})


def test_predict_many_gives_the_masks_of_predict(tmp_path):
    folder = save_model(build_model("uvmunet", seed=2), tmp_path / "m", arch="uvmunet", options={})
    seg = Segmenter.load(folder, threads=2)
    frames = synthetic_frames(5, rng=np.random.default_rng(3), empty_fraction=0.0).images
    frames = np.concatenate([frames[:2], np.zeros_like(frames[:1]), frames[2:]])  # a black frame
    masks = seg.predict_many(frames, batch_size=2)
    assert masks.dtype == bool and masks.shape == frames.shape
    assert not masks[2].any()
    for frame, mask in zip(frames, masks, strict=True):
        np.testing.assert_array_equal(mask, seg.predict(frame))
    resized = np.stack([np.full((300, 200), v, np.uint8) for v in (0, 90, 160)])
    np.testing.assert_array_equal(
        seg.predict_many(resized), np.stack([seg.predict(f) for f in resized])
    )
    with pytest.raises(SegModelError, match=r"uint8 \(N, H, W\)"):
        seg.predict_many(frames[0])
    with pytest.raises(SegModelError, match="batch_size"):
        seg.predict_many(frames, batch_size=0)
