"""Phantom geometry: markers, placements, anatomy sizes, the standard plane, breathing."""

from __future__ import annotations

import numpy as np
import pytest

from sim.anatomy import (
    ANATOMY_VERSION,
    STANDARD_PLANE_Y_M,
    XIPHOID_X_M,
    Grid,
    Tissue,
    clear_anatomy_cache,
    load_anatomy,
)
from sim.contact import SkinContact, static_force_z
from sim.errors import PlacementError, SimError
from sim.phantom import CONTACT_INDENTATION_M, WORKING_FORCE_N, Phantom


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return Phantom("A")


def column_labels(ph: Phantom, x: float, y: float, dz: float = 0.0005) -> tuple[np.ndarray, float]:
    """Labels along a vertical line from the skin down (phantom frame) and the skin height."""
    h = float(ph.skin_height_phantom(np.array(x), np.array(y)))
    z = np.arange(h - dz / 2, 0.0, -dz)
    pts = np.stack([np.full_like(z, x), np.full_like(z, y), z, np.ones_like(z)], axis=1)
    return ph.labels_at_base((pts @ ph.T_base_phantom.T)[:, :3]), h


def test_markers_on_the_skin_where_expected(phantom: Phantom) -> None:
    m = phantom.markers_phantom_xy()
    assert m["navel"] == (0.0, 0.0)
    assert m["left_nipple"][0] == pytest.approx(0.27) and m["left_nipple"][1] == pytest.approx(0.1)
    assert m["right_nipple"][1] == pytest.approx(-0.1)
    for p in phantom.markers_base().values():
        z_skin, _ = phantom.skin_surface_base(p[None, :2])
        assert p[2] == pytest.approx(float(z_skin[0]))
    navel = phantom.markers_base()["navel"]
    assert navel[:2] == pytest.approx([-0.12, 0.30])


def test_wall_layers_and_left_lobe_depth_and_thickness(phantom: Phantom) -> None:
    lab, _ = column_labels(phantom, 0.14, STANDARD_PLANE_Y_M)
    dz = 0.0005
    assert lab[2] == Tissue.SKIN  # 1 mm down (1 mm voxels)
    first = {t: int(np.argmax(lab == t)) * dz for t in (Tissue.FAT, Tissue.MUSCLE, Tissue.LIVER)}
    assert first[Tissue.FAT] < first[Tissue.MUSCLE] < first[Tissue.LIVER]
    assert 0.02 <= first[Tissue.LIVER] <= 0.04  # left lobe 2–4 cm under the skin
    thickness = max(
        (column_labels(phantom, x, STANDARD_PLANE_Y_M)[0] == Tissue.LIVER).sum() * dz
        for x in np.arange(0.12, 0.23, 0.01)
    )
    assert 0.05 <= thickness <= 0.07  # 5–7 cm antero-posterior


def test_left_lobe_crosses_the_midline_under_the_xiphoid(phantom: Phantom) -> None:
    for y in (-0.02, 0.0, 0.03, 0.06):
        lab, _ = column_labels(phantom, XIPHOID_X_M, y)
        assert (lab == Tissue.LIVER).any(), y
    lab, _ = column_labels(phantom, XIPHOID_X_M, 0.14)
    assert not (lab == Tissue.LIVER).any()


def test_bones_vessels_gallbladder_aorta_and_gas_exist(phantom: Phantom) -> None:
    a = load_anatomy()
    labels = set(np.unique(a.fixed)) | set(np.unique(a.organs))
    for t in Tissue:
        assert int(t) in labels, t.name
    lab, _ = column_labels(phantom, 0.10, 0.015)
    assert (lab == Tissue.AORTA).any() and (lab == Tissue.BONE).any()  # aorta in front of spine
    lab, _ = column_labels(phantom, 0.185, 0.0)
    assert (lab == Tissue.CARTILAGE).any()  # xiphoid


def test_standard_plane_lies_in_the_left_lobe(phantom: Phantom) -> None:
    T = phantom.standard_plane_base()
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
    F = phantom.T_phantom_base @ T
    assert F[1, 3] == pytest.approx(STANDARD_PLANE_Y_M)
    assert F[:3, 1] == pytest.approx([0.0, -1.0, 0.0])  # image plane sagittal: y_P ⟂ it
    assert F[2, 2] < -0.9 and F[0, 2] > 0.1  # beam into the body, tilted cranially
    depth = float(phantom.pressed_depth_m(phantom.standard_plane_base(indentation_m=0.0)))
    contact = F[:3, 3] - depth * F[:3, 2]  # face centre before pressing
    assert float(phantom.skin_height_phantom(contact[0], contact[1])) == pytest.approx(contact[2])
    axis = T[:3, 3] + np.outer(np.linspace(0.0, 0.10, 201), R[:, 2])
    labels = phantom.labels_at_base(axis)
    assert (labels == Tissue.LIVER).sum() * 0.0005 > 0.02  # > 2 cm of liver on the centre line


