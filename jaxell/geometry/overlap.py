"""Overlap of ellipses: exact IoU and closed-form surrogates.

``ellipse_iou`` is exact up to rounding (no polygon):

1. IoU is invariant under affine maps, so both ellipses are first mapped by the affine map that
   whitens their mean shape matrix; this conditions the problem whatever the pixel scale,
   position and eccentricity.
2. On the smaller ellipse ``c + L u(t)``, ``u(t) = (cos t, sin t)``, the other ellipse's
   quadratic form minus one is a trigonometric polynomial of degree 2,
   ``f(t) = k · (1, cos t, sin t, cos 2t, sin 2t)``, negative exactly inside the other. Its
   (≤ 4) roots are the crossings. They are bracketed on a 64-point grid: by sign changes, and by
   extrema of ``f`` heading towards zero, which catch dips narrower than the grid (a needle
   crossing another ellipse); each bracket is solved by safeguarded Newton. A closed-form
   quartic or conic-pencil solution was tried first: in float32 it loses crossings of nearly
   equal or very eccentric ellipses (errors up to 0.8 in IoU); this does not.
3. Between consecutive crossings, the boundary of the intersection follows whichever of the
   two arcs joining them lies inside the other ellipse. By Green's theorem the area is the sum
   over those arcs of ``½∮ x dy − y dx``, in closed form ``G(t) = ½ det(L) t + ½ c × L u(t)``.
   Taking exactly one arc per pair of crossings keeps the contour closed, so an uncertain
   choice between two nearly coincident arcs costs only the sliver between them.

Accuracy against 2000-vertex shapely polygons over the hard cases of
``jaxell.testing.PAIR_KINDS`` is tested in ``tests/geometry/test_overlap.py`` and reported by
``python -m benchmarks.iou``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxell.geometry import validation as _checks
from jaxell.geometry.ellipse import Ellipse, shape_factor, shape_matrix
from jaxell.geometry.validation import entry_point

__all__ = [
    "ellipse_iou",
    "ellipse_intersection_area",
    "gaussian_wasserstein",
    "bhattacharyya",
    "bhattacharyya_coefficient_components",
    "bhattacharyya_components",
    "bhattacharyya_gaussian",
]

_TWO_PI = 2 * jnp.pi


def _inv2(L):
    det = L[..., 0, 0] * L[..., 1, 1] - L[..., 0, 1] * L[..., 1, 0]
    adj = jnp.stack(
        [
            jnp.stack([L[..., 1, 1], -L[..., 0, 1]], -1),
            jnp.stack([-L[..., 1, 0], L[..., 0, 0]], -1),
        ],
        -2,
    )
    return adj / det[..., None, None], det


def _matvec(M, v):
    return jnp.sum(M * v[..., None, :], axis=-1)


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _trig_coeffs(c, L, c_other, Linv_other):
    """``f(t) = |L_o⁻¹(c + L u(t) − c_o)|² − 1`` as ``k · (1, cos t, sin t, cos 2t, sin 2t)``.

    ``f < 0`` exactly where the boundary point of parameter ``t`` lies inside the other
    ellipse. Returns ``k (..., 5)``.
    """
    d = _matvec(Linv_other, c - c_other)
    N = Linv_other @ L
    S = jnp.swapaxes(N, -1, -2) @ N
    Ntd = jnp.sum(N * d[..., :, None], axis=-2)
    k0 = jnp.sum(d * d, axis=-1) - 1.0 + 0.5 * (S[..., 0, 0] + S[..., 1, 1])
    k3 = 0.5 * (S[..., 0, 0] - S[..., 1, 1])
    return jnp.stack([k0, 2.0 * Ntd[..., 0], 2.0 * Ntd[..., 1], k3, S[..., 0, 1]], axis=-1)


def _trig_eval(k, c, s):
    """``f``, ``f'`` and ``f''`` at a parameter with cosine ``c`` and sine ``s``."""
    c2, s2 = 2.0 * c * c - 1.0, 2.0 * s * c
    k0, k1, k2, k3, k4 = (k[..., i] for i in range(5))
    f = k0 + k1 * c + k2 * s + k3 * c2 + k4 * s2
    df = -k1 * s + k2 * c - 2.0 * k3 * s2 + 2.0 * k4 * c2
    ddf = -k1 * c - k2 * s - 4.0 * k3 * c2 - 4.0 * k4 * s2
    return f, df, ddf


