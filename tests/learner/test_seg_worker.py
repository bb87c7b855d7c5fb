"""The segmentation network in a child process: the same masks as in this process, frames
pipelined one at a time, and clear errors when the model or the process fails."""

from __future__ import annotations

import numpy as np
import pytest

from learner.seg.data import synthetic_frames
from learner.seg.infer import Segmenter, build_model, save_model
from learner.seg.worker import SegWorker, SegWorkerError

pytestmark = pytest.mark.usefixtures("torch_threads")  # tests/conftest.py


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    model = build_model("uvmunet", seed=3)
    return save_model(
        model, tmp_path_factory.mktemp("m") / "seg-uvmunet-1", arch="uvmunet", options={}
    )


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return synthetic_frames(4, rng=np.random.default_rng(5), empty_fraction=0.0).images


def test_the_child_gives_the_masks_of_this_process(folder, frames) -> None:
    seg = Segmenter.load(folder, threads=1)
    with SegWorker(folder, threads=1) as worker:
        assert not worker.ready  # the child is still importing torch
        worker.wait_ready()
        assert worker.ready and worker.alive
        for f in frames:
            expected = seg.predict(f)
            assert 0 < expected.sum() < expected.size  # a mask with something in it
            pending = worker.submit(f)
            np.testing.assert_array_equal(pending.result(), expected)
            np.testing.assert_array_equal(pending.result(), expected)  # asked twice: the same
            np.testing.assert_array_equal(worker(f), expected)
        with pytest.raises(SegWorkerError, match="one frame at a time"):
            worker.submit(frames[0])
            worker.submit(frames[1])


def test_a_bad_model_says_what_is_wrong(tmp_path, frames) -> None:
    (tmp_path / "seg-uvmunet-9").mkdir()
    worker = SegWorker(tmp_path / "seg-uvmunet-9")
    with pytest.raises(SegWorkerError, match="no segmentation model here"):
        worker(frames[0])
    worker.close()


def test_a_child_that_dies_is_an_error_not_a_hang(folder, frames) -> None:
    worker = SegWorker(folder)
    worker(frames[0])
    worker._proc.kill()
    worker._proc.wait()
    with pytest.raises(SegWorkerError, match="exited with code"):
        worker(frames[1])
    worker.close()
    with pytest.raises(SegWorkerError, match="closed"):
        worker.submit(frames[0])


def test_frames_must_be_uint8_images(folder) -> None:
    with SegWorker(folder) as worker, pytest.raises(SegWorkerError, match="uint8"):
        worker.submit(np.zeros((8, 8), dtype=np.float32))
