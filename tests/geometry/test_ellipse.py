"""Ellipse conversions, boxes, homographies and embeddings, against independent truths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxell.geometry import (
    EMBEDDING_FORMS,
    Ellipse,
    conic_to_ellipse,
    dual_to_ellipse,
    ellipse_bbox,
    ellipse_from_box,
    ellipse_points,
    ellipse_to_conic,
    ellipse_to_dual,
    embedding,
    radial_distance,
    sampling_grid,
    transform_ellipse,
)
from tests.geometry._helpers import random_ellipse

BATCH_SHAPES = [(), (1,), (3, 2)]


def quad_form(e: Ellipse, x):
    """(x−c)ᵀ Σ⁻¹ (x−c) in NumPy float64, written independently of jaxell."""
    c = np.asarray(e.center, np.float64)
    a, b = np.asarray(e.axes, np.float64)[..., 0], np.asarray(e.axes, np.float64)[..., 1]
    th = np.asarray(e.angle, np.float64)
    d = np.asarray(x, np.float64) - c[..., None, :]
    u = d[..., 0] * np.cos(th)[..., None] + d[..., 1] * np.sin(th)[..., None]
    v = -d[..., 0] * np.sin(th)[..., None] + d[..., 1] * np.cos(th)[..., None]
    return (u / a[..., None]) ** 2 + (v / b[..., None]) ** 2


def assert_same_ellipse(e1, e2, rtol):
    """Compare two ellipses as point sets: each one's boundary lies on the other."""
    p1 = np.asarray(ellipse_points(e1, 16))
    p2 = np.asarray(ellipse_points(e2, 16))
    np.testing.assert_allclose(quad_form(e2, p1), 1.0, atol=rtol)
    np.testing.assert_allclose(quad_form(e1, p2), 1.0, atol=rtol)


def assert_canonical(e):
    axes = np.asarray(e.axes)
    angle = np.asarray(e.angle)
    assert np.all(axes[..., 0] >= axes[..., 1])
    assert np.all(angle >= -np.pi / 2) and np.all(angle < np.pi / 2)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_conic_round_trips(rng, dtype, tol, shape):
    e = random_ellipse(rng, shape, dtype)
    for to, back in ((ellipse_to_conic, conic_to_ellipse), (ellipse_to_dual, dual_to_ellipse)):
        M = to(e)
        assert M.dtype == dtype and M.shape == shape + (3, 3)
        e2, valid = back(M)
        assert np.all(np.asarray(valid))
        assert e2.center.dtype == dtype
        assert_canonical(e2)
        np.testing.assert_allclose(e2.center, e.center, rtol=tol * 10)
        assert_same_ellipse(e, e2, rtol=tol * 50)
        # Canonical parameters are unique for non-circular ellipses.
        e_can = conic_to_ellipse(ellipse_to_conic(e))[0]
        np.testing.assert_allclose(e2.axes, e_can.axes, rtol=tol * 50)


