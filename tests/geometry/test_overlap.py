"""Ellipse IoU against a 2000-vertex polygon oracle (shapely), and the closed-form surrogates."""

import jax
import numpy as np
import pytest
import scipy.linalg

from jaxell.geometry import (
    Ellipse,
    bhattacharyya,
    ellipse_intersection_area,
    ellipse_iou,
    gaussian_wasserstein,
    shape_matrix,
)
from jaxell.geometry.overlap import (
    bhattacharyya_coefficient_components,
    bhattacharyya_components,
)
from jaxell.testing import PAIR_KINDS, ellipse_pairs, polygon_iou
from tests.geometry._helpers import random_ellipse

_iou = jax.jit(ellipse_iou.kernel)


@pytest.fixture(scope="module")
def oracle_cases():
    """300 pairs of every hard kind, with their polygon IoU (computed once)."""
    rng = np.random.default_rng(20221214)
    cases = {}
    for kind in PAIR_KINDS:
        e1, e2 = ellipse_pairs(rng, 300, kind)
        cases[kind] = (e1, e2, polygon_iou(e1, e2, vertices=2000))
    return cases


@pytest.mark.parametrize("kind", PAIR_KINDS)
def test_iou_matches_polygon_oracle(oracle_cases, dtype, kind):
    e1, e2, ref = oracle_cases[kind]
    E1, E2 = Ellipse.create(*e1, dtype=dtype), Ellipse.create(*e2, dtype=dtype)
    got = np.asarray(_iou(E1, E2))
    assert got.dtype == dtype
    err = np.abs(got - ref)
    print(f"{kind} {dtype}: max |IoU - polygon| = {err.max():.2e} (mean IoU {ref.mean():.3f})")
    assert err.max() <= 1e-3
    # float64 is limited by the 2000-gon itself (relative area error ≈ 1.6e-6).
    if dtype == np.float64:
        assert err.max() <= 1e-5


def test_iou_properties(rng, dtype):
    """Bounds, symmetry, identity and similarity invariance, on pairs that all overlap: the
    centre of ``e2`` lies inside ``e1`` (at up to 0.9 of its radius in a random direction), so
    the intersection holds a disc around it and a zero IoU would be a bug."""
    e1 = random_ellipse(rng, (200,), dtype, hi=60)
    u = rng.normal(size=(200, 2))
    u *= rng.uniform(0.0, 0.9, (200, 1)) / np.linalg.norm(u, axis=1, keepdims=True)
    th1 = np.asarray(e1.angle, np.float64)
    rot1 = np.stack([np.cos(th1), -np.sin(th1), np.sin(th1), np.cos(th1)], -1).reshape(-1, 2, 2)
    c = np.asarray(e1.center, np.float64) + np.einsum(
        "nij,nj->ni", rot1, np.asarray(e1.axes, np.float64) * u
    )
    e2 = Ellipse.create(
        c, random_ellipse(rng, (200,), dtype, hi=60).axes, rng.uniform(-3, 3, 200), dtype=dtype
    )
    as_np = lambda e: tuple(np.asarray(x, np.float64) for x in (e.center, e.axes, e.angle))
    ref = polygon_iou(as_np(e1), as_np(e2), vertices=2000)
    assert ref.min() > 0  # the construction: every pair overlaps
    iou = np.asarray(_iou(e1, e2))
    assert np.all((iou > 0) & (iou <= 1))
    np.testing.assert_allclose(iou, ref, atol=1e-3)
    np.testing.assert_allclose(_iou(e2, e1), iou, atol=1e-4 if dtype == np.float32 else 1e-12)
    np.testing.assert_allclose(_iou(e1, e1), 1.0, atol=1e-6)
    # Invariance under a common similarity (rotation, scale, translation, reflection-free).
    th, s, T = 0.7, 3.3, np.array([120.0, -40.0])
    Rm = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def move(e):
        cc = np.asarray(e.center, np.float64) @ Rm.T * s + T
        return Ellipse.create(
            cc,
            np.asarray(e.axes, np.float64) * s,
            np.asarray(e.angle, np.float64) + th,
            dtype=dtype,
        )

    np.testing.assert_allclose(
        _iou(move(e1), move(e2)), iou, atol=2e-4 if dtype == np.float32 else 1e-9
    )