@pytest.mark.parametrize("placement", ["A", "B", "-0.03,0.25,6"])
def test_standard_plane_is_where_the_skin_pushes_back_with_the_working_force(
    placement: str,
) -> None:
    ph = Phantom(placement)
    T = ph.standard_plane_base()
    f = float(static_force_z(ph.skin_surface_base, T))
    assert f == pytest.approx(WORKING_FORCE_N, abs=0.01)
    # the contact model at rest agrees (the stateful model, not the vectorised twin)
    contact = SkinContact(ph.skin_surface_base)
    assert float(contact.evaluate(T, dt_s=0.0).wrench_probe[2]) == pytest.approx(f, abs=1e-9)
    # the nominal constant stays the depth the contact model gives on the plane
    depth = float(ph.pressed_depth_m(ph.standard_plane_base(indentation_m=0.0)))
    assert depth == pytest.approx(CONTACT_INDENTATION_M, abs=1e-4)
    # the old fixed 9 mm was 2.2 mm shallow: that pose pushes back with far less than F_d
    shallow = float(
        static_force_z(ph.skin_surface_base, ph.standard_plane_base(indentation_m=0.009))
    )
    assert shallow < WORKING_FORCE_N - 3.0


def test_static_force_is_the_contact_models_at_rest(phantom: Phantom) -> None:
    rng = np.random.default_rng(0)
    R0 = phantom.longitudinal_orientation_base(10.0)
    poses = []
    for _ in range(6):
        x, y = rng.uniform(0.0, 0.2), rng.uniform(-0.06, 0.06)
        T = phantom.probe_on_skin_base(x, y, R0, indentation_m=rng.uniform(-0.002, 0.015))
        poses.append(T)
    batch = static_force_z(phantom.skin_surface_base, np.stack(poses))
    contact = SkinContact(phantom.skin_surface_base)
    for T, f in zip(poses, batch, strict=True):
        contact.reset()
        assert float(contact.evaluate(T, dt_s=0.0).wrench_probe[2]) == pytest.approx(f, abs=1e-9)


def test_pressed_depth_inverts_the_static_force(phantom: Phantom) -> None:
    R = phantom.longitudinal_orientation_base(0.0)
    T = np.stack([phantom.probe_on_skin_base(x, 0.0, R, indentation_m=0.0) for x in (0.0, 0.1)])
    for force in (5.0, 14.0, 20.0):
        d = phantom.pressed_depth_m(T, force_n=force)
        pressed = T.copy()
        pressed[:, :3, 3] += d[:, None] * T[:, :3, 2]
        assert static_force_z(phantom.skin_surface_base, pressed) == pytest.approx(force, abs=1e-3)
    with pytest.raises(SimError, match="does not push back"):
        lifted = T[0].copy()
        lifted[2, 3] += 0.1
        phantom.pressed_depth_m(lifted)
    with pytest.raises(SimError, match="must be finite"):
        phantom.pressed_depth_m(T[0], force_n=-1.0)


def test_placements_move_the_whole_phantom() -> None:
    a, b = Phantom("A"), Phantom("B")
    rng = np.random.default_rng(0)
    pts_ph = np.column_stack(
        [rng.uniform(0.0, 0.25, 2000), rng.uniform(-0.15, 0.15, 2000), rng.uniform(0, 0.2, 2000)]
    )
    h = np.c_[pts_ph, np.ones(len(pts_ph))]
    la = a.labels_at_base((h @ a.T_base_phantom.T)[:, :3])
    lb = b.labels_at_base((h @ b.T_base_phantom.T)[:, :3])
    assert np.mean(la == lb) > 0.999
    Fa = a.T_phantom_base @ a.standard_plane_base()
    Fb = b.T_phantom_base @ b.standard_plane_base()
    assert np.allclose(Fa, Fb, atol=1e-9)
    assert np.linalg.norm(a.standard_plane_base()[:3, 3] - b.standard_plane_base()[:3, 3]) > 0.05


def test_patient_scale_scales_the_anatomy() -> None:
    a, big = Phantom("A"), Phantom("A", scale=1.1)
    pa = a.T_phantom_base @ a.standard_plane_base(indentation_m=0.0)
    pb = big.T_phantom_base @ big.standard_plane_base(indentation_m=0.0)
    assert pb[:3, 3] == pytest.approx(1.1 * pa[:3, 3])
    pt = np.array([0.15, 0.0, 0.15])
    la = a.labels_at_base((a.T_base_phantom @ np.r_[pt, 1])[:3])
    lb = big.labels_at_base((big.T_base_phantom @ np.r_[1.1 * pt, 1])[:3])
    assert la == lb