def test_round_trip_float64_to_1e9(rng):
    e = random_ellipse(rng, (200,), np.float64)
    e2, _ = dual_to_ellipse(ellipse_to_dual(e))
    np.testing.assert_allclose(ellipse_to_dual(e2), ellipse_to_dual(e), rtol=1e-9, atol=1e-9)
    e3, _ = conic_to_ellipse(ellipse_to_conic(e))
    np.testing.assert_allclose(ellipse_to_conic(e3), ellipse_to_conic(e), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("ecc", [0.0, 1e-12, 1e-7, 1e-4])
def test_near_circles_have_canonical_output(dtype, tol, ecc):
    e = Ellipse.create([[100.0, 50.0]], [[20.0 * (1 + ecc), 20.0]], [0.7], dtype=dtype)
    for to, back in ((ellipse_to_conic, conic_to_ellipse), (ellipse_to_dual, dual_to_ellipse)):
        e2, valid = back(to(e))
        assert np.all(np.isfinite(np.asarray(e2.angle)))
        assert bool(valid[0])
        assert_canonical(e2)
        np.testing.assert_allclose(e2.axes, e.axes, rtol=tol * 10)
        assert_same_ellipse(e, e2, rtol=tol * 50)
    if ecc == 0.0:
        assert float(conic_to_ellipse(ellipse_to_conic(e))[0].angle[0]) == 0.0


def test_conic_normalisation_is_quadratic_form_minus_one(rng, dtype, tol):
    e = random_ellipse(rng, (5,), dtype)
    x = rng.uniform(0, 640, (5, 7, 2))
    C = np.asarray(ellipse_to_conic(e), np.float64)
    xh = np.concatenate([x, np.ones((5, 7, 1))], -1)
    val = np.einsum("bni,bij,bnj->bn", xh, C, xh)
    q = quad_form(e, x)
    np.testing.assert_allclose(val, q - 1.0, rtol=tol * 100, atol=tol * 100)
    # C = (C*)⁻¹ with C*[2, 2] = -1 (in pixel units the product is too ill-conditioned to
    # check in float32).
    D = np.asarray(ellipse_to_dual(e), np.float64)
    np.testing.assert_allclose(D[..., 2, 2], -1.0)
    if dtype == np.float64:
        np.testing.assert_allclose(C @ D, np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-6)


def test_non_ellipses_are_flagged(dtype):
    hyperbola = np.diag([1.0, -1.0, -1.0]).astype(dtype)
    imaginary = np.diag([1.0, 1.0, 1.0]).astype(dtype)
    parabola = np.array([[1.0, 0, 0], [0, 0, -0.5], [0, -0.5, 0]], dtype)
    C = jnp.asarray(np.stack([hyperbola, imaginary, parabola]))
    e, valid = conic_to_ellipse(C)
    assert not np.any(np.asarray(valid))
    assert np.all(np.isfinite(np.asarray(e.axes)))
    _, valid_d = dual_to_ellipse(C)
    assert not np.any(np.asarray(valid_d))


def test_boundary_points_lie_on_the_conic(rng, dtype, tol):
    e = random_ellipse(rng, (4,), dtype)
    p = np.asarray(ellipse_points(e, 50), np.float64)
    np.testing.assert_allclose(quad_form(e, p), 1.0, atol=tol * 10)


def test_box_round_trip_and_tight_bbox(rng, dtype, tol):
    x0 = rng.uniform(0, 500, (6, 2))
    boxes = np.concatenate([x0, x0 + rng.uniform(1, 100, (6, 2))], -1).astype(dtype)
    e = ellipse_from_box(boxes)
    assert_canonical(e)
    np.testing.assert_allclose(ellipse_bbox(e), boxes, rtol=tol, atol=tol * 100)
    # Tight box of rotated ellipses: against the extent of dense boundary samples.
    r = random_ellipse(rng, (6,), dtype)
    pts = np.asarray(ellipse_points(Ellipse.create(r.center, r.axes, r.angle), 20000))
    dense = np.concatenate([pts.min(1), pts.max(1)], -1)
    np.testing.assert_allclose(ellipse_bbox(r), dense, atol=1e-3 * float(np.max(r.axes)))


def random_homography(rng, dtype, strength=1e-4):
    H = np.eye(3) + rng.normal(0, 0.05, (3, 3))
    H[2, :2] = rng.normal(0, strength, 2)
    H[:2, 2] = rng.normal(0, 20, 2)
    return H.astype(dtype)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_homography_maps_boundary_onto_result(rng, dtype, tol, shape):
    e = random_ellipse(rng, shape, dtype, hi=80.0)
    H = np.stack([random_homography(rng, dtype) for _ in range(int(np.prod(shape)))])
    H = H.reshape(shape + (3, 3))
    e2, valid = transform_ellipse(e, H)
    assert np.all(np.asarray(valid))
    assert_canonical(e2)
    p = np.asarray(ellipse_points(e, 64), np.float64)
    ph = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], -1)
    q = np.einsum("...ij,...nj->...ni", H.astype(np.float64), ph)
    q = q[..., :2] / q[..., 2:]
    np.testing.assert_allclose(quad_form(e2, q), 1.0, atol=tol * 100)


def test_homography_sending_ellipse_across_infinity_is_invalid(dtype):
    e = Ellipse.create([[0.0, 0.0]], [[10.0, 5.0]], [0.0], dtype=dtype)
    # The line x = 3 goes to infinity: it cuts the ellipse, so the image is a hyperbola.
    H = np.array([[1.0, 0, 0], [0, 1, 0], [1.0, 0, -3.0]], dtype)
    _, valid = transform_ellipse(e, H[None])
    assert not bool(valid[0])
    # The line x = 30 misses it: the image is an ellipse.
    H2 = np.array([[1.0, 0, 0], [0, 1, 0], [1.0, 0, -30.0]], dtype)
    _, valid2 = transform_ellipse(e, H2[None])
    assert bool(valid2[0])


