"""Quaternion maths: identities, Riemannian mean, distance, matrix conversions."""

import numpy as np
import pytest

from learner.manifold import IDENTITY_QUAT as IDENTITY
from learner.manifold import (
    QuaternionError,
    angular_distance,
    exp_map,
    log_map,
    matrix_from_quat,
    quat_canonical,
    quat_conjugate,
    quat_exp,
    quat_from_matrix,
    quat_log,
    quat_multiply,
    quat_normalize,
    riemannian_mean,
)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    return quat_normalize(rng.standard_normal((n, 4)))


def random_tangent(rng: np.random.Generator, n: int, max_norm: float) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * rng.uniform(0.0, max_norm, (n, 1))


def test_product_conjugate_and_matrix_agree() -> None:
    rng = np.random.default_rng(0)
    q1, q2 = random_quats(rng, 200), random_quats(rng, 200)
    # q * conj(q) is the identity; the product composes rotation matrices.
    np.testing.assert_allclose(
        quat_canonical(quat_multiply(q1, quat_conjugate(q1))),
        np.tile([1, 0, 0, 0], (200, 1)),
        atol=1e-12,
    )
    np.testing.assert_allclose(
        matrix_from_quat(quat_multiply(q1, q2)),
        matrix_from_quat(q1) @ matrix_from_quat(q2),
        atol=1e-12,
    )


