"""A short training run learns, is seeded, resumes exactly; k-fold splits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.errors import LearnerError
from learner.seg.data import SegData, synthetic_frames
from learner.seg.infer import build_model
from learner.seg.train import TrainConfig, evaluate, fit, has_echo, split_indices, trainable

CONFIG = TrainConfig(arch="uvmunet", epochs=6, batch_size=4, lr=3e-3, patience=6, seed=0)


@pytest.fixture(scope="module")
def frames():
    data = synthetic_frames(52, rng=np.random.default_rng(0), size=64, empty_fraction=0.1)
    return (
        data.subset(np.arange(36)),
        data.subset(np.arange(36, 44)),
        data.subset(np.arange(44, 52)),
    )


@pytest.mark.slow
def test_short_training_beats_chance_on_held_out_frames(frames):
    train, val, test = frames
    untrained = evaluate(build_model("uvmunet", seed=0), test)
    result = fit(train, val, config=CONFIG)
    trained = evaluate(result.model, test)
    # chance: the liver covers ~10 % of the pixels, so a coin-flip mask scores Dice ≈ 0.17
    assert trained.dice > 0.6 > untrained.dice + 0.2
    assert len(result.history) == CONFIG.epochs
    assert result.val_metrics.dice == pytest.approx(max(h.val_dice for h in result.history))


@pytest.mark.slow
def test_same_seed_same_metrics_and_resume_is_exact(frames, tmp_path):
    train, val, _ = frames
    train, val = train.subset(np.arange(12)), val.subset(np.arange(4))
    config = TrainConfig(arch="unet", options={"base": 4}, epochs=2, batch_size=6, seed=4)
    a = fit(train, val, config=config)
    b = fit(train, val, config=config)
    assert [h.train_loss for h in a.history] == [h.train_loss for h in b.history]
    assert a.val_metrics == b.val_metrics

    class Stop(Exception):
        pass

    def stop_after_first(log):
        if log.epoch == 0:
            raise Stop

    state = tmp_path / "state.pt"
    with pytest.raises(Stop):
        fit(train, val, config=config, state_path=state, progress=stop_after_first)
    resumed = fit(train, val, config=config, state_path=state)
    assert [h.train_loss for h in resumed.history] == [h.train_loss for h in a.history]
    sa, sr = a.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sr[k]) for k in sa)
    other = TrainConfig(arch="unet", options={"base": 4}, epochs=3, batch_size=6, seed=4)
    with pytest.raises(LearnerError, match="another training config"):
        fit(train, val, config=other, state_path=state)


def test_bad_training_inputs(frames):
    train, val, _ = frames
    with pytest.raises(LearnerError, match="at least one"):
        fit(train.subset(np.arange(0)), val, config=CONFIG)
    odd = synthetic_frames(2, rng=np.random.default_rng(0), size=48)
    with pytest.raises(LearnerError, match="multiple of 32"):
        fit(odd, odd, config=CONFIG)
    with pytest.raises(LearnerError, match="epochs and batch_size"):
        fit(train, val, config=TrainConfig(epochs=0))


def test_split_indices_partition():
    folds = split_indices(23, folds=10, seed=1)
    assert len(folds) == 10
    assert sorted(np.concatenate(folds).tolist()) == list(range(23))
    assert split_indices(23, folds=10, seed=1)[3].tolist() == folds[3].tolist()
    with pytest.raises(LearnerError, match="folds must be"):
        split_indices(5, folds=6, seed=0)


def test_on_batch_sees_every_step_and_its_exception_stops_training(frames):
    train, val, _ = frames
    train, val = train.subset(np.arange(12)), val.subset(np.arange(4))
    config = TrainConfig(
        arch="unet", options={"base": 4}, epochs=2, batch_size=5, seed=1, threads=1
    )
    calls: list[tuple[int, int, int]] = []
    epochs: list[int] = []

    class Stop(Exception):
        pass

    def on_batch(epoch: int, batch: int, n_batches: int) -> None:
        calls.append((epoch, batch, n_batches))
        if epoch == 1:
            raise Stop

    with pytest.raises(Stop):
        fit(train, val, config=config, on_batch=on_batch, progress=lambda h: epochs.append(h.epoch))
    n = -(-int(has_echo(train.images).sum()) // config.batch_size)
    assert n >= 2 and calls == [(0, b, n) for b in range(n)] + [(1, 0, n)]
    assert epochs == [0]  # stopped within the second epoch, after its first step


def test_uncoupled_frames_showing_only_receiver_noise_are_not_trained_on(frames):
    """A dataset that records its coupling (`seg-dataset`'s `coupled`): an uncoupled frame
    holds only the receiver's faint noise, not black, and is left out like a black one."""
    train, val, _ = frames
    rng = np.random.default_rng(3)
    images = train.images[:12].copy()
    uncoupled = np.zeros(12, dtype=bool)
    uncoupled[[1, 4, 5, 9]] = True
    noise = rng.integers(0, 40, images[uncoupled].shape, dtype=np.uint8)
    images[uncoupled] = np.where(rng.random(noise.shape) < 0.1, noise, 0)
    coupled = np.where(uncoupled, 0.0, 1.0)
    data = SegData(
        images, np.where(uncoupled[:, None, None], False, train.masks[:12]), {"coupled": coupled}
    )
    assert has_echo(images)[uncoupled].all()  # not black...
    assert trainable(data).tolist() == (~uncoupled & has_echo(images)).tolist()  # ...left out
    assert trainable(SegData(images, data.masks)).tolist() == has_echo(images).tolist()
    config = TrainConfig(
        arch="unet", options={"base": 4}, epochs=1, batch_size=2, seed=1, threads=1
    )
    calls: list[tuple[int, int, int]] = []
    fit(data, val.subset(np.arange(4)), config=config, on_batch=lambda *c: calls.append(c))
    assert len(calls) == -(-int(trainable(data).sum()) // 2) < -(-int(has_echo(images).sum()) // 2)
    only_noise = data.subset(np.flatnonzero(uncoupled))
    with pytest.raises(LearnerError, match="no training frame shows an echo"):
        fit(only_noise, val.subset(np.arange(4)), config=config)