def test_embedding_forms_match_their_definition(rng, dtype, tol):
    e = random_ellipse(rng, (3,), dtype)
    x = rng.uniform(0, 640, (3, 11, 2)).astype(dtype)
    a = np.asarray(e.axes, np.float64)
    d = x.astype(np.float64) - np.asarray(e.center, np.float64)[:, None]
    th = np.asarray(e.angle, np.float64)[:, None]
    u = d[..., 0] * np.cos(th) + d[..., 1] * np.sin(th)
    v = -d[..., 0] * np.sin(th) + d[..., 1] * np.cos(th)
    central = {"ab": a, "ab2": a**2, "inv_ab": 1 / a, "inv_ab2": 1 / a**2}
    for form in EMBEDDING_FORMS:
        m = central[form]
        want = m[:, 0:1] * u**2 + m[:, 1:2] * v**2
        got = embedding(e, x, form)
        assert got.shape == (3, 11) and got.dtype == dtype
        np.testing.assert_allclose(got, want, rtol=tol * 10)
    # inv_ab2 is the ellipse's own quadratic form: 1 on the boundary.
    np.testing.assert_allclose(embedding(e, ellipse_points(e, 9), "inv_ab2"), 1.0, atol=tol * 10)


def test_embedding_broadcasts_a_shared_grid(dtype):
    e = Ellipse.create(np.full((4, 2), 0.5), np.full((4, 2), 0.2), np.zeros(4), dtype=dtype)
    grid = sampling_grid(25, 0.2, dtype=dtype)
    assert embedding(e, grid[None], "ab").shape == (4, 625)


def test_embedding_rejects_unknown_form():
    e = Ellipse.create([0.5, 0.5], [0.2, 0.1], 0.0)
    with pytest.raises(ValueError, match="form"):
        embedding(e, jnp.zeros((3, 2)), "sdf")


def test_sampling_grid_matches_reference():
    g = np.asarray(sampling_grid())
    assert g.shape == (625, 2)
    ref = np.linspace(-2, 12, 25) / 10
    np.testing.assert_allclose(np.unique(g[:, 0]), ref, atol=1e-7)
    np.testing.assert_allclose(g[:25, 0], ref, atol=1e-7)  # x varies fastest
    np.testing.assert_allclose(g[:25, 1], -0.2, atol=1e-7)
    with pytest.raises(ValueError, match="n must be"):
        sampling_grid(1)
    with pytest.raises(ValueError, match="margin"):
        sampling_grid(25, float("nan"))


@pytest.mark.parametrize("form", EMBEDDING_FORMS)
def test_embedding_gradients_finite_and_match_differences(form):
    grid = sampling_grid(7, 0.2, dtype=np.float64)

    def loss(p):
        e = Ellipse(p[:2], p[2:4], p[4])
        return jnp.sum(embedding(e, grid, form) ** 2)

    for p in (
        jnp.array([0.5, 0.5, 0.3, 0.3, 0.0]),  # circle: angle undefined
        jnp.array([0.5, 0.4, 0.3, 0.3 * (1 + 1e-9), 1.0]),  # near-circle
        jnp.array([0.4, 0.6, 0.02, 0.01, -0.4]),  # tiny
    ):
        g = np.asarray(jax.grad(loss)(p))
        assert np.all(np.isfinite(g))
        eps = 1e-6
        fd = [(loss(p.at[i].add(eps)) - loss(p.at[i].add(-eps))) / (2 * eps) for i in range(5)]
        np.testing.assert_allclose(g, np.asarray(fd), rtol=1e-5, atol=1e-6 * np.abs(g).max())


def test_radial_distance_is_a_lower_bound_of_the_distance_exact_on_circles(rng, dtype, tol):
    e = random_ellipse(rng, (4,), dtype, lo=5.0, hi=100.0)
    x = rng.uniform(0, 640, (4, 50, 2)).astype(dtype)
    got = np.asarray(radial_distance(e, x), np.float64)
    assert got.shape == (4, 50) and radial_distance(e, x).dtype == dtype
    # Zero on the boundary, the sign of the quadratic form minus one elsewhere.
    scale = float(np.asarray(e.axes).max())
    on = np.asarray(radial_distance(e, ellipse_points(e, 16)), np.float64)
    np.testing.assert_allclose(on, 0.0, atol=tol * 10 * scale)
    q = np.asarray(embedding(e, x, "inv_ab2"), np.float64)
    assert np.all(np.sign(got) == np.sign(q - 1.0))
    # 1-Lipschitz and zero on the boundary: never more than the true (polygon) distance.
    ring = np.asarray(ellipse_points(Ellipse.create(e.center, e.axes, e.angle), 4000), np.float64)
    true = np.linalg.norm(x[:, :, None].astype(np.float64) - ring[:, None], axis=-1).min(-1)
    assert np.all(np.abs(got) <= true * (1 + tol * 100) + 1e-3 * scale)
    # Exact for circles, at the centre and along the minor axis.
    r = np.asarray(e.axes, np.float64)[:, :1]
    circ = Ellipse.create(e.center, np.repeat(r, 2, 1), e.angle, dtype=dtype)
    c = np.asarray(e.center, np.float64)[:, None]
    want = np.linalg.norm(x.astype(np.float64) - c, axis=-1) - r
    np.testing.assert_allclose(radial_distance(circ, x), want, rtol=tol * 10, atol=tol * 10 * scale)
    b = np.asarray(e.axes, np.float64).min(1)
    np.testing.assert_allclose(radial_distance(e, e.center[:, None]), -b[:, None], rtol=tol * 10)