def _newton_bracketed(k, a, b, fa, fb, dda, ddb, n_iter):
    """Root of ``f`` in ``[a, b]``, across which ``f`` changes sign and is monotonic.

    Newton starts at an endpoint where ``f · f'' > 0`` (Fourier's condition: from there the
    iterates of a monotonic convex or concave function converge without overshoot), and any
    step that leaves the current bracket is replaced by bisection.
    """
    t = jnp.where(fa * dda > 0, a, jnp.where(fb * ddb > 0, b, 0.5 * (a + b)))
    for _ in range(n_iter):
        f, df, _ = _trig_eval(k, jnp.cos(t), jnp.sin(t))
        same = (f < 0) == (fa < 0)
        a, fa = jnp.where(same, t, a), jnp.where(same, f, fa)
        b = jnp.where(same, b, t)
        tn = t - f / jnp.where(df != 0, df, 1.0)
        # Inclusive: a converged iterate sits on the bracket end it has just moved.
        inside = (df != 0) & (tn >= jnp.minimum(a, b)) & (tn <= jnp.maximum(a, b))
        t = jnp.where(inside, tn, 0.5 * (a + b))
    return t


_N_SAMPLES = 64  # segments of 2π/64: at most one extremum of f each, in practice
_N_SEGMENTS = 6  # ≤ 4 sign changes + ≤ 4 extrema, of which ≤ 6 can matter (see _roots)


