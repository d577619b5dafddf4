"""``jaxell.geometry.transforms``: look-at cameras, axis-angle and Euler rotations, Umeyama's
similarity and its action on ellipsoids and cameras, against independent constructions."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxell.geometry import (
    Ellipsoid,
    axis_angle,
    ellipsoid_to_dual,
    euler_rotations,
    look_at,
    project_points,
    projection_matrix,
    similarity_camera,
    similarity_ellipsoid,
    umeyama,
)


def _rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("seed", range(5))
def test_recovers_an_exact_similarity(seed):
    rng = np.random.default_rng(seed)
    src = rng.standard_normal((10, 3))
    s, R, t = rng.uniform(0.01, 100.0), _rotation(rng), rng.standard_normal(3) * 10
    s2, R2, t2 = umeyama(src, s * src @ R.T + t)
    np.testing.assert_allclose(s2, s, rtol=1e-10)
    np.testing.assert_allclose(R2, R, atol=1e-10)
    np.testing.assert_allclose(t2, t, atol=1e-8 * max(1.0, s))


def test_least_squares_with_noise_and_a_reflection_free_answer():
    rng = np.random.default_rng(7)
    src = rng.standard_normal((200, 3))
    R = _rotation(rng)
    dst = 2.0 * src @ R.T + 1.0 + 0.01 * rng.standard_normal((200, 3))
    s, R2, t = umeyama(src, dst)
    assert abs(s - 2.0) < 0.01 and np.abs(R2 - R).max() < 0.01
    # A mirrored target still gives a proper rotation.
    _, Rm, _ = umeyama(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(Rm) > 0
    # Without scale: a rigid motion.
    s1, R1, _ = umeyama(src, src @ R.T, with_scale=False)
    assert s1 == 1.0 and np.abs(R1 - R).max() < 1e-10


def test_bad_input():
    with pytest.raises(ValueError, match="src and dst"):
        umeyama(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=">= 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(line, line)


def test_look_at_follows_the_pixel_convention_and_rolls():
    # Camera at the origin looking along +y with z up: a point ahead and above the axis is
    # imaged above the principal point (smaller y), one to the right at larger x.
    R, t = look_at(np.zeros(3), [0.0, 1.0, 0.0])
    np.testing.assert_allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    x, depth = project_points(projection_matrix(K, R, t), np.array([[0.0, 2.0, 0.5], [0.5, 2, 0]]))
    np.testing.assert_allclose(x, [[320.0, 115.0], [445.0, 240.0]], atol=1e-9)
    np.testing.assert_allclose(depth, [2.0, 2.0])
    # A roll of +90° turns the camera's x axis onto its former y axis.
    Rr, tr = look_at([1.0, 2, 3], [0.0, 0, 0], roll=np.pi / 2)
    R0, _ = look_at([1.0, 2, 3], [0.0, 0, 0])
    np.testing.assert_allclose(Rr[0], -R0[1], atol=1e-12)
    np.testing.assert_allclose(-Rr.T @ tr, [1.0, 2, 3], atol=1e-12)
    # Batched: the same as one by one.
    eyes = np.array([[1.0, 2, 3], [-2.0, 1, 0.5]])
    Rb, tb = look_at(eyes, np.zeros(3))
    for i, e in enumerate(eyes):
        np.testing.assert_array_equal(Rb[i], look_at(e, np.zeros(3))[0])
    with pytest.raises(ValueError, match="coincide"):
        look_at(np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="parallel"):
        look_at(np.zeros(3), [0.0, 0, 2])


@pytest.mark.parametrize("seed", range(3))
def test_axis_angle_and_euler_rotations_match_scipy(seed):
    rng = np.random.default_rng(seed)
    axis, angle = rng.normal(size=3), rng.uniform(-np.pi, np.pi)
    want = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    np.testing.assert_allclose(axis_angle(axis * 3.0, angle), want, atol=1e-12)
    a, b, c = rng.uniform(-np.pi, np.pi, (3, 5))
    # R_z(γ) R_y(β) R_x(α): extrinsic x, then y, then z.
    want = Rotation.from_euler("xyz", np.stack([a, b, c], -1)).as_matrix()
    np.testing.assert_allclose(euler_rotations(a, b, c), want, atol=1e-12)
    with pytest.raises(ValueError, match="non-zero"):
        axis_angle(np.zeros(3), 1.0)


def test_similarity_moves_ellipsoids_and_cameras_consistently():
    """After moving the world by X ↦ s R X + t, the moved camera sees the moved ellipsoid
    exactly as the original camera saw the original one (the dual conics agree)."""
    rng = np.random.default_rng(3)
    s, Rs, ts = 2.5, _rotation(rng), rng.normal(size=3)
    q = Ellipsoid(
        rng.normal(size=(2, 3)), rng.uniform(0.2, 0.5, (2, 3)), np.stack([_rotation(rng)] * 2)
    )
    R, t = look_at([4.0, 1.0, 2.0], np.zeros(3))
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    R2, C2 = similarity_camera(R, t, s, Rs, ts)
    np.testing.assert_allclose(C2, s * Rs @ (-R.T @ t) + ts, atol=1e-12)
    q2 = similarity_ellipsoid(q, s, Rs, ts)
    for P, e in ((projection_matrix(K, R, t), q), (projection_matrix(K, R2, -R2 @ C2), q2)):
        C = np.asarray(P) @ np.asarray(ellipsoid_to_dual(e)) @ np.asarray(P).T
        C = C / -C[..., 2:3, 2:3]
        if e is q:
            want = C
    np.testing.assert_allclose(C, want, rtol=1e-9, atol=1e-9)
