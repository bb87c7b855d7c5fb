"""The scan policy (Algorithm 1) on a tiny fake rig: the happy path, Eq. (1) switching, and
every safety stop ending with the probe retracted."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _scan_fake_rig import (
    LEFT,
    NAVEL,
    RIGHT,
    FakeRig,
    T_base_camera,
    T_base_W,
    make_demos,
    make_model,
    segment,
)

from learner.enbip import EnBIP
from learner.image_state import image_state
from learner.scan import (
    MarkerNotFound,
    Outcome,
    ScanConfig,
    ScanModel,
    ScanModelError,
    ScanPolicy,
    Stage,
    Strategy,
    find_landmarks,
    limit_step,
    observed_mask,
    plan_search_path,
    run_policy,
    switch_condition,
)


@pytest.fixture(scope="module")
def model() -> ScanModel:
    return make_model()


def _run(model, rig, *, config=None, hook=None, seed=0, seg=segment, frames=None):
    policy = ScanPolicy(
        rig, model, seg, T_base_camera(), config=config, rng=np.random.default_rng(seed)
    )
    reports = []

    def on_tick(obs, report):
        reports.append(report)
        if frames is not None:
            frames.append(np.array(obs.ultrasound, copy=True))
        if hook is not None:
            hook(rig, policy, report)

    result = run_policy(rig, policy, on_tick=on_tick, max_ticks=3000)
    return result, reports


def _assert_retracted(rig: FakeRig) -> None:
    obs = rig.observe()
    assert not obs.in_contact
    assert obs.wrench_filtered[2] < 0.5
    assert rig.T[2, 3] - rig.surface_z(rig.T[0, 3], rig.T[1, 3]) > 0.01
    assert not rig.admittance


def test_full_scan_completes_switching_at_the_first_waypoint_meeting_eq1(model) -> None:
    rig = FakeRig(seed=1)
    result, reports = _run(model, rig)
    assert result.outcome is Outcome.COMPLETED, result.message
    assert result.final_phase >= 0.98 and result.inference_steps > 20
    _assert_retracted(rig)
    s1 = [r for r in reports if r.stage is Stage.S1]
    switch = next(r for r in reports if r.message.startswith("Eq. (1) met"))
    e_c = ScanConfig().e_c
    assert switch.xi_error <= e_c
    assert all(r.xi_error > e_c for r in s1 if r.tick < switch.tick)
    assert switch.stage is Stage.S1 and switch is s1[-1]
    assert [r.waypoint for r in s1] == list(range(len(s1)))
    assert switch.waypoint == result.switch_waypoint == len(s1) - 1
    assert result.stage_switch_tick == switch.tick
    # The demos start where the liver has just appeared (base x ≈ 0.112 m).
    assert abs(result.T_base_probe_final[0, 3] - 0.162) < 0.005
    s2 = [r for r in reports if r.stage is Stage.S2 and r.prediction is not None]
    assert all(0.0 <= r.phase <= 1.0 for r in s2)
    assert np.all(np.diff([r.phase for r in s2]) > -0.05)


class _RebasingRig(FakeRig):
    """The fake rig with the optional `AdmittanceRebase` method, recording when it is called."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.rebased_at: list[int] = []
        self.ticks = 0

    def tick(self):
        self.ticks += 1
        return super().tick()

    def rebase_admittance(self) -> None:
        self.rebased_at.append(self.ticks)


def test_the_admittance_offset_is_carried_over_once_at_the_switch(model) -> None:
    from learner.rig import AdmittanceRebase

    assert not isinstance(FakeRig(seed=1), AdmittanceRebase)  # optional: the plain rig scans
    rig = _RebasingRig(seed=1)
    assert isinstance(rig, AdmittanceRebase)
    result, reports = _run(model, rig)
    assert result.outcome is Outcome.COMPLETED, result.message
    switch = next(r for r in reports if r.message.startswith("Eq. (1) met"))
    # once, on the switch tick, before S2's first command
    assert rig.rebased_at == [switch.tick]
    assert switch.command is None


