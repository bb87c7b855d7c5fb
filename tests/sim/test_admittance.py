"""Kalman filter and Eqs. (19)–(20): stability at the servo rate, force regulation on the rig."""

import numpy as np
import pytest

from sim.admittance import Admittance, AdmittanceConfig, WrenchKalman
from sim.rig import SimRig


def test_kalman_filter_reduces_noise_and_is_unbiased():
    rng = np.random.default_rng(0)
    kf = WrenchKalman()
    kf.reset()
    truth = np.array([1.0, -2.0, 14.0, 0.01, 0.0, -0.02])
    sigma = np.array([0.2, 0.2, 0.2, 0.004, 0.004, 0.004])
    noisy = truth + rng.normal(0.0, 1.0, (3000, 6)) * sigma
    out = np.array([kf.update(z, dt_s=0.008) for z in noisy])
    steady = out[500:, :3]
    np.testing.assert_allclose(steady.mean(axis=0), truth[:3], atol=0.02)
    assert np.all(steady.std(axis=0) < 0.2 / 3)


def _spring_loop(rate_hz: float, seconds: float, stiffness: float = 1500.0) -> np.ndarray:
    """Eq. (19)-(20) against an ideal spring skin at the origin; returns the force history."""
    adm = Admittance(config=AdmittanceConfig())
    dt, z, forces = 1.0 / rate_hz, -0.005, []
    for _ in range(int(seconds * rate_hz)):
        f = stiffness * max(z, 0.0)
        forces.append(f)
        z += adm.step(f, dt_s=dt) * dt
    return np.array(forces)


def test_explicit_euler_is_stable_at_125hz_and_not_at_20hz():
    at_servo = _spring_loop(125.0, 4.0)
    assert at_servo[-50:] == pytest.approx(14.0, abs=1e-3)
    # at 20 Hz the velocity factor 1 - dt D_a / M_a = -9: the probe bangs against its bound
    adm = Admittance(config=AdmittanceConfig(max_speed_m_s=1e9))
    v = [adm.step(0.0, dt_s=0.05) for _ in range(10)]
    assert abs(v[-1]) > 1e6


def _probe_down(rig: SimRig, x_ph: float, lift_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rig.phantom.T_base_phantom[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = rig.phantom.skin_point_base(x_ph, 0.0) + np.array([0.0, 0.0, lift_m])
    return T


@pytest.mark.slow
@pytest.mark.parametrize(("z_reference", "speed_m_s"), [("held", 0.004), ("target", 0.01)])
def test_pressing_converges_to_14n_and_holds_it_while_sliding(z_reference, speed_m_s):
    # "held" (Eq. 20 as printed) pays D_a * speed * slope while sliding up the sloped skin, so
    # it is checked at a slow 4 mm/s; "target" uses the target heights as feed-forward.
    config = AdmittanceConfig(z_reference=z_reference)
    rig = SimRig("A", seed=0, ultrasound=False, admittance=config)
    try:
        rig.command_pose(_probe_down(rig, 0.02, 0.01))  # 1 cm above the skin
        for _ in range(40):
            rig.tick()
        assert not rig.observe().in_contact
        rig.set_admittance(True, force_n=14.0)
        forces, raw, first_contact = [], [], None
        for k in range(120):  # 6 s
            obs = rig.tick()
            forces.append(obs.wrench_filtered[2])
            raw.append(obs.wrench_raw[2])
            if obs.in_contact and first_contact is None:
                first_contact = k
        assert first_contact is not None
        settled = np.array(forces[first_contact + 50 :])  # 2.5 s after first contact
        press_mean, press_std = settled.mean(), settled.std()
        raw_std = np.std(raw[first_contact + 50 :])
        depth_mm = rig.contact.max_indentation_m * 1e3
        # slide 6 cm cranially along the midline, the target moved every tick
        slide, true_slide = [], []
        n = round(0.06 / speed_m_s * 20)
        for k in range(1, n + 1):
            target = _probe_down(rig, 0.02 + 0.06 * k / n, 0.01)
            rig.command_pose(target)
            obs = rig.tick()
            slide.append(obs.wrench_filtered[2])
            true_slide.append(rig.contact.wrench_probe[2])
        slide_ss = np.array(slide[20:])
        x_ph = (rig.phantom.T_phantom_base @ np.r_[obs.T_base_probe[:3, 3], 1.0])[0]
        print(
            f"\n{z_reference}: press: {press_mean:.3f} ± {press_std:.3f} N (filtered), "
            f"raw std {raw_std:.3f} N, indentation {depth_mm:.1f} mm; "
            f"slide: {slide_ss.mean():.3f} ± {slide_ss.std():.3f} N, "
            f"true {np.mean(true_slide[20:]):.3f} ± {np.std(true_slide[20:]):.3f} N"
        )
        assert abs(press_mean - 14.0) < 0.3 and press_std < 0.3
        assert abs(slide_ss.mean() - 14.0) < 0.3 and slide_ss.std() < 0.3
        assert np.all(np.abs(slide_ss - 14.0) < 1.0)
        assert x_ph == pytest.approx(0.08, abs=0.005)  # it really slid
    finally:
        rig.close()