def test_radial_distance_gradients_finite_at_the_centre_and_for_tiny_ellipses():
    def loss(p, x):
        return jnp.sum(radial_distance(Ellipse(p[:2], p[2:4], p[4]), x) ** 2)

    x = jnp.array([[0.5, 0.5], [0.1, 0.9]])  # the first point is the first ellipse's centre
    for p in (jnp.array([0.5, 0.5, 0.3, 0.1, 0.3]), jnp.array([0.4, 0.6, 1e-30, 1e-30, 0.0])):
        g = np.asarray(jax.grad(loss)(p, x))
        assert np.all(np.isfinite(g)), g


# ----------------------------------------------------------------------------- jit / vmap

ELLIPSE_FUNCS = {
    "ellipse_to_conic": lambda e: ellipse_to_conic(e),
    "ellipse_to_dual": lambda e: ellipse_to_dual(e),
    "conic_round_trip": lambda e: conic_to_ellipse(ellipse_to_conic(e)),
    "dual_round_trip": lambda e: dual_to_ellipse(ellipse_to_dual(e)),
    "ellipse_bbox": lambda e: ellipse_bbox(e),
    "box_round_trip": lambda e: ellipse_from_box(ellipse_bbox(e)),
    "transform": lambda e: transform_ellipse(
        e, jnp.broadcast_to(jnp.eye(3, dtype=e.dtype) * 1.5, e.shape + (3, 3))
    ),
    "embedding": lambda e: embedding(e, jnp.ones(e.shape + (3, 2), e.dtype), "ab"),
}


@settings(max_examples=12, deadline=None)
@given(
    name=st.sampled_from(sorted(ELLIPSE_FUNCS)),
    shape=st.sampled_from(BATCH_SHAPES),
    f64=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_jit_and_vmap_agree_with_eager(name, shape, f64, seed):
    dtype = np.float64 if f64 else np.float32
    rtol = 1e-9 if f64 else 1e-4
    if name in ("conic_round_trip", "dual_round_trip") and not f64:
        # A conic matrix in pixel coordinates holds a 2 px ellipse at 600 px to a relative
        # precision of eps·(600/2)² ≈ 1e-2 in float32: any change of rounding shows at that level.
        rtol = 2e-2
    f = ELLIPSE_FUNCS[name]
    e = random_ellipse(np.random.default_rng(seed), shape, dtype)
    eager = f(e)
    jitted = jax.jit(f)(e)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_allclose(
            np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=rtol, atol=rtol
        )
    if shape:
        mapped = jax.vmap(f)(e)
        for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(mapped), strict=True):
            np.testing.assert_allclose(
                np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=rtol, atol=rtol
            )


# ----------------------------------------------------------------------------- bad input


def test_validation_names_argument_and_value():
    good = Ellipse.create([[1.0, 2.0]], [[3.0, 1.0]], [0.0])
    with pytest.raises(ValueError, match=r"ellipse\.axes must be positive.*-1\.0"):
        ellipse_to_conic(Ellipse.create([[1.0, 2.0]], [[3.0, -1.0]], [0.0]))
    with pytest.raises(ValueError, match=r"ellipse\.center has non-finite"):
        ellipse_to_dual(Ellipse.create([[np.nan, 2.0]], [[3.0, 1.0]], [0.0]))
    with pytest.raises(ValueError, match=r"boxes_xyxy must be xyxy.*\[5\.0, 0\.0, 5\.0, 1\.0\]"):
        ellipse_from_box(np.array([[0.0, 0, 1, 1], [5.0, 0, 5, 1]]))
    with pytest.raises(ValueError, match=r"H must have shape \(\.\.\., 3, 3\)"):
        transform_ellipse(good, np.eye(2))
    with pytest.raises(ValueError, match="disagree on batch shape"):
        ellipse_bbox(Ellipse.create([[1.0, 2.0]], [[3.0, 1.0]], [0.0, 1.0]))
    # Under jit nothing raises: invalid input gives a mask, not an exception.
    _, valid = jax.jit(dual_to_ellipse)(jnp.zeros((1, 3, 3)))
    assert not bool(valid[0])