def test_every_command_respects_the_step_limit(model) -> None:
    rig = FakeRig(seed=2)
    policy = ScanPolicy(
        rig,
        model,
        segment,
        T_base_camera(),
        config=ScanConfig(max_step_m=0.003),
        rng=np.random.default_rng(0),
    )
    steps = []

    def on_tick(obs, report):
        if report.command is not None and report.stage is not Stage.RETRACT:
            d = report.command[:3, 3] - obs.T_base_probe[:3, 3]
            steps.append(np.linalg.norm(d[:2]) if policy.admittance_on else np.linalg.norm(d))

    run_policy(rig, policy, on_tick=on_tick)
    assert len(steps) > 100
    assert max(steps) <= 0.003 + 1e-9


def test_landmarks_frame_w_and_the_search_path() -> None:
    rig = FakeRig(seed=11)
    frame = rig.rgbd()
    lm = find_landmarks(frame, T_base_camera())
    for name, truth in (("navel", NAVEL), ("left_nipple", LEFT), ("right_nipple", RIGHT)):
        assert np.linalg.norm(lm.base[name] - truth) < 0.002
    np.testing.assert_allclose(lm.T_base_W, T_base_W(), atol=0.01)
    R_W_probe = T_base_W()[:3, :3].T @ np.diag([1.0, -1.0, -1.0])  # probe pointing down
    path = plan_search_path(frame, T_base_camera(), lm, R_W_probe)
    assert 250 < len(path) < 300  # ≈ 1 mm spacing over the 27 cm navel → nipple midpoint
    assert np.linalg.norm(path.points_base[0] - NAVEL) < 0.003
    assert np.linalg.norm(path.points_base[-1] - (LEFT + RIGHT) / 2) < 0.003
    assert np.abs(path.points_base[:, 2]).max() < 0.002  # heights from the depth image
    np.testing.assert_allclose(path.T_base_probe[5, :3, :3], np.diag([1.0, -1.0, -1.0]), atol=0.02)
    assert switch_condition(np.zeros(6), np.full(6, 0.01))[0]
    assert not switch_condition(np.zeros(6), np.full(6, 0.011))[0]
    rig.hidden_markers = (0,)
    with pytest.raises(MarkerNotFound, match="navel"):
        find_landmarks(rig.rgbd(), T_base_camera())


def test_depth_filtered_near_the_path_equals_the_whole_image_filter() -> None:
    # the search path's heights read the median-filtered depth image only near the path; the
    # filter runs on a crop there: every value read must be the whole-image filter's, NaNs,
    # image edges and paths that leave the image included
    from scipy.ndimage import median_filter

    from learner.scan.calibration import depth_at
    from learner.scan.s1 import median_filtered_near

    rng = np.random.default_rng(5)
    for _ in range(150):
        h, w = (int(v) for v in rng.integers(12, 90, 2))
        depth = rng.normal(1.0, 0.1, (h, w))
        depth[rng.random((h, w)) < 0.15] = np.nan
        a, b = rng.uniform(-4, [w + 4, h + 4]), rng.uniform(-4, [w + 4, h + 4])
        s = np.linspace(0.0, 1.0, int(rng.integers(1, 30)))[:, None]
        pixels = (1 - s) * a + s * b
        full = median_filter(depth, size=5, mode="nearest")
        near = median_filtered_near(depth, pixels, size=5, reach=2)
        for u, v in pixels:
            np.testing.assert_equal(depth_at(near, u, v), depth_at(full, u, v))
    far = median_filtered_near(depth, np.array([[1e4, 1e4]]), size=5, reach=2)
    assert np.isnan(far).all()  # nothing near the image: nothing read


def test_force_ceiling_is_a_protective_stop(model) -> None:
    def push(rig, policy, report):  # the probe meets something hard halfway along the path
        if report.stage is Stage.S1 and report.waypoint == 40:
            rig.extra_force_n = 15.0

    rig = FakeRig(seed=3)
    result, _ = _run(model, rig, hook=push)
    assert result.outcome is Outcome.FORCE_LIMIT
    assert "ceiling" in result.message
    _assert_retracted(rig)


def test_hidden_marker_stops_before_touching(model) -> None:
    rig = FakeRig(seed=4, hidden_markers=(1,))
    result, _ = _run(model, rig)
    assert result.outcome is Outcome.MARKERS_NOT_FOUND
    assert "left_nipple" in result.message
    assert rig.commands == []
    assert result.retracted and not rig.observe().in_contact


