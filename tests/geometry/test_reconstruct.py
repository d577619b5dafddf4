"""Ellipsoid reconstruction from ellipses in calibrated views (Rubino et al.)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    ellipse_bbox,
    ellipse_from_box,
    ellipsoid_to_dual,
    project_ellipsoid,
    projection_matrix,
    reconstruct_ellipsoid,
)
from tests.geometry._helpers import random_camera_facing, random_ellipsoid


def views_of(q, rng, n, dtype=np.float64):
    K, R, t = random_camera_facing(rng, np.asarray(q.center), (n,), dist=(1.5, 4.0))
    P = jnp.asarray(np.asarray(projection_matrix(K, R, t)), dtype)
    qs = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape).astype(dtype), q)
    e, valid = project_ellipsoid(qs, P)
    assert np.all(np.asarray(valid))
    return e, P


def relative_errors(rec: Ellipsoid, q: Ellipsoid):
    size = float(np.max(np.asarray(q.axes)))
    centre = float(np.linalg.norm(np.asarray(rec.center) - np.asarray(q.center))) / size
    axes = float(np.max(np.abs(np.asarray(rec.axes) - np.sort(np.asarray(q.axes))[::-1]))) / size
    Q1, Q2 = np.asarray(ellipsoid_to_dual(rec)), np.asarray(ellipsoid_to_dual(q))
    shape = float(np.max(np.abs(Q1[:3, :3] - Q2[:3, :3]))) / size**2
    return centre, axes, shape


@pytest.mark.parametrize("n_views", [3, 5, 10])
def test_exact_projections_recover_the_ellipsoid(rng, n_views):
    for _ in range(3):
        q = random_ellipsoid(rng)
        e, P = views_of(q, rng, n_views)
        rec, valid = reconstruct_ellipsoid(e, P)
        assert bool(valid)
        centre, axes, shape = relative_errors(rec, q)
        assert centre < 1e-6 and axes < 1e-6 and shape < 1e-6
        assert np.isclose(np.linalg.det(np.asarray(rec.rotation)), 1.0)


def test_float32(rng):
    q = random_ellipsoid(rng)
    e, P = views_of(q, rng, 6, np.float32)
    rec, valid = reconstruct_ellipsoid(e, P)
    assert bool(valid) and rec.center.dtype == np.float32
    centre, axes, shape = relative_errors(rec, q)
    assert centre < 1e-2 and axes < 2e-2


def test_box_noise_errors_are_reported_and_bounded(rng):
    """Inscribed ellipses of the projections' boxes, with 2 px noise on each box side."""
    results = []
    for _ in range(20):
        q = random_ellipsoid(rng)
        e, P = views_of(q, rng, 3)
        boxes = np.asarray(ellipse_bbox(e)) + rng.normal(0, 2.0, (3, 4))
        rec, valid = reconstruct_ellipsoid(ellipse_from_box(boxes), P)
        results.append(relative_errors(rec, q))
    r = np.asarray(results)
    med = np.median(r, axis=0)
    print(
        "reconstruction from 3 noisy boxes (2 px), median relative errors over 20 ellipsoids: "
        f"centre {med[0]:.3f}, axes {med[1]:.3f}, shape matrix {med[2]:.3f}; "
        f"90th percentile centre {np.percentile(r[:, 0], 90):.3f}"
    )
    assert med[0] < 0.15 and med[1] < 0.5


def test_batched_objects_with_masks(rng):
    q = random_ellipsoid(rng, (2,))
    es, Ps = zip(*(views_of(q[i], rng, 5) for i in range(2)), strict=True)
    e = Ellipse.stack(es)
    P = jnp.stack(Ps)
    mask = np.array([[True] * 5, [True, False, True, False, True]])
    rec, valid = reconstruct_ellipsoid(e, P, mask)
    assert rec.center.shape == (2, 3) and np.all(np.asarray(valid))
    # The masked object equals a reconstruction from its three kept views alone.
    keep = np.array([0, 2, 4])
    rec3, _ = reconstruct_ellipsoid(e[1][keep], P[1][keep])
    np.testing.assert_allclose(rec.center[1], rec3.center, atol=1e-9)
    np.testing.assert_allclose(ellipsoid_to_dual(rec[1]), ellipsoid_to_dual(rec3), atol=1e-9)
    # jit and vmap agree with the eager call.
    rec_j, _ = jax.jit(reconstruct_ellipsoid)(e, P, jnp.asarray(mask))
    np.testing.assert_allclose(rec_j.center, rec.center, atol=1e-9)
    rec_v, _ = jax.vmap(reconstruct_ellipsoid)(e, P, jnp.asarray(mask))
    np.testing.assert_allclose(rec_v.center, rec.center, atol=1e-9)


def test_bad_input_and_degenerate_configurations(rng):
    q = random_ellipsoid(rng)
    e, P = views_of(q, rng, 4)
    with pytest.raises(ValueError, match=r"needs >= 3 views per object; object \(\) has 2"):
        reconstruct_ellipsoid(e[:2], P[:2])
    with pytest.raises(ValueError, match="share the batch shape"):
        reconstruct_ellipsoid(e[:3], P)
    # Four copies of one view: the depth of the ellipsoid is undetermined.
    same = jax.tree.map(lambda x: jnp.broadcast_to(x[0], x.shape), e)
    Psame = jnp.broadcast_to(P[0], P.shape)
    with pytest.raises(ValueError, match=r"degenerate configuration for object \(\)"):
        reconstruct_ellipsoid(same, Psame)
    _, valid = jax.jit(reconstruct_ellipsoid)(same, Psame)
    assert not bool(valid)