def test_intersection_area_known_answers():
    # Concentric circles of radius 3 and 2; circle inside a 50:1 needle's tip region; disjoint.
    e1 = Ellipse.create([[0.0, 0], [0, 0], [0, 0]], [[3.0, 3], [50.0, 1], [1.0, 1]], [0.0, 0, 0])
    e2 = Ellipse.create([[0.0, 0], [0, 0], [5, 0]], [[2.0, 2], [1.0, 1], [1.0, 1]], [0.0, 0, 0])
    area = np.asarray(ellipse_intersection_area(e1, e2))
    # Needle x²/2500 + y² = 1 against the unit circle: exact by quadrature of the overlap.
    x = np.linspace(-1, 1, 200001)
    needle = 2 * np.minimum(np.sqrt(1 - x**2), np.sqrt(np.maximum(1 - x**2 / 2500, 0)))
    np.testing.assert_allclose(area, [4 * np.pi, np.trapezoid(needle, x), 0.0], rtol=1e-7)
    np.testing.assert_allclose(ellipse_iou(e1, e2)[0], 4 / 9)


def test_iou_jit_vmap_and_float32_are_consistent(rng):
    e1 = random_ellipse(rng, (3, 2), np.float64, hi=50)
    e2 = Ellipse.create(
        np.asarray(e1.center) + 20, np.asarray(e1.axes)[::-1], np.asarray(e1.angle) + 1
    )
    eager = np.asarray(ellipse_iou(e1, e2))
    np.testing.assert_allclose(jax.vmap(_iou)(e1, e2), eager, atol=1e-12)
    np.testing.assert_allclose(_iou(e1[0], e2[0]), eager[0], atol=1e-12)
    # Broadcasting: (3, 1) against (1, 2) batches.
    grid = _iou(e1[:, :1], e2[:1, :])
    assert grid.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            np.testing.assert_allclose(grid[i, j], _iou(e1[i, 0], e2[0, j]), atol=1e-12)


def _gauss(e):
    a = np.asarray(e.axes, np.float64)
    th = np.asarray(e.angle, np.float64)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return np.asarray(e.center, np.float64), R @ np.diag(a**2) @ R.T


def test_surrogates_against_their_textbook_formulas(rng, dtype):
    e1 = random_ellipse(rng, (20,), dtype, hi=60)
    e2 = random_ellipse(rng, (20,), dtype, hi=60)
    gw = np.asarray(gaussian_wasserstein(e1, e2))
    bh = np.asarray(bhattacharyya(e1, e2))
    for i in range(20):
        m1, S1 = _gauss(e1[i])
        m2, S2 = _gauss(e2[i])
        r1 = scipy.linalg.sqrtm(S1)
        w2 = np.sum((m1 - m2) ** 2) + np.trace(
            S1 + S2 - 2 * np.real(scipy.linalg.sqrtm(r1 @ S2 @ r1))
        )
        S = (S1 + S2) / 2
        db = (m1 - m2) @ np.linalg.solve(S, m1 - m2) / 8 + 0.5 * np.log(
            np.linalg.det(S) / np.sqrt(np.linalg.det(S1) * np.linalg.det(S2))
        )
        rtol = 1e-9 if dtype == np.float64 else 1e-3
        np.testing.assert_allclose(gw[i], w2, rtol=rtol)
        np.testing.assert_allclose(bh[i], db, rtol=rtol)
    np.testing.assert_allclose(gaussian_wasserstein(e1, e1), 0.0, atol=1e-3)
    np.testing.assert_allclose(bhattacharyya(e1, e1), 0.0, atol=1e-5)
    # The component forms (the RANSAC pre-score's): the same distance, and its coefficient.
    S1, S2 = np.asarray(shape_matrix(e1)), np.asarray(shape_matrix(e2))
    d = np.asarray(e1.center) - np.asarray(e2.center)
    parts = lambda S: (S[:, 0, 0], S[:, 0, 1], S[:, 1, 1])
    rtol = 1e-9 if dtype == np.float64 else 1e-3
    comp = bhattacharyya_components(d[:, 0], d[:, 1], parts(S1), parts(S2))
    np.testing.assert_allclose(comp, bh, rtol=rtol)
    coef = bhattacharyya_coefficient_components(d[:, 0], d[:, 1], parts(S1), parts(S2))
    np.testing.assert_allclose(coef, np.exp(-bh), rtol=rtol, atol=1e-30)


def test_validation():
    good = Ellipse.create([[0.0, 0]], [[1.0, 1]], [0.0])
    with pytest.raises(ValueError, match=r"e2\.axes must be positive"):
        ellipse_iou(good, Ellipse.create([[0.0, 0]], [[1.0, 0]], [0.0]))
    with pytest.raises(ValueError, match=r"e1\.angle has non-finite"):
        gaussian_wasserstein(Ellipse.create([[0.0, 0]], [[1.0, 1]], [np.nan]), good)
    # Traced: no exception, a finite value.
    assert np.isfinite(
        float(jax.jit(ellipse_iou)(good[0], Ellipse.create([0.0, 0], [1.0, 1e-30], 0.0)))
    )