def test_unreachable_target_stops_and_retracts(model) -> None:
    rig = FakeRig(seed=5)
    rig.reach_max_x = 0.05  # the S1 path runs to x = 0.27
    result, _ = _run(model, rig)
    assert result.outcome is Outcome.IK_FAILURE
    assert "beyond reach" in result.message
    _assert_retracted(rig)


def test_workspace_box_stops_and_retracts(model) -> None:
    rig = FakeRig(seed=6)
    cfg = ScanConfig(workspace_hi_W=(0.2, 0.05, 0.25))  # y_W (cranial) only up to 5 cm
    result, _ = _run(model, rig, config=cfg)
    assert result.outcome is Outcome.WORKSPACE
    assert "workspace box" in result.message
    _assert_retracted(rig)


def test_lost_contact_in_s2_stops_and_a_short_loss_is_recovered(model) -> None:
    def drop(depth):
        def hook(rig, policy, report):
            if report.stage is Stage.S2 and rig.skin_drop_m == 0.0:
                rig.skin_drop_m = depth

        return hook

    rig = FakeRig(seed=7)
    result, reports = _run(model, rig, hook=drop(0.3))
    assert result.outcome is Outcome.LOST_CONTACT
    assert any(r.message == "contact lost: holding" for r in reports)
    _assert_retracted(rig)
    rig = FakeRig(seed=7)
    result, reports = _run(model, rig, hook=drop(0.012))  # admittance presses back in
    assert result.outcome is Outcome.COMPLETED
    assert any(r.message == "contact lost: holding" for r in reports)


def test_path_off_the_phantom(model) -> None:
    rig = FakeRig(seed=8)
    rig.depth_hole_x = (0.10, 0.12)
    result, _ = _run(model, rig)
    assert result.outcome is Outcome.PATH_OFF_PHANTOM
    assert "no depth" in result.message


def test_operator_stop_and_internal_errors_retract(model) -> None:
    def stop(rig, policy, report):
        if report.stage is Stage.S1 and report.waypoint == 20:
            policy.request_stop()

    rig = FakeRig(seed=9)
    result, _ = _run(model, rig, hook=stop)
    assert result.outcome is Outcome.STOPPED
    _assert_retracted(rig)

    def broken(frame):
        raise RuntimeError("segmentation network crashed")

    rig = FakeRig(seed=9)
    result, _ = _run(model, rig, seg=broken)
    assert result.outcome is Outcome.ERROR
    assert "segmentation network crashed" in result.message
    _assert_retracted(rig)


@pytest.mark.parametrize("strategy", list(Strategy))
def test_every_strategy_finishes_on_the_fake_rig(model, strategy) -> None:
    rig = FakeRig(seed=10)
    result, _ = _run(model, rig, config=ScanConfig(strategy=strategy))
    assert result.outcome in (Outcome.COMPLETED, Outcome.END_REACHED), result.message
    assert abs(result.T_base_probe_final[0, 3] - 0.162) < 0.006