def _roots(k, n_iter):
    """All roots of the trigonometric polynomial ``f`` in [0, 2π): ``(t (..., 4), valid)``.

    ``f`` is sampled with its derivatives on a fixed grid. A segment holds a root when ``f``
    changes sign across it, and may hold two when ``f'`` changes sign with ``f`` heading
    towards zero (a dip narrower than the grid, e.g. a needle crossing another ellipse). The
    six most likely segments are kept (sign changes first: their count c is even, and
    c + 2·dips ≤ 4, so six segments always hold every root). In each, the interior extremum
    ``t*`` is found by Newton on ``f'``, splitting it into ``[lo, t*]`` and ``[t*, hi]`` on
    which ``f`` is monotonic; every part across which ``f`` changes sign yields one root.
    """
    dtype = k.dtype
    h = 2 * np.pi / _N_SAMPLES
    grid = np.arange(_N_SAMPLES) * h
    full = k.shape[:-1] + (_N_SAMPLES,)
    f, df, ddf = _trig_eval(
        k[..., None, :],
        jnp.broadcast_to(jnp.asarray(np.cos(grid), dtype), full),
        jnp.broadcast_to(jnp.asarray(np.sin(grid), dtype), full),
    )
    f1, df1, ddf1 = (jnp.roll(x, -1, axis=-1) for x in (f, df, ddf))
    change = (f < 0) != (f1 < 0)
    extremum = (df < 0) != (df1 < 0)
    toward = extremum & ~change & (((f >= 0) & (df < 0)) | ((f < 0) & (df > 0)))
    # Sign changes first, then dips, each in grid order. top_k runs in float32 (exact for
    # these small priorities): XLA's float64 top_k on CPU is ten times slower.
    order = jnp.broadcast_to(jnp.arange(_N_SAMPLES, dtype=jnp.float32) / (2 * _N_SAMPLES), full)
    priority = 2.0 * change.astype(jnp.float32) + toward.astype(jnp.float32) - order
    _, seg = jax.lax.top_k(priority, _N_SEGMENTS)  # (..., S)
    take = lambda x: jnp.take_along_axis(x, seg, axis=-1)
    used = take(change | toward)
    lo = seg.astype(dtype) * h
    hi = lo + h
    f_lo, f_hi, d_lo, d_hi = take(f), take(f1), take(df), take(df1)
    dd_lo, dd_hi = take(ddf), take(ddf1)
    has_ext = take(extremum)
    # Interior extremum: secant on f', then Newton on f', kept inside the segment.
    frac = d_lo / jnp.where(d_lo != d_hi, d_lo - d_hi, 1.0)
    ts = lo + h * jnp.clip(frac, 0.0, 1.0)
    kk = k[..., None, :]
    for _ in range(3):
        _, d, dd = _trig_eval(kk, jnp.cos(ts), jnp.sin(ts))
        ts = jnp.clip(ts - d / jnp.where(dd != 0, dd, 1.0), lo, hi)
    f_ts, _, dd_ts = _trig_eval(kk, jnp.cos(ts), jnp.sin(ts))
    ts = jnp.where(has_ext, ts, hi)
    f_ts = jnp.where(has_ext, f_ts, f_hi)
    dd_ts = jnp.where(has_ext, dd_ts, dd_hi)
    ok_a = used & ((f_lo < 0) != (f_ts < 0))
    ok_b = used & has_ext & ((f_ts < 0) != (f_hi < 0))
    ra = _newton_bracketed(kk, lo, ts, f_lo, f_ts, dd_lo, dd_ts, n_iter)
    rb = _newton_bracketed(kk, ts, hi, f_ts, f_hi, dd_ts, dd_hi, n_iter)
    t = jnp.concatenate([ra, rb], axis=-1)
    ok = jnp.concatenate([ok_a, ok_b], axis=-1)
    # Keep four: more than four real roots only arise from rounding on coincident boundaries.
    slot = jnp.broadcast_to(jnp.arange(2 * _N_SEGMENTS, dtype=jnp.float32), ok.shape)
    rank = ok.astype(jnp.float32) - slot / 64.0
    _, pick = jax.lax.top_k(rank, 4)
    return jnp.take_along_axis(t, pick, axis=-1), jnp.take_along_axis(ok, pick, axis=-1)


def _sort4_with(key, val):
    """Sort ``key (..., 4)`` ascending, permuting ``val`` alike (a 5-comparator network)."""
    k = [key[..., i] for i in range(4)]
    v = [val[..., i] for i in range(4)]
    for i, j in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):
        swap = k[j] < k[i]
        k[i], k[j] = jnp.where(swap, k[j], k[i]), jnp.where(swap, k[i], k[j])
        v[i], v[j] = jnp.where(swap, v[j], v[i]), jnp.where(swap, v[i], v[j])
    return jnp.stack(k, axis=-1), jnp.stack(v, axis=-1)


def _green(c, L, t):
    """``G(t) = ½ det(L) t + ½ c × L u(t)``: ``G(e) − G(s)`` is ``½∫ x dy − y dx`` on an arc."""
    detL = L[..., 0, 0] * L[..., 1, 1] - L[..., 0, 1] * L[..., 1, 0]
    u = jnp.stack([jnp.cos(t), jnp.sin(t)], axis=-1)
    Lu = jnp.einsum("...ij,...kj->...ki", L, u)
    return 0.5 * detL[..., None] * t + 0.5 * _cross2(c[..., None, :], Lu)


