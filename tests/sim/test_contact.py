"""Skin contact: force grows with indentation depth, friction opposes sliding, F/T noise."""

import numpy as np
import pytest

from sim.contact import FTSensor, SkinContact, SkinContactConfig, probe_face_points


def flat_skin(height_m: float = 0.0):
    def surface(xy):
        n = np.zeros((*xy.shape[:-1], 3))
        n[..., 2] = 1.0
        return np.full(xy.shape[:-1], height_m), n

    return surface


def probe_down_at(z_m: float, x_m: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x_m, 0.0, z_m]
    return T


def test_no_force_above_the_skin():
    state = SkinContact(flat_skin()).evaluate(probe_down_at(0.002), dt_s=0.0)
    assert not state.in_contact
    np.testing.assert_array_equal(state.wrench_probe, np.zeros(6))
    assert state.coupled_fraction == 0.0


def test_force_depends_on_depth_and_reaches_full_face_stiffness():
    cfg = SkinContactConfig()
    depths = np.linspace(0.0005, 0.03, 30)
    forces = np.array(
        [
            SkinContact(flat_skin(), config=cfg)
            .evaluate(probe_down_at(-d), dt_s=0.0)
            .wrench_probe[2]
            for d in depths
        ]
    )
    assert np.all(np.diff(forces) > 0)  # deeper presses harder
    assert forces[0] > 0  # pressing: +f_z in P (z into the body)
    # once the whole convex face is in (edge rise = 10 mm), the slope is the full stiffness
    slope = np.polyfit(depths[-8:], forces[-8:], 1)[0]
    assert slope == pytest.approx(cfg.stiffness_n_per_m, rel=1e-6)
    # convex face: stiffer as more of the face touches (Hertz-like at small depth)
    assert forces[5] / depths[5] < forces[-1] / depths[-1]


def test_damping_resists_pressing_in():
    contact = SkinContact(flat_skin())
    static = SkinContact(flat_skin()).evaluate(probe_down_at(-0.005), dt_s=0.0).wrench_probe[2]
    contact.evaluate(probe_down_at(-0.004), dt_s=0.0)
    moving = contact.evaluate(probe_down_at(-0.005), dt_s=0.01).wrench_probe[2]  # 0.1 m/s in
    assert moving > static


def test_friction_opposes_sliding():
    contact = SkinContact(flat_skin())
    contact.evaluate(probe_down_at(-0.008, x_m=0.0), dt_s=0.0)
    state = contact.evaluate(probe_down_at(-0.008, x_m=0.0001), dt_s=0.01)  # +x base, 1 cm/s
    cfg = SkinContactConfig()
    # skin drags the probe towards -x base; the probe pushes the tissue along +x (P x = base x)
    assert state.force_base[0] < 0
    assert state.wrench_probe[0] > 0
    assert abs(state.force_base[0]) <= cfg.friction_coeff * state.force_base[2] + 1e-9


def test_face_points_on_the_arc():
    pts = probe_face_points()
    assert pts[:, 2].max() == pytest.approx(0.0)  # apex at P
    assert pts[:, 2].min() == pytest.approx(-(0.05 - np.sqrt(0.05**2 - 0.03**2)))


def test_ft_noise_is_seeded_and_about_0p2_newton():
    a = FTSensor(np.random.default_rng(4))
    b = FTSensor(np.random.default_rng(4))
    w = np.array([0.0, 0.0, 14.0, 0.0, 0.0, 0.0])
    ra = np.array([a.read(w) for _ in range(4000)])
    rb = np.array([b.read(w) for _ in range(4000)])
    np.testing.assert_array_equal(ra, rb)
    assert ra[:, :3].std(axis=0) == pytest.approx([0.2] * 3, rel=0.06)
    assert ra[:, 2].mean() == pytest.approx(14.0, abs=0.02)