def test_limit_step_bounds_translation_and_rotation() -> None:
    a = np.eye(4)
    b = np.eye(4)
    b[:3, 3] = [0.03, 0.04, 0.10]
    c, s = math.cos(0.5), math.sin(0.5)
    b[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = limit_step(a, b, max_step_m=0.005, max_rot_rad=0.1)
    assert np.linalg.norm(out[:3, 3]) == pytest.approx(0.005)
    assert math.acos((np.trace(out[:3, :3]) - 1) / 2) == pytest.approx(0.1)
    free = limit_step(a, b, max_step_m=0.005, max_rot_rad=1.0, free_axis=np.array([0, 0, 1.0]))
    assert free[2, 3] == pytest.approx(0.10)
    assert np.linalg.norm(free[:2, 3]) == pytest.approx(0.005)
    np.testing.assert_allclose(free[:3, :3], b[:3, :3], atol=1e-12)
    near = limit_step(a, a, max_step_m=0.005, max_rot_rad=0.1)
    np.testing.assert_allclose(near, a)


def test_strategy_masks_and_model_metadata() -> None:
    assert observed_mask("a").all()
    assert observed_mask(Strategy.B).tolist() == [False] * 6 + [True] * 6
    assert observed_mask("C").tolist() == [True] * 6 + [False] * 6
    assert observed_mask("D").sum() == 3
    with pytest.raises(ValueError, match="'E'"):
        observed_mask("E")
    demos, _, _ = make_demos(3)
    with pytest.raises(ScanModelError, match="no scan metadata"):
        ScanModel.from_enbip(EnBIP.fit(demos, n_basis=8))
    bad = EnBIP.fit(
        [d[:, :6] for d in demos], n_basis=8, metadata={"q_r_wxyz": [1, 0, 0, 0], "xi_r": [0] * 6}
    )
    with pytest.raises(ScanModelError, match="D = 6"):
        ScanModel.from_enbip(bad)
    good = EnBIP.fit(demos, n_basis=8, metadata={"q_r_wxyz": [1, 0, 0, 0], "xi_r": [0] * 6})
    assert good._representation is None
    ScanModel.from_enbip(good)  # computes the representation error before any loop starts
    assert good._representation is not None


def test_the_policy_acts_on_the_previous_ticks_frame_with_one_tick_of_latency(model) -> None:
    frames: list[np.ndarray] = []
    result, reports = _run(model, FakeRig(seed=1), frames=frames)
    assert result.outcome is Outcome.COMPLETED, result.message
    seen = [r for r in reports if r.mask is not None]
    assert len(seen) > 50
    lagged = 0
    for r in seen:
        # the mask and ξ are those of frame `image_tick`: the previous tick's, or this tick's
        # own when the previous tick segmented nothing (the first S1 tick)
        assert r.image_tick in (r.tick - 1, r.tick)
        np.testing.assert_array_equal(r.mask, segment(frames[r.image_tick]))
        np.testing.assert_array_equal(r.xi, image_state(segment(frames[r.image_tick])))
        lagged += r.image_tick == r.tick - 1
    assert lagged >= len(seen) - 2
    first_s1 = next(r for r in reports if r.stage is Stage.S1)
    assert first_s1.image_tick == first_s1.tick


def test_latency_zero_segments_each_tick_before_acting_on_it(model) -> None:
    frames: list[np.ndarray] = []
    result, reports = _run(
        model, FakeRig(seed=1), config=ScanConfig(image_latency_ticks=0), frames=frames
    )
    assert result.outcome is Outcome.COMPLETED, result.message
    seen = [r for r in reports if r.mask is not None]
    assert seen and all(r.image_tick == r.tick for r in seen)
    for r in seen:
        np.testing.assert_array_equal(r.mask, segment(frames[r.tick]))
    with pytest.raises(ValueError, match="image_latency_ticks"):
        ScanConfig(image_latency_ticks=2)


class _Pipelined:
    """A segmenter with `submit`, like `learner.seg.worker.SegWorker`: the frame is segmented
    on another thread and collected by `result()`; it records what overlapped."""

    def __init__(self, fn) -> None:
        import concurrent.futures

        self.fn = fn
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
        self.submitted = 0

    def __call__(self, frame):
        return self.fn(frame)

    def submit(self, frame):
        self.submitted += 1
        return self.pool.submit(self.fn, np.array(frame, copy=True))


def test_a_pipelined_segmenter_gives_the_same_scan_as_inline_segmentation(model) -> None:
    inline, a = _run(model, FakeRig(seed=3))
    seg = _Pipelined(segment)
    piped, b = _run(model, FakeRig(seed=3), seg=seg)
    assert seg.submitted > 50  # the frames went through submit, not the call
    assert (inline.outcome, inline.ticks, inline.inference_steps) == (
        piped.outcome,
        piped.ticks,
        piped.inference_steps,
    )
    assert inline.final_phase == piped.final_phase
    np.testing.assert_array_equal(inline.T_base_probe_final, piped.T_base_probe_final)
    for ra, rb in zip(a, b, strict=True):
        assert ra.image_tick == rb.image_tick
        np.testing.assert_array_equal(ra.xi, rb.xi)


def test_a_segmentation_error_in_the_pipeline_stops_the_scan(model) -> None:
    calls = {"n": 0}

    def flaky(frame):
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("segmentation network crashed")
        return segment(frame)

    rig = FakeRig(seed=9)
    result, _ = _run(model, rig, seg=_Pipelined(flaky))
    assert result.outcome is Outcome.ERROR
    assert "segmentation network crashed" in result.message
    _assert_retracted(rig)


class _NoisyAirRig(FakeRig):
    """Off the skin its frames hold bright receiver noise (as the simulator's show faint noise
    at depth), which the toy segmenter would call liver."""

    def _make_obs(self):
        obs = super()._make_obs()
        if not obs.in_contact:
            obs.ultrasound = self.rng.integers(0, 256, (256, 256), dtype=np.uint8)
        return obs


def test_frames_taken_off_the_skin_are_not_segmented(model) -> None:
    seen: list[bool] = []
    off: list[np.ndarray] = []

    def seg(frame):
        seen.append(bool(np.any(frame)))
        return segment(frame)

    def hook(rig, policy, report):
        if report.stage is Stage.S1 and report.waypoint == 3:
            rig.skin_drop_m = 0.012  # S1 loses contact for a few ticks; the admittance presses
        if report.mask is not None and not rig.observe().in_contact:
            off.append(report.mask)

    result, _ = _run(model, _NoisyAirRig(seed=7), hook=hook, seg=seg)
    assert off  # S1 went on (and computed ξ) off the skin
    assert result.outcome is Outcome.COMPLETED, result.message
    assert seen and all(seen)  # the segmenter only ever got frames taken on the skin
    assert not any(m.any() for m in off)


def test_a_path_that_never_meets_eq1_goes_back_to_its_best_waypoint(model) -> None:
    # e_c so tight that no waypoint meets Eq. (1): the paper's scan would fail at the path's end
    result, reports = _run(model, FakeRig(seed=1), config=ScanConfig(e_c=1e-9))
    assert result.outcome is Outcome.COMPLETED, result.message
    assert result.switch_fallback and result.final_phase >= 0.98
    s1 = [r for r in reports if r.stage is Stage.S1]
    n = max(r.waypoint for r in s1) + 1
    assert [r.waypoint for r in s1[:n]] == list(range(n))  # the whole path out, first
    best = int(np.argmin([r.xi_error for r in s1[:n]]))
    assert best < n - 5  # the liver was seen mid-path, not at its end
    back = s1[n:]
    assert [r.waypoint for r in back] == list(range(n - 2, best - 1, -1))
    assert all("back to its best waypoint" in r.message for r in s1[n - 1 : -1])
    switch = back[-1]
    assert result.switch_waypoint == switch.waypoint == best
    assert result.stage_switch_tick == switch.tick
    assert switch.xi_error <= ScanConfig().e_fallback
    assert "S2 starts at its best waypoint" in switch.message
    assert any(r.stage is Stage.S2 for r in reports)


def test_without_the_fallback_the_path_end_fails_as_in_the_paper(model) -> None:
    rig = FakeRig(seed=1)
    result, reports = _run(model, rig, config=ScanConfig(e_c=1e-9, e_fallback=0.0))
    assert result.outcome is Outcome.NO_SWITCH and not result.switch_fallback
    assert "best" in result.message and result.switch_waypoint == -1
    assert not any("back to" in r.message for r in reports)
    _assert_retracted(rig)
    # a best waypoint farther from ξ_r than the fallback allows: no way back either
    result, reports = _run(model, FakeRig(seed=1), config=ScanConfig(e_c=1e-9, e_fallback=1e-6))
    assert result.outcome is Outcome.NO_SWITCH
    assert not any("back to" in r.message for r in reports)
    with pytest.raises(ValueError, match="e_fallback"):
        ScanConfig(e_fallback=-0.1)


def test_the_fallback_changes_nothing_in_a_scan_that_meets_eq1(model) -> None:
    runs = [
        _run(model, FakeRig(seed=3), config=ScanConfig(e_fallback=f), seed=3) for f in (0.0, 0.08)
    ]
    (a, ra), (b, rb) = runs
    assert a.outcome is b.outcome is Outcome.COMPLETED and not b.switch_fallback
    assert a.switch_waypoint == b.switch_waypoint and len(ra) == len(rb)
    for x, y in zip(ra, rb, strict=True):
        assert (x.command is None) == (y.command is None)
        if x.command is not None:
            np.testing.assert_array_equal(x.command, y.command)