def _intersection_area_normalised(c1, L1, c2, L2):
    """Intersection area in the normalised frame, and the two ellipse areas there.

    The crossings are found on the smaller ellipse (whose parameter separates them best) and
    located on the larger one. Between two consecutive crossings, the boundary of the
    intersection follows whichever of the two arcs joining them is inside the other ellipse;
    taking exactly one arc per pair keeps the contour closed, so an ambiguous choice between
    two nearly coincident arcs costs only the thin area between them.
    """
    L1inv, det1 = _inv2(L1)
    L2inv, det2 = _inv2(L2)
    small1 = det1 <= det2

    def pick(x1, x2):
        cond = small1.reshape(small1.shape + (1,) * (x1.ndim - small1.ndim))
        return jnp.where(cond, x1, x2)

    cs, Ls, Ls_inv = pick(c1, c2), pick(L1, L2), pick(L1inv, L2inv)
    cb, Lb, Lb_inv = pick(c2, c1), pick(L2, L1), pick(L2inv, L1inv)
    ks = _trig_coeffs(cs, Ls, cb, Lb_inv)  # f < 0: a point of the small one inside the big one
    kb = _trig_coeffs(cb, Lb, cs, Ls_inv)
    n_iter = 5 if c1.dtype == jnp.float32 else 8
    ts, ok = _roots(ks, n_iter)

    pts = cs[..., None, :] + jnp.einsum(
        "...ij,...kj->...ki", Ls, jnp.stack([jnp.cos(ts), jnp.sin(ts)], axis=-1)
    )
    q = jnp.einsum("...ij,...kj->...ki", Lb_inv, pts - cb[..., None, :])
    tb = jnp.arctan2(q[..., 1], q[..., 0])

    # Crossings in counter-clockwise order on the small ellipse; both ellipses meet them in the
    # same cyclic order (they are convex). Invalid slots collapse onto the first crossing.
    s, tb = _sort4_with(jnp.where(ok, jnp.mod(ts, _TWO_PI), 2 * _TWO_PI), tb)
    n = jnp.sum(ok, axis=-1)
    live = jnp.broadcast_to(jnp.arange(4), ok.shape) < n[..., None]
    s = jnp.where(live, s, s[..., :1] + _TWO_PI)
    tb = jnp.where(live, tb, tb[..., :1])
    s_end = jnp.concatenate([s[..., 1:], s[..., :1] + _TWO_PI], axis=-1)
    tb_next = jnp.concatenate([tb[..., 1:], tb[..., :1]], axis=-1)
    # Counter-clockwise length on the big ellipse; a slightly negative one (two coincident
    # crossings met in swapped order by rounding) stays slightly negative instead of ~2π.
    slack = 64 * jnp.finfo(c1.dtype).eps * _TWO_PI
    db = jnp.mod(tb_next - tb + slack, _TWO_PI) - slack
    db = jnp.where(live, db, 0.0)
    db = jnp.where((n == 1)[..., None], jnp.where(live, _TWO_PI, 0.0), db)
    tb_end = tb + db

    mid_s, mid_b = 0.5 * (s + s_end), tb + 0.5 * db
    fs, _, _ = _trig_eval(ks[..., None, :], jnp.cos(mid_s), jnp.sin(mid_s))
    fb, _, _ = _trig_eval(kb[..., None, :], jnp.cos(mid_b), jnp.sin(mid_b))
    # The more decisive of the two midpoint tests chooses the arc.
    use_small = jnp.where(jnp.abs(fs) >= jnp.abs(fb), fs < 0, fb > 0)
    arc_s = _green(cs, Ls, s_end) - _green(cs, Ls, s)
    arc_b = _green(cb, Lb, tb_end) - _green(cb, Lb, tb)
    area = jnp.sum(jnp.where(use_small, arc_s, arc_b), axis=-1)

    # No crossing: nested (the small one inside) or disjoint; test the small one's centre.
    d = _matvec(Lb_inv, cs - cb)
    nested = jnp.sum(d * d, axis=-1) < 1.0
    a1, a2 = jnp.pi * det1, jnp.pi * det2
    area = jnp.where(n == 0, jnp.where(nested, jnp.minimum(a1, a2), 0.0), area)
    return jnp.clip(area, 0.0, jnp.minimum(a1, a2)), a1, a2


