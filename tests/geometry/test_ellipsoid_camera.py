"""Ellipsoids, dual quadrics and the projection C* = P Q* Pᵀ against sampled surfaces."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    camera_center,
    det3,
    dual_to_ellipsoid,
    ellipsoid_points,
    ellipsoid_to_dual,
    inv3,
    look_at,
    project_ellipsoid,
    project_points,
    projection_matrix,
)
from tests.geometry._helpers import random_camera_facing, random_ellipsoid, random_rotation


def primal_value(q: Ellipsoid, X):
    """|diag(1/axes) Rᵀ (X − c)|² in NumPy float64: 1 on the surface."""
    R = np.asarray(q.rotation, np.float64)
    d = np.asarray(X, np.float64) - np.asarray(q.center, np.float64)[..., None, :]
    local = np.einsum("...ji,...nj->...ni", R, d) / np.asarray(q.axes, np.float64)[..., None, :]
    return np.sum(local**2, axis=-1)


def ellipse_value(e: Ellipse, x):
    c = np.asarray(e.center, np.float64)
    a, b = np.asarray(e.axes, np.float64)[..., 0:1], np.asarray(e.axes, np.float64)[..., 1:2]
    th = np.asarray(e.angle, np.float64)[..., None]
    d = np.asarray(x, np.float64) - c[..., None, :]
    u = d[..., 0] * np.cos(th) + d[..., 1] * np.sin(th)
    v = -d[..., 0] * np.sin(th) + d[..., 1] * np.cos(th)
    return (u / a) ** 2 + (v / b) ** 2


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_dual_quadric_round_trip(rng, dtype, tol, shape):
    q = random_ellipsoid(rng, shape, dtype)
    Q = ellipsoid_to_dual(q)
    assert Q.shape == shape + (4, 4) and Q.dtype == dtype
    np.testing.assert_allclose(Q[..., 3, 3], -1.0)
    q2, valid = dual_to_ellipsoid(Q)
    assert np.all(np.asarray(valid))
    assert q2.center.dtype == dtype
    axes = np.asarray(q2.axes)
    assert np.all(axes[..., 0] >= axes[..., 1]) and np.all(axes[..., 1] >= axes[..., 2])
    np.testing.assert_allclose(np.linalg.det(np.asarray(q2.rotation, np.float64)), 1.0, atol=tol)
    np.testing.assert_allclose(q2.center, q.center, atol=tol * 10)
    np.testing.assert_allclose(np.sort(axes, -1), np.sort(np.asarray(q.axes), -1), rtol=tol * 10)
    np.testing.assert_allclose(ellipsoid_to_dual(q2), Q, atol=tol * 10)
    # Surface points of one lie on the other.
    np.testing.assert_allclose(primal_value(q, ellipsoid_points(q2, 50)), 1.0, atol=tol * 100)


def test_dual_round_trip_float64_to_1e9(rng):
    q = random_ellipsoid(rng, (100,), np.float64)
    q2, _ = dual_to_ellipsoid(ellipsoid_to_dual(q))
    np.testing.assert_allclose(ellipsoid_to_dual(q2), ellipsoid_to_dual(q), atol=1e-9)


def test_spheres_and_spheroids_are_canonical(dtype, tol):
    R = random_rotation(np.random.default_rng(0))
    q = Ellipsoid.create(
        [[0.1, 0.2, 0.3], [0, 0, 0]], [[0.2, 0.2, 0.2], [0.3, 0.1, 0.1]], [R, R], dtype=dtype
    )
    q2, valid = dual_to_ellipsoid(ellipsoid_to_dual(q))
    assert np.all(np.asarray(valid))
    assert np.all(np.isfinite(np.asarray(q2.rotation)))
    np.testing.assert_allclose(q2.rotation[0], np.eye(3), atol=tol)  # a sphere: identity
    np.testing.assert_allclose(ellipsoid_to_dual(q2), ellipsoid_to_dual(q), atol=tol * 10)


def test_non_ellipsoid_quadrics_are_flagged():
    hyperboloid = np.diag([1.0, 1.0, -1.0, -1.0])
    q, valid = dual_to_ellipsoid(hyperboloid[None])
    assert not bool(valid[0])
    assert np.all(np.isfinite(np.asarray(q.axes)))


def contour_generator(q: Ellipsoid, C, n=64):
    """Points of the ellipsoid whose tangent plane contains the camera centre ``C``.

    Independent construction: in the frame where the ellipsoid is the unit sphere and the
    centre is at ``c'``, they are the circle ``{u : |u| = 1, u·c' = 1}``.
    """
    R = np.asarray(q.rotation, np.float64)
    A = np.asarray(q.axes, np.float64)
    c = np.asarray(q.center, np.float64)
    cp = (R.T @ (C - c)) / A
    r = np.linalg.norm(cp)
    n_hat = cp / r
    e1 = np.cross(n_hat, [1.0, 0, 0] if abs(n_hat[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_hat, e1)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rho = np.sqrt(1 - 1 / r**2)
    u = n_hat / r + rho * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    return c + (R @ (A * u).T).T


def test_projection_contains_surface_and_touches_silhouette(rng, dtype):
    # float64 is the reference for the geometry; float32 must agree to its own precision.
    tol_in = 1e-9 if dtype == np.float64 else 2e-4
    for _ in range(6):
        q = random_ellipsoid(rng, (), np.float64)
        K, R, t = random_camera_facing(rng, np.asarray(q.center))
        P = projection_matrix(K, R, t)
        e, valid = project_ellipsoid(
            jax.tree.map(lambda x: x.astype(dtype), q), jnp.asarray(P, dtype)
        )
        assert bool(valid) and e.center.dtype == dtype
        X = np.asarray(ellipsoid_points(q, 2000))
        x, depth = project_points(P, X)
        assert np.all(np.asarray(depth) > 0)
        vals = ellipse_value(e, np.asarray(x))
        assert vals.max() <= 1.0 + tol_in  # every surface point inside or on the ellipse
        C = np.asarray(camera_center(R, t))
        xs, _ = project_points(P, contour_generator(q, C))
        sil = ellipse_value(e, np.asarray(xs))
        np.testing.assert_allclose(sil, 1.0, atol=1e-6 if dtype == np.float64 else 2e-4)


def test_projection_is_invalid_unless_entirely_in_front():
    q = Ellipsoid.create([[0.0, 0, 2.0], [0, 0, 0.1], [0, 0, -2.0]], [[0.3, 0.2, 0.2]] * 3)
    P = np.array([[500.0, 0, 320, 0], [0, 500, 240, 0], [0, 0, 1, 0]])
    _, valid = project_ellipsoid(q, np.broadcast_to(P, (3, 3, 4)))
    assert list(np.asarray(valid)) == [True, False, False]  # in front, straddling, behind
    # The same camera with P scaled by -1 is the same camera.
    _, valid_neg = project_ellipsoid(q, np.broadcast_to(-P, (3, 3, 4)))
    assert list(np.asarray(valid_neg)) == [True, False, False]


def test_projection_gradients_finite_for_spheres():
    P = jnp.asarray([[500.0, 0, 320, 0], [0, 500, 240, 0], [0, 0, 1, 0]])

    def f(p):
        q = Ellipsoid(p[:3], p[3:6], jnp.eye(3))
        e, _ = project_ellipsoid(q, P)
        return jnp.sum(e.center * jnp.array([1.0, 2.0])) + jnp.sum(e.axes**2)

    for p in (
        jnp.array([0.1, -0.2, 3.0, 0.3, 0.3, 0.3]),  # sphere on the optical axis: a circle
        jnp.array([0.0, 0.0, 3.0, 0.3, 0.3, 0.3]),
        jnp.array([0.1, 0.2, 3.0, 0.3, 0.3 * (1 + 1e-9), 0.2]),
    ):
        g = np.asarray(jax.grad(f)(p))
        assert np.all(np.isfinite(g))
        eps = 1e-6
        fd = [(f(p.at[i].add(eps)) - f(p.at[i].add(-eps))) / (2 * eps) for i in range(6)]
        np.testing.assert_allclose(g, np.asarray(fd), rtol=1e-5, atol=1e-5)


def test_look_at_and_projection_matrix_follow_the_pixel_convention():
    # Camera at the origin looking along +y with z up: a point ahead and above the axis is
    # imaged above the principal point (smaller y), one to the right at larger x.
    R, t = look_at(jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.asarray(R) @ np.asarray(R).T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(np.asarray(R)), 1.0)
    K = jnp.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    P = projection_matrix(K, R, t)
    x, depth = project_points(P, jnp.array([[0.0, 2.0, 0.5], [0.5, 2.0, 0.0]]))
    np.testing.assert_allclose(x[0], [320.0, 240.0 - 125.0])
    np.testing.assert_allclose(x[1], [320.0 + 125.0, 240.0])
    np.testing.assert_allclose(depth, [2.0, 2.0])
    np.testing.assert_allclose(camera_center(R, t), np.zeros(3), atol=1e-12)


@settings(max_examples=8, deadline=None)
@given(shape=st.sampled_from([(), (1,), (3, 2)]), f64=st.booleans(), seed=st.integers(0, 2**31))
def test_projection_jit_vmap_agree(shape, f64, seed):
    rng = np.random.default_rng(seed)
    dtype = np.float64 if f64 else np.float32
    q = random_ellipsoid(rng, shape, np.float64)
    K, R, t = random_camera_facing(rng, np.zeros(3), shape)
    P = jnp.asarray(np.asarray(projection_matrix(K, R, t)), dtype)
    q = jax.tree.map(lambda x: x.astype(dtype), q)
    eager = project_ellipsoid(q, P)
    jitted = jax.jit(project_ellipsoid)(q, P)
    rtol = 1e-9 if f64 else 1e-4
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=rtol, atol=rtol)
    if shape:
        mapped = jax.vmap(project_ellipsoid)(q, P)
        for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(mapped), strict=True):
            np.testing.assert_allclose(
                np.asarray(a, float), np.asarray(b, float), rtol=rtol, atol=rtol
            )


def test_validation_names_argument_and_value():
    R = random_rotation(np.random.default_rng(1))
    with pytest.raises(ValueError, match=r"ellipsoid\.rotation must be a rotation"):
        ellipsoid_to_dual(Ellipsoid.create([0.0, 0, 0], [1.0, 1, 1], R * 1.1))
    with pytest.raises(ValueError, match=r"ellipsoid\.axes must be positive"):
        ellipsoid_to_dual(Ellipsoid.create([0.0, 0, 0], [1.0, 0, 1], R))
    with pytest.raises(ValueError, match=r"K must be a non-singular"):
        projection_matrix(np.zeros((3, 3)), R, np.zeros(3))
    with pytest.raises(ValueError, match=r"R must be a rotation"):
        projection_matrix(np.eye(3), -R, np.zeros(3))
    with pytest.raises(ValueError, match=r"t has non-finite values"):
        projection_matrix(np.eye(3), R, np.array([0.0, np.inf, 0]))
    with pytest.raises(ValueError, match=r"P must have shape \(\.\.\., 3, 4\)"):
        project_ellipsoid(Ellipsoid.create([0.0, 0, 3], [1.0, 1, 1]), np.eye(3))


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_det3_and_inv3_match_numpy(shape, dtype, tol):
    rng = np.random.default_rng(7)
    M = rng.normal(size=shape + (3, 3)) + 3 * np.eye(3)  # well conditioned
    Mi = np.asarray(inv3(jnp.asarray(M, dtype)), np.float64)
    np.testing.assert_allclose(Mi, np.linalg.inv(M), rtol=10 * tol, atol=10 * tol)
    d = np.asarray(det3(jnp.asarray(M, dtype)), np.float64)
    np.testing.assert_allclose(d, np.linalg.det(M), rtol=10 * tol)
    # Upper-triangular intrinsics, the common case: K⁻¹ K = I.
    K = np.array([[600.0, 0.5, 319.5], [0, 610.0, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(np.asarray(inv3(jnp.asarray(K))) @ K, np.eye(3), atol=1e-12)
