"""A scan session records each tick with the mask of its own ultrasound frame, although the
policy acts on that mask one tick later (`ScanConfig.image_latency_ticks`)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from server.pipelines.scan_runner import _MaskAligner


def _obs(t: int) -> SimpleNamespace:
    frame = np.full((4, 4), t, dtype=np.uint8)
    return SimpleNamespace(
        t_s=0.05 * t, T_base_probe=np.eye(4), T_base_flange=np.eye(4), ultrasound=frame
    )


def _mask(t: int) -> np.ndarray:
    return np.eye(4, dtype=bool) if t % 2 else ~np.eye(4, dtype=bool)


def _report(tick: int, image_tick: int) -> SimpleNamespace:
    return SimpleNamespace(tick=tick, image_tick=image_tick)


def test_each_recorded_tick_carries_the_mask_of_its_own_frame() -> None:
    aligner = _MaskAligner()
    written = []
    # tick 0: no segmentation; tick 1: its own frame (first S1 tick); ticks 2-5: one tick late
    plan = [(0, -1), (1, 1), (2, 1), (3, 2), (4, 3), (5, 4)]
    for tick, image_tick in plan:
        streams = {"liver_mask": None, "pose_command": np.eye(4)}
        if image_tick >= 0:
            streams["liver_mask"] = _mask(image_tick)
            streams["image_state"] = np.full(6, float(image_tick))
        written += aligner.push(_obs(tick), _report(tick, image_tick), streams)
        assert len(written) == tick  # each tick is written one tick later
    written += aligner.flush()
    assert len(written) == len(plan) and aligner.flush() == []
    for t, sample in enumerate(written):
        assert sample.t_s == 0.05 * t and int(sample.ultrasound[0, 0]) == t
        if t in (0, 5):  # nothing segmented tick 0, and the scan ended before frame 5 was used
            assert sample.liver_mask is None and sample.image_state is None
        else:
            np.testing.assert_array_equal(sample.liver_mask, _mask(t))
            assert sample.image_state[0] == t
        assert sample.pose_command is not None