def test_breathing_moves_the_liver_not_the_wall() -> None:
    ph = Phantom("A", breathing_amplitude_mm=15.0, breathing_period_s=4.0)
    rng = np.random.default_rng(1)
    pts_ph = np.column_stack(
        [rng.uniform(0.05, 0.3, 5000), rng.uniform(-0.15, 0.1, 5000), rng.uniform(0.03, 0.22, 5000)]
    )
    pts = (np.c_[pts_ph, np.ones(len(pts_ph))] @ ph.T_base_phantom.T)[:, :3]
    rest, insp, again = (ph.labels_at_base(pts, t) for t in (0.0, 2.0, 4.0))
    assert np.array_equal(rest, again)
    liver_rest, liver_insp = rest == Tissue.LIVER, insp == Tissue.LIVER
    assert (liver_rest != liver_insp).sum() > 50
    # the liver moves caudally: its mean x drops by about the amplitude
    shift = pts_ph[liver_insp, 0].mean() - pts_ph[liver_rest, 0].mean()
    assert -0.02 < shift < -0.005
    wall = np.isin(rest, [Tissue.SKIN, Tissue.FAT, Tissue.MUSCLE, Tissue.BONE])
    assert np.array_equal(rest[wall], insp[wall])
    assert np.array_equal(Phantom("A").labels_at_base(pts, 2.0), rest)  # off by default


def test_bad_inputs_raise_clear_errors() -> None:
    with pytest.raises(PlacementError, match="unknown phantom placement"):
        Phantom("C")
    with pytest.raises(PlacementError, match="scale"):
        Phantom("A", scale=2.0)
    with pytest.raises(PlacementError, match="breathing amplitude"):
        Phantom("A", breathing_amplitude_mm=-1.0)
    with pytest.raises(PlacementError, match="breathing period"):
        Phantom("A", breathing_period_s=0.0)
    with pytest.raises(SimError, match=r"shape \(\.\.\., 3\)"):
        Phantom("A").labels_at_base(np.zeros((4, 2)))


def test_anatomy_builds_without_a_cache_and_reads_it_back(
    tmp_path: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    fine = load_anatomy()  # the 1 mm anatomy, from the user cache
    monkeypatch.setenv("LIVERSCAN_CACHE", str(tmp_path))
    coarse = Grid(origin_m=(-0.164, -0.18, -0.004), spacing_m=0.004, shape=(131, 90, 59))
    clear_anatomy_cache()
    try:
        built = load_anatomy(coarse)
        files = list(tmp_path.glob(f"anatomy-v{ANATOMY_VERSION}-*.npz"))  # type: ignore[attr-defined]
        assert len(files) == 1
        clear_anatomy_cache()
        read = load_anatomy(coarse)
        assert np.array_equal(built.fixed, read.fixed)
        assert np.array_equal(built.organs, read.organs)
        # the coarse voxelisation agrees with the 1 mm one away from boundaries
        rng = np.random.default_rng(2)
        pts = np.column_stack(
            [
                rng.uniform(-0.1, 0.3, 3000),
                rng.uniform(-0.15, 0.15, 3000),
                rng.uniform(0, 0.2, 3000),
            ]
        )
        assert np.mean(built.sample(pts)[0] == fine.sample(pts)[0]) > 0.8
    finally:
        clear_anatomy_cache()


def test_the_skin_query_in_one_call_gives_the_values_of_separate_calls() -> None:
    """`skin_surface_base` stacks the height and the normal's four samples into one call; the
    values must be those of the five calls it replaces, sign bits included."""
    from sim.phantom import SKIN_NORMAL_STEP_M

    rng = np.random.default_rng(5)
    for placement, scale in (("A", 1.0), ("B", 0.8), ("-0.08,0.27,8", 1.2)):
        ph = Phantom(placement, scale=scale)
        xy = rng.uniform(-0.3, 0.3, size=(400, 2))  # on and off the body
        x, y, h = xy[:, 0], xy[:, 1], SKIN_NORMAL_STEP_M
        dzdx = (ph.skin_height_phantom(x + h, y) - ph.skin_height_phantom(x - h, y)) / (2 * h)
        dzdy = (ph.skin_height_phantom(x, y + h) - ph.skin_height_phantom(x, y - h)) / (2 * h)
        n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
        got = ph.skin_normal_phantom(x, y)
        assert np.array_equal(got, n) and np.array_equal(np.signbit(got), np.signbit(n))
        xy_base = (xy - ph.T_phantom_base[:2, 3]) @ ph.T_phantom_base[:2, :2]
        z_b, n_b = ph.skin_surface_base(xy_base)
        xy_ph = xy_base @ ph.T_phantom_base[:2, :2].T + ph.T_phantom_base[:2, 3]
        z_ref = ph.skin_height_phantom(xy_ph[:, 0], xy_ph[:, 1]) + ph.T_base_phantom[2, 3]
        assert np.array_equal(z_b, z_ref)
        assert np.array_equal(
            n_b, ph.skin_normal_phantom(xy_ph[:, 0], xy_ph[:, 1]) @ ph.T_base_phantom[:3, :3].T
        )
    # a scalar x against an array of y broadcasts as the separate calls did
    ys = np.linspace(-0.1, 0.1, 7)
    assert np.array_equal(
        ph.skin_normal_phantom(np.float64(0.02), ys), ph.skin_normal_phantom(np.full(7, 0.02), ys)
    )