def _normalised(e1: Ellipse, e2: Ellipse):
    """Both ellipses ``(c, L)`` in the frame that whitens their mean shape matrix."""
    S = 0.5 * (shape_matrix(e1) + shape_matrix(e2))
    l11 = jnp.sqrt(S[..., 0, 0])
    l21 = S[..., 1, 0] / l11
    l22 = jnp.sqrt(jnp.maximum(S[..., 1, 1] - l21 * l21, jnp.finfo(S.dtype).tiny))
    z = jnp.zeros_like(l11)
    W = jnp.stack(
        [jnp.stack([1.0 / l11, z], -1), jnp.stack([-l21 / (l11 * l22), 1.0 / l22], -1)], -2
    )
    m = 0.5 * (e1.center + e2.center)
    c1 = _matvec(W, e1.center - m)
    c2 = _matvec(W, e2.center - m)
    return c1, W @ shape_factor(e1), c2, W @ shape_factor(e2)


def _far_apart(e1: Ellipse, e2: Ellipse):
    d = e1.center - e2.center
    reach = jnp.max(e1.axes, axis=-1) + jnp.max(e2.axes, axis=-1)
    return jnp.sum(d * d, axis=-1) > reach * reach


def _check_pair(e1, e2, *args, **kwargs):
    _checks.ellipse("e1", e1)
    _checks.ellipse("e2", e2)


@entry_point(_check_pair)
def ellipse_intersection_area(e1: Ellipse, e2: Ellipse) -> Float[Array, "*batch"]:
    """Exact area (pixels²) of the intersection of two ellipses; batches broadcast."""
    c1, L1, c2, L2 = _normalised(e1, e2)
    area, _, _ = _intersection_area_normalised(c1, L1, c2, L2)
    # Undo the whitening: areas scale by 1 / det W = π a₁b₁ / a₁' b₁'.
    a1_true = jnp.pi * e1.axes[..., 0] * e1.axes[..., 1]
    _, det1 = _inv2(L1)
    area = area * a1_true / (jnp.pi * det1)
    return jnp.where(_far_apart(e1, e2), 0.0, area)


@entry_point(_check_pair)
def ellipse_iou(e1: Ellipse, e2: Ellipse) -> Float[Array, "*batch"]:
    """Exact intersection-over-union of two ellipses, in [0, 1]; batches broadcast."""
    c1, L1, c2, L2 = _normalised(e1, e2)
    inter, a1, a2 = _intersection_area_normalised(c1, L1, c2, L2)
    iou = inter / (a1 + a2 - inter)
    return jnp.where(_far_apart(e1, e2), 0.0, jnp.clip(iou, 0.0, 1.0))


@entry_point(_check_pair)
def gaussian_wasserstein(e1: Ellipse, e2: Ellipse) -> Float[Array, "*batch"]:
    """Squared 2-Wasserstein distance (pixels²) between the ellipses' Gaussians.

    Each ellipse is the Gaussian ``N(c, Σ)`` with ``Σ = R diag(a², b²) Rᵀ`` (as in GWD,
    Yang et al. 2021). Closed form for 2×2:
    ``|c₁−c₂|² + tr Σ₁ + tr Σ₂ − 2 √(tr Σ₁Σ₂ + 2 √(det Σ₁ det Σ₂))``. Zero iff equal.
    """
    S1, S2 = shape_matrix(e1), shape_matrix(e2)
    d = e1.center - e2.center
    det1 = (e1.axes[..., 0] * e1.axes[..., 1]) ** 2
    det2 = (e2.axes[..., 0] * e2.axes[..., 1]) ** 2
    tr12 = jnp.sum(S1 * S2, axis=(-1, -2))
    cross = jnp.sqrt(jnp.maximum(tr12 + 2.0 * jnp.sqrt(det1 * det2), 0.0))
    tr1 = jnp.sum(e1.axes * e1.axes, axis=-1)
    tr2 = jnp.sum(e2.axes * e2.axes, axis=-1)
    return jnp.maximum(jnp.sum(d * d, axis=-1) + tr1 + tr2 - 2.0 * cross, 0.0)


