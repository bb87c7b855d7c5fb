"""Simulated B-mode: coupling, mask, speckle, shadows, breathing, determinism."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim.anatomy import Tissue
from sim.errors import SimError
from sim.phantom import Phantom
from sim.ultrasound import ProbeConfig, UltrasoundSim, _fill_enclosed


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return Phantom("A")


@pytest.fixture(scope="module")
def us(phantom: Phantom) -> UltrasoundSim:
    return UltrasoundSim(phantom, seed=3)


def test_no_contact_shows_only_the_receivers_noise(phantom: Phantom, us: UltrasoundSim) -> None:
    T = phantom.standard_plane_base(indentation_m=-0.02)  # 2 cm above the skin
    f = us.frame(T, t_s=1.0)
    assert f.image.shape == (256, 256) and f.image.dtype == np.uint8
    assert not f.liver_mask.any() and f.coupled_fraction == 0.0
    # no echo: the upper half is black; the deepest samples show the receiver's noise,
    # amplified by the TGC, faint and sparse
    assert f.image[:128].max() == 0
    deep = f.image[-80:]
    assert 0 < (deep > 0).mean() < 0.3 and deep.max() < 80
    # a new noise frame at every time, the same one at the same time
    g = us.frame(T, t_s=1.05)
    assert not np.array_equal(f.image, g.image)
    assert np.array_equal(f.image, us.frame(T, t_s=1.0).image)
    # without receiver noise the frame is black
    quiet = UltrasoundSim(phantom, config=ProbeConfig(receiver_noise=0.0), seed=3).frame(T)
    assert quiet.image.max() == 0


def test_receiver_noise_barely_changes_a_coupled_frame(phantom: Phantom, us: UltrasoundSim) -> None:
    T = phantom.standard_plane_base()
    quiet = UltrasoundSim(phantom, config=ProbeConfig(receiver_noise=0.0), seed=3).frame(T)
    a, b = us.frame(T, t_s=0.0), us.frame(T, t_s=0.05)
    assert np.array_equal(a.liver_mask, quiet.liver_mask)  # the truth does not see the noise
    diff = np.abs(a.image.astype(int) - quiet.image.astype(int))
    assert 0 < diff.mean() < 1.0  # a fraction of a grey level on average
    assert not np.array_equal(a.image, b.image)  # frame to frame, even with the probe still


def test_low_force_couples_only_the_centre_lines(phantom: Phantom, us: UltrasoundSim) -> None:
    R = phantom.longitudinal_orientation_base(0.0)
    light = us.frame(phantom.probe_on_skin_base(0.05, 0.0, R, indentation_m=0.002))
    full = us.frame(phantom.probe_on_skin_base(0.05, 0.0, R, indentation_m=0.009))
    assert 0.1 < light.coupled_fraction < 0.8
    assert full.coupled_fraction > 0.95
    n = len(light.coupling)
    assert light.coupling[n // 2] == 1.0 and light.coupling[0] == 0.0 == light.coupling[-1]
    # the uncoupled edge lines show no echo (the receiver's noise only, in the deepest part),
    # the centre is imaged
    assert light.polar[0, :150].max() == 0 and light.polar[n // 2].mean() > 20
    assert light.polar[0].mean() < 2
    assert (light.image > 0).sum() < 0.8 * (full.image > 0).sum()


def test_standard_plane_shows_the_liver_and_the_mask_covers_it(
    phantom: Phantom, us: UltrasoundSim
) -> None:
    f = us.frame(phantom.standard_plane_base())
    area = f.liver_mask.mean()
    assert 0.05 < area < 0.4
    liver_grey = f.image[f.liver_mask].mean()
    assert 60 < liver_grey < 170  # mid-grey parenchyma
    # within the fan, liver texture is distinct from the (brighter, mottled) surroundings
    pts, inside = us.pixel_points_base(phantom.standard_plane_base())
    labels = phantom.labels_at_base(pts)
    fat = inside & (labels == Tissue.FAT)
    assert f.image[fat].mean() < liver_grey  # hypoechoic subcutaneous fat
    dark = inside & np.isin(labels, [Tissue.AORTA, Tissue.VESSEL, Tissue.GALLBLADDER])
    assert f.image[dark].mean() < 0.5 * liver_grey  # anechoic lumen


def test_mask_equals_labels_sampled_at_the_same_pixels(phantom: Phantom, us: UltrasoundSim) -> None:
    rng = np.random.default_rng(4)
    T0 = phantom.standard_plane_base()
    for _ in range(3):
        T = T0.copy()
        T[:3, 3] += rng.uniform(-0.01, 0.01, 3) * [1, 1, 0.2]
        f = us.frame(T)
        pts, inside = us.pixel_points_base(T)
        labels = phantom.labels_at_base(pts)
        truth = (labels == Tissue.LIVER) & inside
        # the mask is the liver at those pixels plus the vessels inside it; here nothing
        # shadows it, so (almost) all of it
        extra = f.liver_mask & ~truth
        assert set(np.unique(labels[extra]).tolist()) <= {Tissue.VESSEL, Tissue.FASCIA}
        assert extra.sum() < 0.1 * truth.sum()
        assert f.liver_mask.sum() >= 0.9 * truth.sum() > 1000
        assert np.array_equal(us.liver_mask(T), f.liver_mask)  # the mask-only fast path agrees


def test_mask_holds_the_vessels_inside_the_liver(phantom: Phantom, us: UltrasoundSim) -> None:
    T = phantom.standard_plane_base()
    f = us.frame(T)
    pts, inside = us.pixel_points_base(T)
    labels = phantom.labels_at_base(pts)
    vessel = inside & (labels == Tissue.VESSEL)
    held = vessel & f.liver_mask
    assert held.sum() > 20  # the lumens of the left lobe's vessels belong to the liver region
    # they are the dark lumens the image shows inside the liver; the gallbladder stays out
    assert f.image[held].mean() < 0.8 * f.image[f.liver_mask & (labels == Tissue.LIVER)].mean()
    assert not (f.liver_mask & (labels == Tissue.GALLBLADDER)).any()


def test_fill_enclosed_fills_only_holes_of_fillable_cells() -> None:
    region = np.zeros((9, 12), bool)
    region[1:8, 1:11] = True
    region[3:5, 2:4] = False  # a hole of vessel: filled
    region[3:5, 6:8] = False  # a hole with one cell of something else: kept
    region[0:3, 9] = False  # a notch open to the border: kept, even if vessel
    fillable = np.zeros_like(region)
    fillable[3:5, 2:4] = fillable[3:5, 6:8] = fillable[0:3, 9] = True
    fillable[4, 7] = False
    out = _fill_enclosed(region, fillable)
    assert out[3:5, 2:4].all()
    assert not out[3:5, 6:8].any()
    assert not out[0:3, 9].any()
    assert np.array_equal(out & ~region, np.pad(np.ones((2, 2), bool), ((3, 4), (2, 8))))
    assert np.array_equal(
        _fill_enclosed(np.ones((4, 4), bool), fillable[:4, :4]), np.ones((4, 4), bool)
    )


def test_mask_leaves_out_liver_hidden_in_a_rib_shadow(phantom: Phantom, us: UltrasoundSim) -> None:
    R = phantom.longitudinal_orientation_base(0.0)
    T = phantom.probe_on_skin_base(0.15, -0.115, R)  # a rib crosses the fan
    f = us.frame(T)
    pts, inside = us.pixel_points_base(T)
    labels = phantom.labels_at_base(pts)
    truth = (labels == Tissue.LIVER) & inside
    hidden = truth & ~f.liver_mask
    assert set(np.unique(labels[f.liver_mask & ~truth]).tolist()) <= {Tissue.VESSEL, Tissue.FASCIA}
    assert hidden.sum() > 0.2 * truth.sum()  # a good part of this liver lies in the shadow
    shown = f.liver_mask & truth
    assert f.image[hidden].mean() < 10 < 30 < f.image[shown].mean()
    assert np.array_equal(us.liver_mask(T), f.liver_mask)


def test_speckle_is_tissue_fixed(phantom: Phantom, us: UltrasoundSim) -> None:
    T = phantom.standard_plane_base()
    a, b = us.frame(T), us.frame(T)
    assert np.array_equal(a.image, b.image)
    # translate the probe along x_P (in the image plane) by 8 pixels: the deep image shifts
    k = 8
    T2 = T.copy()
    T2[:3, 3] += T[:3, 0] * k * us.mm_per_px * 1e-3
    c = us.frame(T2)
    rows = slice(90, 150)
    ref = a.image[rows, 80:176].astype(float)

    def ncc(shift: int) -> float:
        moved = c.image[rows, 80 - shift : 176 - shift].astype(float)
        return float(np.corrcoef(ref.ravel(), moved.ravel())[0, 1])

    scores = {s: ncc(s) for s in range(-12, 13)}
    best = max(scores, key=scores.__getitem__)
    assert abs(best - k) <= 1
    assert scores[best] > 0.8 and scores[best] > scores[0] + 0.1
    # a different speckle seed gives different texture, same anatomy
    other = UltrasoundSim(phantom, seed=4).frame(T)
    assert np.array_equal(other.liver_mask, a.liver_mask)
    assert np.mean((other.image != a.image)[a.image > 0]) > 0.5


def test_rib_casts_a_clean_shadow(phantom: Phantom, us: UltrasoundSim) -> None:
    R = phantom.longitudinal_orientation_base(0.0)
    T = phantom.probe_on_skin_base(0.15, -0.115, R)
    f = us.frame(T)
    _, _, pts = us.coupling_and_points(T)
    labels = phantom.labels_at_base(pts)  # (lines, samples)
    first_bone = np.where(
        (labels == Tissue.BONE).any(axis=1), (labels == Tissue.BONE).argmax(1), -1
    )
    shadowed = (first_bone > 0) & (first_bone < 80)
    clear = ~(labels[:, :160] == Tissue.BONE).any(axis=1) & ~(
        labels[:, :160] == Tissue.CARTILAGE
    ).any(1)
    assert shadowed.sum() >= 5 and clear.sum() >= 5
    deep = slice(100, 160)
    assert f.polar[shadowed][:, deep].mean() < 0.25 * f.polar[clear][:, deep].mean()


def test_breathing_moves_the_liver_in_the_image() -> None:
    ph = Phantom("A", breathing_amplitude_mm=15.0, breathing_period_s=4.0)
    sim = UltrasoundSim(ph, seed=0)
    T = ph.standard_plane_base()
    rest, insp = sim.frame(T, t_s=0.0), sim.frame(T, t_s=2.0)
    inter = (rest.liver_mask & insp.liver_mask).sum()
    union = (rest.liver_mask | insp.liver_mask).sum()
    assert inter / union < 0.9
    cols = np.arange(256)
    cx_rest = (rest.liver_mask.sum(0) * cols).sum() / rest.liver_mask.sum()
    cx_insp = (insp.liver_mask.sum(0) * cols).sum() / insp.liver_mask.sum()
    assert cx_insp < cx_rest - 3  # moves caudally: towards -x_P, the left of the image
    # one period later the same tissue (and mask), under another frame of receiver noise
    again = sim.frame(T, t_s=4.0)
    assert np.array_equal(again.liver_mask, rest.liver_mask)
    assert np.abs(again.image.astype(int) - rest.image.astype(int)).mean() < 1.0


def test_same_seed_same_frames(phantom: Phantom) -> None:
    T = phantom.standard_plane_base()
    a = UltrasoundSim(phantom, seed=7).frame(T)
    b = UltrasoundSim(phantom, seed=7).frame(T)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.liver_mask, b.liver_mask)


def test_bad_poses_raise(us: UltrasoundSim) -> None:
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(SimError, match="finite"):
        us.frame(bad)
    with pytest.raises(SimError, match="finite"):
        us.frame(np.eye(3))
    skew = np.eye(4)
    skew[0, 1] = 0.5
    with pytest.raises(SimError, match="orthonormal"):
        us.frame(skew)


@pytest.mark.slow
def test_us_snapshot_command_writes_the_pngs(tmp_path: Path) -> None:
    from server.cli import main

    assert main(["us-snapshot", "--data", str(tmp_path)]) == 0
    out = tmp_path / "reports" / "us-snapshot"
    names = {p.name for p in out.glob("*.png")}
    for n in (
        "standard_plane",
        "no_contact",
        "rib_shadow",
        "demo_start",
        "demo_middle",
        "demo_end",
    ):
        assert f"{n}.png" in names
    import cv2

    air = cv2.imread(str(out / "no_contact.png"), cv2.IMREAD_GRAYSCALE)
    plane = cv2.imread(str(out / "standard_plane.png"), cv2.IMREAD_GRAYSCALE)
    assert air is not None and plane is not None
    assert air.shape == (256, 256) and air[:128].max() == 0 and air.mean() < 1
    assert plane.max() > 100
