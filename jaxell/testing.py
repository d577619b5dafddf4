"""Random problem generators shared by the tests and the benchmarks (NumPy, seeded).

These make the hard cases explicit, so that a test and a benchmark that claim accuracy on
"disjoint, nested, nearly equal, tiny vs large and very eccentric" pairs use the same ones.
"""

from __future__ import annotations

import numpy as np

#: Kinds of ellipse pairs produced by :func:`ellipse_pairs`.
PAIR_KINDS = (
    "random",
    "disjoint",
    "nested",
    "nearly_equal",
    "tiny_vs_large",
    "eccentric",
    "tangent",
)


def _random_ellipses(rng: np.random.Generator, n: int, lo: float = 2.0, hi: float = 80.0):
    center = rng.uniform(0.0, 640.0, (n, 2))
    axes = np.exp(rng.uniform(np.log(lo), np.log(hi), (n, 2)))
    angle = rng.uniform(-np.pi, np.pi, n)
    return center, axes, angle


def ellipse_pairs(rng: np.random.Generator, n: int, kind: str):
    """``n`` pairs of ellipses of one ``kind`` (see ``PAIR_KINDS``), in pixel-like units.

    Returns two tuples ``(center (n, 2), axes (n, 2), angle (n,))`` of float64 arrays.
    """
    c1, a1, t1 = _random_ellipses(rng, n)
    c2, a2, t2 = _random_ellipses(rng, n)
    if kind == "random":
        c2 = (
            c1
            + rng.normal(0.0, 1.0, (n, 2))
            * (a1.max(1, keepdims=True) + a2.max(1, keepdims=True))
            * 0.5
        )
    elif kind == "disjoint":
        direction = rng.normal(size=(n, 2))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        gap = rng.uniform(1.01, 3.0, (n, 1))
        c2 = c1 + direction * gap * (a1.max(1, keepdims=True) + a2.max(1, keepdims=True))
    elif kind == "nested":
        a2 = a1 * rng.uniform(0.05, 0.45, (n, 1))
        c2 = c1 + rng.uniform(-0.3, 0.3, (n, 2)) * a1.min(1, keepdims=True)
    elif kind == "nearly_equal":
        a2 = a1 * (1.0 + rng.normal(0.0, 0.01, (n, 2)))
        t2 = t1 + rng.normal(0.0, 0.01, n)
        c2 = c1 + rng.normal(0.0, 0.01, (n, 2)) * a1.min(1, keepdims=True)
    elif kind == "tiny_vs_large":
        a1 = np.exp(rng.uniform(np.log(100.0), np.log(400.0), (n, 2)))
        a2 = np.exp(rng.uniform(np.log(0.2), np.log(4.0), (n, 2)))
        # Put the tiny one near the large one's boundary, inside, outside or across it.
        s = rng.uniform(0.0, 2 * np.pi, n)
        u = np.stack([np.cos(s), np.sin(s)], 1)
        R = _rot(t1)
        boundary = c1 + np.einsum("nij,nj->ni", R, a1 * u)
        c2 = boundary + rng.normal(0.0, 2.0, (n, 2))
    elif kind == "eccentric":
        a1[:, 1] = a1[:, 0] / 50.0
        a2[:, 1] = a2[:, 0] / rng.choice([1.0, 5.0, 50.0], n)
        c2 = c1 + rng.normal(0.0, 0.3, (n, 2)) * a1[:, :1]
    elif kind == "tangent":
        # Circle-ellipse pairs that touch from outside or inside, to within 1e-3 of the size.
        a2 = np.repeat(a2[:, :1], 2, axis=1)
        t2 = np.zeros(n)
        s = rng.uniform(0.0, 2 * np.pi, n)
        R = _rot(t1)
        u = np.stack([np.cos(s), np.sin(s)], 1)
        p = c1 + np.einsum("nij,nj->ni", R, a1 * u)
        # Outward normal of ellipse 1 at p.
        nrm = np.einsum("nij,nj->ni", R, u / a1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        side = rng.choice([-1.0, 1.0], n)[:, None]
        r = a2[:, :1]
        c2 = p + side * nrm * r * (1.0 + rng.uniform(-1e-3, 1e-3, (n, 1)))
    else:
        raise ValueError(f"kind must be one of {PAIR_KINDS}, got {kind!r}")
    return (c1, a1, t1), (c2, a2, t2)


def _rot(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def polygon_iou(e1, e2, vertices: int = 2000) -> np.ndarray:
    """IoU of ellipse pairs by shapely polygons with ``vertices`` vertices each (the oracle).

    ``e1`` and ``e2`` are ``(center (n, 2), axes (n, 2), angle (n,))`` tuples.
    """
    import shapely

    t = np.linspace(0.0, 2 * np.pi, vertices, endpoint=False)
    u = np.stack([np.cos(t), np.sin(t)], -1)

    def polys(e):
        c, a, th = e
        pts = c[:, None, :] + np.einsum("nij,kj->nki", _rot(th) * a[:, None, :], u)
        return shapely.polygons(pts)

    p1, p2 = polys(e1), polys(e2)
    inter = shapely.area(shapely.intersection(p1, p2))
    union = shapely.area(p1) + shapely.area(p2) - inter
    return inter / union