def bhattacharyya_components(dx, dy, s1, s2):
    """Bhattacharyya distance of two Gaussians given by components: the offset ``(dx, dy)``
    of their centres and their shape matrices as ``(xx, xy, yy)`` triples, all broadcasting
    arrays. The elementwise kernel of ``bhattacharyya_gaussian``, for callers that hold each
    component as its own array: the RANSAC pre-score (``jaxell.pose.ransac``) scores every
    pose against every candidate this way, where the stacked ``(..., 2, 2)`` form ran 20×
    slower under XLA:CPU (tiny minor dimensions, materialised stacks)."""
    sxx, sxy, syy = (0.5 * (a + b) for a, b in zip(s1, s2, strict=True))
    det_s = sxx * syy - sxy * sxy
    det1 = s1[0] * s1[2] - s1[1] * s1[1]
    det2 = s2[0] * s2[2] - s2[1] * s2[1]
    maha = (syy * dx * dx - 2.0 * sxy * dx * dy + sxx * dy * dy) / det_s
    tiny = jnp.finfo(jnp.result_type(det_s)).tiny
    logs = jnp.log(jnp.maximum(det_s, tiny)) - 0.5 * (
        jnp.log(jnp.maximum(det1, tiny)) + jnp.log(jnp.maximum(det2, tiny))
    )
    return jnp.maximum(0.125 * maha + 0.5 * logs, 0.0)


def bhattacharyya_coefficient_components(dx, dy, s1, s2):
    """The Bhattacharyya coefficient ``exp(−D_B)`` in (0, 1], by components as
    ``bhattacharyya_components``: ``exp(−⅛ Δᵀ Σ⁻¹ Δ) · (det Σ₁ det Σ₂)^¼ / (det Σ)^½``.

    Square roots where the distance takes logarithms: 1.5× cheaper per pair under XLA:CPU,
    for the RANSAC pre-score's 10⁵ pairs per frame. Degenerate (zero-area) Gaussians give 0.
    """
    sxx, sxy, syy = (0.5 * (a + b) for a, b in zip(s1, s2, strict=True))
    det_s = sxx * syy - sxy * sxy
    det1 = s1[0] * s1[2] - s1[1] * s1[1]
    det2 = s2[0] * s2[2] - s2[1] * s2[1]
    tiny = jnp.finfo(jnp.result_type(det_s)).tiny
    det_s = jnp.maximum(det_s, tiny)
    maha = (syy * dx * dx - 2.0 * sxy * dx * dy + sxx * dy * dy) / det_s
    return jnp.exp(-0.125 * maha) * jnp.sqrt(jnp.sqrt(jnp.maximum(det1 * det2, 0.0)) / det_s)


def bhattacharyya_gaussian(c1, S1, c2, S2):
    """Bhattacharyya distance of ``N(c1, S1)`` and ``N(c2, S2)`` (centres ``(..., 2)``, shape
    matrices ``(..., 2, 2)``): the kernel of ``bhattacharyya`` for callers holding Σ already."""
    d = c1 - c2
    parts = lambda S: (S[..., 0, 0], 0.5 * (S[..., 0, 1] + S[..., 1, 0]), S[..., 1, 1])
    return bhattacharyya_components(d[..., 0], d[..., 1], parts(S1), parts(S2))


@entry_point(_check_pair)
def bhattacharyya(e1: Ellipse, e2: Ellipse) -> Float[Array, "*batch"]:
    """Bhattacharyya distance between the ellipses' Gaussians (as in ``gaussian_wasserstein``).

    ``⅛ Δᵀ Σ⁻¹ Δ + ½ ln(det Σ / √(det Σ₁ det Σ₂))`` with ``Σ = (Σ₁ + Σ₂) / 2``; the
    coefficient ``exp(−D)`` is in (0, 1] and is 1 iff the ellipses are equal.
    """
    return bhattacharyya_gaussian(e1.center, shape_matrix(e1), e2.center, shape_matrix(e2))
