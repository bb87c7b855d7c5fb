"""The scripted sonographer: start on the search path, end on the standard plane, gentle."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.contact import static_force_z
from sim.errors import SimError
from sim.phantom import CONTACT_INDENTATION_M, WORKING_FORCE_N, Phantom
from sim.sonographer import (
    LIVER_VISIBLE_MIN_PX,
    ScriptedDemo,
    reference_orientation_base,
    scripted_demo,
    scripted_timing,
)
from sim.ultrasound import UltrasoundSim


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return Phantom("A")


@pytest.fixture(scope="module")
def us(phantom: Phantom) -> UltrasoundSim:
    return UltrasoundSim(phantom)


@pytest.fixture(scope="module")
def demos(phantom: Phantom, us: UltrasoundSim) -> list[ScriptedDemo]:
    return [scripted_demo(phantom, seed=s, us=us) for s in range(4)]


def test_starts_where_the_liver_first_appears_with_q_r(
    demos: list[ScriptedDemo], us: UltrasoundSim, phantom: Phantom
) -> None:
    R_ref = reference_orientation_base(phantom)
    for d in demos:
        k = d.start_index
        assert np.allclose(d.T_base_probe[0], d.path_base[k], atol=1e-9)
        assert np.allclose(d.T_base_probe[0][:3, :3], R_ref, atol=1e-9)
        assert us.frame(d.T_base_probe[0]).liver_mask.sum() >= LIVER_VISIBLE_MIN_PX
        assert all(us.frame(T).liver_mask.sum() < LIVER_VISIBLE_MIN_PX for T in d.path_base[:k])
    # q_r: z_P straight down, x_P along the navel → nipple-midpoint direction
    m = phantom.markers_base()
    path = 0.5 * (m["left_nipple"] + m["right_nipple"]) - m["navel"]
    assert R_ref[:, 2] == pytest.approx([0, 0, -1])
    assert R_ref[:2, 0] == pytest.approx(path[:2] / np.linalg.norm(path[:2]))


def test_ends_on_the_standard_plane(demos: list[ScriptedDemo], phantom: Phantom) -> None:
    goal = phantom.standard_plane_base()
    for d in demos:
        end = d.T_base_probe[-1]
        assert np.linalg.norm(end[:3, 3] - goal[:3, 3]) < 0.003
        ang = Rotation.from_matrix(end[:3, :3].T @ goal[:3, :3]).magnitude()
        assert np.degrees(ang) < 3.0


def test_durations_rate_and_speed_limits(demos: list[ScriptedDemo]) -> None:
    for d in demos:
        assert 10.0 <= d.duration_s <= 18.0
        assert np.allclose(np.diff(d.t_s), 1 / 20.0)
        P = d.T_base_probe
        v = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) * d.rate_hz
        R = Rotation.from_matrix(P[:, :3, :3])
        w = (R[:-1].inv() * R[1:]).magnitude() * d.rate_hz
        assert v.max() < 0.1 and w.max() < 0.5
        assert v.max() > 0.005  # it does move


def test_poses_are_pressed_into_the_skin(demos: list[ScriptedDemo], phantom: Phantom) -> None:
    for d in demos:
        F = np.einsum("ij,tjk->tik", phantom.T_phantom_base, d.T_base_probe)
        h = phantom.skin_height_phantom(F[:, 0, 3], F[:, 1, 3])
        indent = h - F[:, 2, 3]
        assert np.all(np.abs(indent - CONTACT_INDENTATION_M) < 0.003)
        # each pose is where the skin pushes back with F_d (± the hand's 0.4 mm depth tremor),
        # and the final hold exactly: that is where the admittance controller holds the probe
        f = static_force_z(phantom.skin_surface_base, d.T_base_probe)
        assert np.all(np.abs(f - WORKING_FORCE_N) < 4.0)
        assert np.abs(f - WORKING_FORCE_N).mean() < 1.0
        assert f[-1] == pytest.approx(WORKING_FORCE_N, abs=0.01)


def test_seeds_differ_and_repeat(
    demos: list[ScriptedDemo], phantom: Phantom, us: UltrasoundSim
) -> None:
    a, b = demos[0], demos[1]
    assert a.duration_s != b.duration_s
    n = min(len(a.t_s), len(b.t_s))
    assert np.abs(a.T_base_probe[:n, :3, 3] - b.T_base_probe[:n, :3, 3]).max() > 0.002
    again = scripted_demo(phantom, seed=0, us=us)
    assert np.array_equal(again.T_base_probe, a.T_base_probe)


def test_placement_b_gives_the_same_demo_in_the_phantom_frame(
    demos: list[ScriptedDemo], phantom: Phantom
) -> None:
    b = Phantom("B")
    d_b = scripted_demo(b, seed=0)
    d_a = demos[0]
    assert len(d_a.t_s) == len(d_b.t_s)
    Fa = np.einsum("ij,tjk->tik", phantom.T_phantom_base, d_a.T_base_probe)
    Fb = np.einsum("ij,tjk->tik", b.T_phantom_base, d_b.T_base_probe)
    assert np.abs(Fa - Fb).max() < 1e-6


def test_bad_rate_raises(phantom: Phantom) -> None:
    with pytest.raises(SimError, match="rate_hz"):
        scripted_demo(phantom, seed=0, rate_hz=0.0)


def test_scripted_timing_is_the_demo_s_own(demos: list[ScriptedDemo]) -> None:
    # the phase bound of `bench enbip --accuracy --loo` reads the timing without building the
    # demo: it must be the demo's (same draws, same order)
    for d in demos:
        timing = scripted_timing(d.seed)
        ends = np.asarray(d.segment_end_s)
        starts = np.r_[0.0, ends[:-1] + timing.pauses]
        np.testing.assert_allclose(ends - starts, timing.durations, atol=1e-9)
        assert d.duration_s == pytest.approx(ends[-1] + timing.hold, abs=0.5 / d.rate_hz)
        assert abs(timing.durations.sum() + timing.pauses.sum() + timing.hold - timing.total) < 1e-9
