"""Image state ξ of binary masks (Sec. 2.1) and the weighted error of Eq. (1)."""

import numpy as np
import pytest

from learner.image_state import (
    IMAGE_STATE_NAMES,
    NOT_VISIBLE,
    ImageStateError,
    image_state,
    image_state_error,
    is_visible,
    reference_image_state,
)


def ellipse(H: int, W: int, cx: float, cy: float, a: float, b: float, theta: float) -> np.ndarray:
    """Filled ellipse; θ from +x towards +y (image y points down), pixel centres at i + 0.5."""
    y, x = np.mgrid[0:H, 0:W] + 0.5
    dx, dy = x - cx, y - cy
    u = dx * np.cos(theta) + dy * np.sin(theta)
    v = -dx * np.sin(theta) + dy * np.cos(theta)
    return (u / a) ** 2 + (v / b) ** 2 <= 1.0


@pytest.mark.parametrize(
    ("H", "W", "cx", "cy", "a", "b", "theta"),
    [
        (256, 256, 120.3, 90.7, 70.0, 30.0, 0.5),
        (200, 320, 200.0, 120.0, 60.0, 20.0, -1.2),
        (256, 256, 128.0, 128.0, 50.0, 49.0, 0.0),
        (128, 256, 60.0, 70.0, 40.0, 15.0, 1.5),
    ],
)
def test_ellipse_features_match_geometry(
    H: int, W: int, cx: float, cy: float, a: float, b: float, theta: float
) -> None:
    xi = image_state(ellipse(H, W, cx, cy, a, b, theta))
    diag = np.hypot(H, W)
    assert xi.shape == (6,) and len(IMAGE_STATE_NAMES) == 6
    assert xi[0] == pytest.approx(np.pi * a * b / (H * W), rel=0.02)
    assert xi[1] == pytest.approx(cx / W, abs=2e-3)
    assert xi[2] == pytest.approx(cy / H, abs=2e-3)
    assert xi[4] == pytest.approx(2 * a / diag, rel=0.02)
    assert xi[5] == pytest.approx(2 * b / diag, rel=0.02)
    if a / b > 1.5:
        assert xi[3] == pytest.approx(theta / np.pi, abs=5e-3)
    else:  # nearly round: the angle is gated towards 0
        assert abs(xi[3]) < 0.05


def round_blob_angles(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    thetas = []
    for _ in range(40):
        r = 40 + rng.uniform(-0.5, 0.5, 2)
        mask = ellipse(
            256, 256, 128 + rng.normal(), 128 + rng.normal(), r[0], r[1], rng.uniform(-np.pi, np.pi)
        )
        thetas.append(image_state(mask)[3])
    return np.array(thetas)


def test_angle_is_continuous_for_round_blobs(monkeypatch: pytest.MonkeyPatch) -> None:
    assert np.max(np.abs(np.diff(round_blob_angles(0)))) < 0.1  # no 90° (0.5) jumps
    # Without the anisotropy gate the principal axis of a round blob jumps around.
    monkeypatch.setattr("learner.image_state.ANGLE_GATE", 1e-9)
    assert np.max(np.abs(np.diff(round_blob_angles(0)))) > 0.4


def test_not_visible_and_weighted_error() -> None:
    empty = np.zeros((64, 64), dtype=np.uint8)
    one = empty.copy()
    one[10, 20] = 1
    for m in (empty, one):
        xi = image_state(m)
        np.testing.assert_array_equal(xi, NOT_VISIBLE)
        assert np.all(np.isfinite(xi)) and not is_visible(xi)
    ref = image_state(ellipse(256, 256, 128, 100, 60, 30, 0.3))
    assert is_visible(ref)
    # A centroid shift of 2 % of the width is "near" under e_c = 0.025, Ω = I; 5 % is not.
    near = image_state(ellipse(256, 256, 128 + 0.02 * 256, 100, 60, 30, 0.3))
    far = image_state(ellipse(256, 256, 128 + 0.05 * 256, 100, 60, 30, 0.3))
    assert image_state_error(near, ref) <= 0.025 < image_state_error(far, ref)
    assert image_state_error(near, ref) == pytest.approx(0.02, abs=3e-3)
    # Ω as diagonal weights and as a matrix agree.
    w = np.array([1, 2, 3, 1, 1, 0.5])
    assert image_state_error(far, ref, w) == pytest.approx(image_state_error(far, ref, np.diag(w)))
    np.testing.assert_allclose(reference_image_state(np.stack([near, far])), (near + far) / 2)


def test_bad_masks_raise() -> None:
    with pytest.raises(ImageStateError, match="2-D"):
        image_state(np.zeros((4, 4, 3), dtype=bool))
    with pytest.raises(ImageStateError, match="dtype"):
        image_state(np.zeros((4, 4), dtype=float))
    with pytest.raises(ImageStateError, match=r"\(6,\)"):
        image_state_error(np.zeros(5), np.zeros(5))
    with pytest.raises(ImageStateError, match="omega"):
        image_state_error(np.zeros(6), np.zeros(6), np.ones(3))