def test_exp_log_round_trips() -> None:
    rng = np.random.default_rng(1)
    q, q_ref = random_quats(rng, 500), random_quats(rng, 500)
    np.testing.assert_allclose(
        quat_canonical(exp_map(log_map(q, q_ref), q_ref)), quat_canonical(q), atol=1e-12
    )
    # Log(Exp(v)) = v on the injectivity domain ‖v‖ < π/2 (half-angle convention of Eq. 2).
    v = random_tangent(rng, 500, np.pi / 2 - 1e-6)
    np.testing.assert_allclose(log_map(exp_map(v, q_ref), q_ref), v, atol=1e-10)
    np.testing.assert_allclose(quat_log(quat_exp(v)), v, atol=1e-10)
    # Tiny tangent vectors: no 0/0.
    tiny = np.array([[1e-14, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(quat_log(quat_exp(tiny)), tiny, atol=1e-20)


def test_log_is_sign_invariant_and_half_angle() -> None:
    rng = np.random.default_rng(2)
    q, q_ref = random_quats(rng, 100), random_quats(rng, 100)
    np.testing.assert_allclose(log_map(q, q_ref), log_map(-q, q_ref), atol=1e-14)
    np.testing.assert_allclose(log_map(q, q_ref), log_map(q, -q_ref), atol=1e-14)
    assert np.all(np.linalg.norm(log_map(q, q_ref), axis=1) <= np.pi / 2 + 1e-12)
    # A rotation of 0.6 rad about z is ζ = 0.3 ẑ relative to the identity.
    qz = np.array([np.cos(0.3), 0, 0, np.sin(0.3)])
    np.testing.assert_allclose(log_map(qz, [1, 0, 0, 0]), [0, 0, 0.3], atol=1e-14)


def test_riemannian_mean_recovers_centre_and_ignores_signs() -> None:
    rng = np.random.default_rng(3)
    centre = random_quats(rng, 1)[0]
    spread = random_tangent(rng, 400, 0.3)
    spread -= spread.mean(axis=0)  # exactly centred in the tangent space at `centre`
    qs = exp_map(spread, centre)
    mean = riemannian_mean(qs)
    assert angular_distance(mean, centre) < 1e-3
    flipped = qs * rng.choice([-1.0, 1.0], size=(400, 1))
    np.testing.assert_allclose(riemannian_mean(flipped), mean, atol=1e-9)
    # Noisy samples: the mean is close to the centre (statistically, ~ spread/sqrt(N)).
    noisy = exp_map(random_tangent(rng, 400, 0.2), centre)
    assert angular_distance(riemannian_mean(noisy), centre) < 0.03


def test_angular_distance_eq23() -> None:
    q_ref = np.array([1.0, 0, 0, 0])
    angle = 0.7
    q = np.array([np.cos(angle / 2), np.sin(angle / 2), 0, 0])
    assert angular_distance(q, q_ref) == pytest.approx(angle)
    assert angular_distance(-q, q_ref) == pytest.approx(angle)
    # Literal Eq. (23) on S^3: q * q̄ = [-1, 0, 0, 0] is 2π away.
    assert angular_distance(-q_ref, q_ref, double_cover=True) == pytest.approx(2 * np.pi)
    assert angular_distance(-q_ref, q_ref) == pytest.approx(0.0)


def test_matrix_round_trip_all_branches() -> None:
    rng = np.random.default_rng(4)
    q = quat_canonical(random_quats(rng, 1000))
    # Include 180° rotations about each axis (w = 0), where the trace branch fails.
    q = np.vstack([q, np.eye(4)[1:]])
    R = matrix_from_quat(q)
    np.testing.assert_allclose(
        np.swapaxes(R, 1, 2) @ R, np.tile(np.eye(3), (1003, 1, 1)), atol=1e-12
    )
    back = quat_from_matrix(R)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_bad_inputs_raise() -> None:
    with pytest.raises(QuaternionError, match=r"\(\.\.\., 4\)"):
        quat_normalize(np.zeros(3))
    with pytest.raises(QuaternionError, match="zero quaternion"):
        quat_normalize(np.zeros(4))
    with pytest.raises(QuaternionError, match="NaN"):
        log_map([np.nan, 0, 0, 0], [1, 0, 0, 0])
    with pytest.raises(QuaternionError, match="not a rotation"):
        quat_from_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(QuaternionError, match=r"\(\.\.\., 3\)"):
        quat_exp(np.zeros(4))


# ---- against scipy's Rotation (a second implementation) --------------------------------------


def test_log_exp_against_scipy_rotvec() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    r, r_ref = Rotation.random(300, rng=rng), Rotation.random(300, rng=rng)
    q = r.as_quat(scalar_first=True)  # not canonical: half of them have w < 0
    q_ref = r_ref.as_quat(scalar_first=True)
    # Eq. (2) is half the rotation vector, whichever of ±q is given
    np.testing.assert_allclose(quat_log(q), r.as_rotvec() / 2, atol=1e-12)
    np.testing.assert_allclose(quat_log(-q), r.as_rotvec() / 2, atol=1e-12)
    rel = r * r_ref.inv()  # q * q̄_ref
    np.testing.assert_allclose(log_map(q, q_ref), rel.as_rotvec() / 2, atol=1e-12)
    # Eqs. (14)-(15): Exp(v) is the rotation by 2v, composed on the left of q_ref
    v = random_tangent(rng, 300, np.pi / 2)
    expected = Rotation.from_rotvec(2 * v) * r_ref
    np.testing.assert_allclose(
        matrix_from_quat(exp_map(v, q_ref)), expected.as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        quat_exp(v),
        Rotation.from_rotvec(2 * v).as_quat(canonical=True, scalar_first=True),
        atol=1e-12,
    )
    # Eq. (23): the rotation angle between q and q_ref
    np.testing.assert_allclose(angular_distance(q, q_ref), rel.magnitude(), atol=1e-12)


def test_log_exp_and_distance_near_zero_and_pi() -> None:
    from scipy.spatial.transform import Rotation

    axis = np.array([0.6, 0.0, 0.8])
    for angle in (1e-8, 1e-12):
        q = Rotation.from_rotvec(angle * axis).as_quat(scalar_first=True)
        np.testing.assert_allclose(quat_log(q), angle * axis / 2, rtol=1e-9, atol=0)
        assert angular_distance(q, IDENTITY) == pytest.approx(angle, rel=1e-9)
        R = matrix_from_quat(q)
        assert 2 * np.linalg.norm(quat_log(quat_from_matrix(R))) == pytest.approx(angle, rel=1e-6)
    for delta in (0.0, 1e-9, 1e-6):
        angle = np.pi - delta
        q = Rotation.from_rotvec(angle * axis).as_quat(scalar_first=True)
        v = quat_log(q)
        assert 2 * np.linalg.norm(v) == pytest.approx(angle, abs=1e-12)
        assert angular_distance(q, IDENTITY) == pytest.approx(angle, abs=1e-12)
        # the tangent vector may flip sign at π (q and -q), the rotation does not
        np.testing.assert_allclose(
            matrix_from_quat(quat_exp(v)),
            Rotation.from_rotvec(angle * axis).as_matrix(),
            atol=1e-12,
        )


def test_riemannian_mean_of_a_symmetric_cluster_is_its_centre_as_scipy_says() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(6)
    centre = Rotation.random(rng=rng)
    v = random_tangent(rng, 100, 0.4)
    spread = Rotation.from_rotvec(2 * np.vstack([v, -v])) * centre  # symmetric about centre
    qs = spread.as_quat(scalar_first=True) * rng.choice([-1.0, 1.0], size=(200, 1))
    mean = riemannian_mean(qs)
    assert angular_distance(mean, centre.as_quat(scalar_first=True)) < 1e-9
    assert angular_distance(mean, spread.mean().as_quat(scalar_first=True)) < 1e-9
