"""Perspective-three-point: the camera pose from three bearing–point correspondences.

The solver follows the structure of Lambda Twist (Persson & Nordberg, ECCV 2018), written for
XLA on CPU: every quantity is a batch of scalars (vectors are tuples of three arrays), with
fixed shapes and validity masks. XLA computes each output element independently and
recomputes shared subexpressions inside every consumer fusion; left alone it recomputes the
whole solver for each of the 48 outputs. The solver is therefore cut into three stages
(candidate rays; refined depths; poses), each materialised behind a conditional that XLA
cannot fuse across (``_barrier``), and later stages re-read the inputs rather than receive
derived per-problem values: on this CPU, moving an array through memory costs more than
recomputing a dot product.

With unit bearings ``y_i``, depths ``λ_i`` and ``a_ij = |x_i − x_j|²``, ``b_ij = y_i · y_j``,
the camera-frame points ``λ_i y_i`` must keep the world distances:

    λ_i² + λ_j² − 2 b_ij λ_i λ_j = a_ij,   i.e.  λᵀ M_ij λ = a_ij.

1. Eliminating the constants gives two homogeneous conics in the λ-plane,
   ``D₁ = a₂₃ M₁₂ − a₁₂ M₂₃`` and ``D₂ = a₂₃ M₁₃ − a₁₃ M₂₃``; the solutions are their (≤ 4)
   common rays.
2. A real root γ of the cubic ``det(D₁ + γ D₂) = 0`` gives a degenerate member ``D₀``, a pair of
   real lines through those rays. The cubic is solved by Newton's method from an initial
   point that Lambda Twist's case analysis places next to an outer root (one square root, no
   ``cbrt``/``arccos``): with the true solution real, every real root yields real lines.
3. ``D₀`` is split into its two lines ``l, m`` through its adjugate: ``adj D₀ = −p pᵀ`` with
   ``p = l × m``, and ``D₀ + [p]ₓ = 2 l mᵀ`` (rank one).
4. Each line meets a second conic of the pencil in two rays (a quadratic); each ray is scaled
   to satisfy ``Σ λᵀ M_ij λ = Σ a_ij`` and refined by Gauss–Newton on the three equations.
5. The pose follows in closed form: ``R = B A⁻¹`` with ``A = [x₂−x₁, x₃−x₁, (x₂−x₁)×(x₃−x₁)]``
   and ``B`` the same of the camera points, ``t = λ₁ y₁ − R x₁``.

Degenerate input (coincident or collinear points, no real solution, points behind the camera:
a non-positive depth along a ray or a ray with ``z ≤ 0``, as for a pinhole camera) gives
``valid = False`` in that slot; valid slots never hold NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxell.geometry import validation as _checks

__all__ = ["p3p"]


# ----------------------------------------------------------------------------- scalar algebra
# Vectors are 3-tuples and symmetric matrices 6-tuples (m00, m01, m02, m11, m12, m22) of
# same-shaped arrays: elementwise code that XLA fuses into one loop.


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


def _where(c, a, b):
    return tuple(jnp.where(c, x, y) for x, y in zip(a, b, strict=True))


def _sym_mul(S, v):
    m00, m01, m02, m11, m12, m22 = S
    return (
        m00 * v[0] + m01 * v[1] + m02 * v[2],
        m01 * v[0] + m11 * v[1] + m12 * v[2],
        m02 * v[0] + m12 * v[1] + m22 * v[2],
    )


def _sym_adj(S):
    """Adjugate of a symmetric matrix (symmetric), and its determinant."""
    a, b, c, d, e, f = S
    m00, m01, m02 = d * f - e * e, c * e - b * f, b * e - c * d
    m11, m12, m22 = a * f - c * c, b * c - a * e, a * d - b * b
    return (m00, m01, m02, m11, m12, m22), a * m00 + b * m01 + c * m02


def _sym_trace_prod(S, T):
    """tr(S T) for symmetric S, T."""
    return S[0] * T[0] + S[3] * T[3] + S[5] * T[5] + 2.0 * (S[1] * T[1] + S[2] * T[2] + S[4] * T[4])


def _sym_axpy(S, g, T):
    return tuple(s + g * t for s, t in zip(S, T, strict=True))


def _cubic_root(c3, c2, c1, c0, n_iter):
    """A real root of ``c3 γ³ + c2 γ² + c1 γ + c0``, polished by Newton's method.

    Depressed form ``x³ + p x + q`` (``γ = x − b/3``). With one real root (discriminant
    ``(q/2)² + (p/3)³ > 0``), Cardano's formula in its cancellation-free form gives it with one
    ``cbrt``. With three, Lambda Twist's start: the quadratic model of the cubic around a
    stationary point gives a point next to an outer (simple) root, from which Newton converges
    quadratically; no ``arccos`` is needed.
    """
    c3s = jnp.where(c3 != 0, c3, 1.0)
    b, c, d = c2 / c3s, c1 / c3s, c0 / c3s
    h = lambda r: ((r + b) * r + c) * r + d
    p = c - b * b / 3.0
    q = (2.0 * b * b / 27.0 - c / 3.0) * b + d
    disc = 0.25 * q * q + p * p * p / 27.0
    one_real = disc > 0
    w = -0.5 * q - jnp.where(q >= 0, 1.0, -1.0) * jnp.sqrt(jnp.where(one_real, disc, 0.0))
    u = jnp.cbrt(w)
    u_safe = jnp.where(u != 0, u, 1.0)
    cardano = jnp.where(u != 0, u - p / (3.0 * u_safe), 0.0) - b / 3.0
    # Three real roots: stationary points t1 < t2 exist (p < 0).
    v = jnp.sqrt(jnp.maximum(-3.0 * p, 0.0))  # = sqrt(b² − 3c)
    t1 = (-b - v) / 3.0
    t2 = (-b + v) / 3.0
    k1 = h(t1)
    left = k1 > 0
    k = jnp.where(left, k1, h(t2))
    step = jnp.sqrt(jnp.abs(k) / jnp.where(v > 0, v, 1.0))
    outer = jnp.where(left, t1 - step, t2 + step)
    r = jnp.where(one_real, cardano, outer)
    for _ in range(n_iter):
        f = h(r)
        df = (3.0 * r + 2.0 * b) * r + c
        r = r - jnp.where(df != 0, f / jnp.where(df != 0, df, 1.0), 0.0)
    return r


def _split_lines(D):
    """Lines ``l, m`` with ``D ∝ l mᵀ + m lᵀ`` for a rank-2 symmetric ``D``; real or not."""
    scale = jnp.abs(D[0])
    for d in D[1:]:
        scale = jnp.maximum(scale, jnp.abs(d))
    inv = 1.0 / jnp.where(scale > 0, scale, 1.0)
    D = tuple(x * inv for x in D)
    B, _ = _sym_adj(D)  # = −p pᵀ
    b00, b01, b02, b11, b12, b22 = B
    # Column of B with the largest |diagonal|.
    use1 = jnp.abs(b11) > jnp.abs(b00)
    best01 = jnp.where(use1, b11, b00)
    use2 = jnp.abs(b22) > jnp.abs(best01)
    bii = jnp.where(use2, b22, best01)
    col = _where(use2, (b02, b12, b22), _where(use1, (b01, b11, b12), (b00, b01, b02)))
    real = bii <= 0
    beta = jnp.sqrt(jnp.where(bii < 0, -bii, 1.0))
    p = _where(bii < 0, _scale(col, 1.0 / beta), (jnp.zeros_like(bii),) * 3)
    # C = D + [p]ₓ has rank one: C = 2 l mᵀ (or 2 m lᵀ). Row and column of its largest entry.
    d00, d01, d02, d11, d12, d22 = D
    C = (
        (d00, d01 - p[2], d02 + p[1]),
        (d01 + p[2], d11, d12 - p[0]),
        (d02 - p[1], d12 + p[0], d22),
    )
    best = jnp.abs(C[0][0])
    row, colv = C[0], (C[0][0], C[1][0], C[2][0])
    for i in range(3):
        for j in range(3):
            if i == 0 and j == 0:
                continue
            better = jnp.abs(C[i][j]) > best
            best = jnp.where(better, jnp.abs(C[i][j]), best)
            row = _where(better, C[i], row)
            colv = _where(better, (C[0][j], C[1][j], C[2][j]), colv)
    return row, colv, real


def _line_rays(n, Q):
    """The two rays ``λ`` with ``n · λ = 0`` and ``λᵀ Q λ = 0``, and whether they are real."""
    an = tuple(jnp.abs(x) for x in n)
    # Basis of the plane n⊥ from the coordinate axis least aligned with n.
    e0 = (an[0] <= an[1]) & (an[0] <= an[2])
    e1 = ~e0 & (an[1] <= an[2])
    one, zero = jnp.ones_like(n[0]), jnp.zeros_like(n[0])
    e = _where(e0, (one, zero, zero), _where(e1, (zero, one, zero), (zero, zero, one)))
    p = _cross(n, e)
    q = _cross(n, p)
    Qp, Qq = _sym_mul(Q, p), _sym_mul(Q, q)
    A, B, C = _dot(p, Qp), _dot(p, Qq), _dot(q, Qq)
    disc = B * B - A * C
    ok = disc >= 0
    r1 = -B - jnp.where(B >= 0, 1.0, -1.0) * jnp.sqrt(jnp.where(ok, disc, 0.0))
    # (u, v) = (r1, A) and (C, r1) solve A u² + 2B uv + C v² = 0 without a division.
    ray1 = tuple(r1 * pi + A * qi for pi, qi in zip(p, q, strict=True))
    ray2 = tuple(C * pi + r1 * qi for pi, qi in zip(p, q, strict=True))
    return ray1, ray2, ok


def _inv3(a1, a2, a3):
    """Rows of the inverse of the matrix with columns ``a1, a2, a3``, and its determinant."""
    r1, r2, r3 = _cross(a2, a3), _cross(a3, a1), _cross(a1, a2)
    det = _dot(a1, r1)
    inv = 1.0 / jnp.where(det != 0, det, 1.0)
    return (_scale(r1, inv), _scale(r2, inv), _scale(r3, inv)), det


def _solve3(J, r):
    """Solve ``J δ = r`` for 3×3 ``J`` given as rows (Cramer's rule via cross products)."""
    c0 = _cross(J[1], J[2])
    det = _dot(J[0], c0)
    inv = 1.0 / jnp.where(det != 0, det, 1.0)
    # δ = adj(J) r / det; adj(J) columns are the cross products of the rows.
    c1 = _cross(J[2], J[0])
    c2 = _cross(J[0], J[1])
    return tuple((c0[k] * r[0] + c1[k] * r[1] + c2[k] * r[2]) * inv for k in range(3))


# ----------------------------------------------------------------------------- solver


# XLA computes every output element independently and recomputes shared cheap subexpressions
# in each consumer fusion; materialising the values that many outputs share is cheaper.
def _barrier(tree):
    """Materialise ``tree``: XLA does not fuse across a conditional.

    Both branches return ``tree`` unchanged (so the predicate, which XLA cannot fold, does not
    matter); they are written differently only so that JAX keeps the conditional.
    """
    x = jax.tree.leaves(tree)[0].reshape(-1)[0]

    def also_same(t):
        return jax.tree.map(lambda a: jnp.logical_not(~a) if a.dtype == bool else 0.0 - (-a), t)

    return jax.lax.cond(x == x, lambda t: t, also_same, tree)


def _problem(y, x):
    """Per-problem quantities, cheap enough to recompute in every stage from the inputs
    rather than to store: unit bearings, their cosines ``b_ij``, squared distances ``a_ij``."""
    tiny = jnp.finfo(y[0][0].dtype).tiny
    y = tuple(_scale(v, jax.lax.rsqrt(jnp.maximum(_dot(v, v), tiny))) for v in y)
    b = (_dot(y[0], y[1]), _dot(y[0], y[2]), _dot(y[1], y[2]))
    d12, d13, d23 = _sub(x[1], x[0]), _sub(x[2], x[0]), _sub(x[2], x[1])
    a = (_dot(d12, d12), _dot(d13, d13), _dot(d23, d23))
    return y, b, a, (d12, d13)


def _rays(y, x, n_cubic):
    """Stage 1: the four candidate rays (each a 3-tuple) and whether each is real."""
    _, (b12, b13, b23), (a12, a13, a23), _ = _problem(y, x)
    zero = jnp.zeros_like(b12)
    one = jnp.ones_like(b12)
    M12 = (one, -b12, zero, one, zero, zero)
    M13 = (one, zero, -b13, zero, zero, one)
    M23 = (zero, zero, zero, one, -b23, one)
    D1 = tuple(a23 * u - a12 * v for u, v in zip(M12, M23, strict=True))
    D2 = tuple(a23 * u - a13 * v for u, v in zip(M13, M23, strict=True))
    adj1, det1 = _sym_adj(D1)
    adj2, det2 = _sym_adj(D2)
    gamma = _cubic_root(det2, _sym_trace_prod(D1, adj2), _sym_trace_prod(adj1, D2), det1, n_cubic)
    D0 = _sym_axpy(D1, gamma, D2)
    # Intersect with the member of the pencil farthest from D0: D1 when |γ| is large.
    Q = _where(jnp.abs(gamma) > 1.0, D1, D2)
    D0, Q = _barrier((D0, Q))
    l, m, real = _split_lines(D0)
    l, m, real = _barrier((l, m, real))
    rays, oks = [], []
    for line in (l, m):
        ray1, ray2, ok_line = _line_rays(line, Q)
        rays += [ray1, ray2]
        oks += [ok_line & real] * 2
    return tuple(rays), tuple(oks)


def _depths(y, x, ray, ok_ray, n_refine):
    """Stage 2: one ray scaled and refined by Gauss–Newton into depths ``λ`` (a 3-tuple)."""
    dtype = y[0][0].dtype
    eps = jnp.finfo(dtype).eps
    y, (b12, b13, b23), (a12, a13, a23), (d12, d13) = _problem(y, x)
    size2 = a12 + a13 + a23
    zero = jnp.zeros_like(b12)
    two = 2.0 + zero
    Ms = (two, -b12, -b13, two, -b23, two)  # Σ M_ij, positive definite
    k2 = size2 / jnp.maximum(_dot(ray, _sym_mul(Ms, ray)), jnp.finfo(dtype).tiny)
    sgn = jnp.where(ray[0] + ray[1] + ray[2] >= 0, 1.0, -1.0)
    lam = _scale(ray, jnp.sqrt(k2) * sgn)

    def residual(lam):
        l1, l2, l3 = lam
        return (
            l1 * l1 + l2 * l2 - 2.0 * b12 * l1 * l2 - a12,
            l1 * l1 + l3 * l3 - 2.0 * b13 * l1 * l3 - a13,
            l2 * l2 + l3 * l3 - 2.0 * b23 * l2 * l3 - a23,
        )

    for i in range(n_refine):
        l1, l2, l3 = lam
        J = (
            (2.0 * (l1 - b12 * l2), 2.0 * (l2 - b12 * l1), zero),
            (2.0 * (l1 - b13 * l3), zero, 2.0 * (l3 - b13 * l1)),
            (zero, 2.0 * (l2 - b23 * l3), 2.0 * (l3 - b23 * l2)),
        )
        lam = _sub(lam, _solve3(J, residual(lam)))
        if i < n_refine - 1:
            lam = _barrier(lam)
    r = residual(lam)
    res = jnp.abs(r[0]) + jnp.abs(r[1]) + jnp.abs(r[2])
    nx = _cross(d12, d13)
    # Non-degenerate: the triangle's area is not negligible against its sides.
    shape_ok = _dot(nx, nx) > (1e3 * eps) * size2 * size2
    # In front of a pinhole camera: positive depth along each ray and positive z.
    in_front = (lam[0] > 0) & (lam[1] > 0) & (lam[2] > 0)
    in_front = in_front & (y[0][2] > 0) & (y[1][2] > 0) & (y[2][2] > 0)
    ok = ok_ray & shape_ok & in_front
    ok = ok & (res <= jnp.sqrt(eps) * size2)
    return lam, ok


def _poses(y, x, lams, oks):
    """Stage 3: ``R = B A⁻¹``, ``t = c₁ − R x₁``, with ``A = [x₂−x₁, x₃−x₁, (x₂−x₁)×(x₃−x₁)]``
    and ``B`` the same of the camera points ``c_i = λ_i y_i``; stacked ``(..., 4, 3, 3)``,
    ``(..., 4, 3)``, ``(..., 4)``."""
    y, _, _, (d12, d13) = _problem(y, x)
    Ai, _ = _inv3(d12, d13, _cross(d12, d13))
    Rs, ts, valid = [], [], []
    for lam, ok in zip(lams, oks, strict=True):
        c1, c2, c3 = _scale(y[0], lam[0]), _scale(y[1], lam[1]), _scale(y[2], lam[2])
        e12, e13 = _sub(c2, c1), _sub(c3, c1)
        Bc = (e12, e13, _cross(e12, e13))  # columns
        R = [
            [Bc[0][i] * Ai[0][j] + Bc[1][i] * Ai[1][j] + Bc[2][i] * Ai[2][j] for j in range(3)]
            for i in range(3)
        ]
        t = [c1[i] - (R[i][0] * x[0][0] + R[i][1] * x[0][1] + R[i][2] * x[0][2]) for i in range(3)]
        ok = ok & jnp.isfinite(R[0][0] + R[1][1] + R[2][2] + t[0] + t[1] + t[2])
        # Valid slots never hold NaN; invalid ones hold the identity pose.
        Rs += [jnp.where(ok, R[i][j], 1.0 if i == j else 0.0) for i in range(3) for j in range(3)]
        ts += [jnp.where(ok, ti, 0.0) for ti in t]
        valid.append(ok)
    batch = valid[0].shape
    R = jnp.stack(Rs, axis=-1).reshape(batch + (4, 3, 3))
    t = jnp.stack(ts, axis=-1).reshape(batch + (4, 3))
    return R, t, jnp.stack(valid, axis=-1)


def _split(bearings, points):
    """``(..., 3, 3)`` bearings and points as tuples of three points, each 3 scalar arrays."""
    y = tuple(tuple(bearings[..., i, k] for k in range(3)) for i in range(3))
    x = tuple(tuple(points[..., i, k] for k in range(3)) for i in range(3))
    return y, x


def _p3p_scalar(y, x, n_cubic, n_refine):
    """Batched-scalar solver. ``y``, ``x``: tuples of three points, each a tuple of 3 arrays.

    Three stages, each materialised by ``_barrier``: (1) per problem, the four candidate rays;
    (2) per ray (a trailing axis of 4), scale, refinement and validity; (3) the poses. The
    inputs are re-read by each stage rather than passing derived per-problem values on:
    on this CPU, moving an array through memory costs more than recomputing a dot product.
    """
    rays, oks = _barrier(_rays(y, x, n_cubic))
    per_ray = [_depths(y, x, r, o, n_refine) for r, o in zip(rays, oks, strict=True)]
    lams, oks = _barrier((tuple(p[0] for p in per_ray), tuple(p[1] for p in per_ray)))
    return _poses(y, x, lams, oks)


def _check_p3p(bearings, points, *args, **kwargs):
    y = _checks.matrix("bearings", bearings, (3, 3))
    x = _checks.matrix("points", points, (3, 3))
    try:
        np.broadcast_shapes(y.shape[:-2], x.shape[:-2])
    except ValueError:
        raise ValueError(
            f"bearings {y.shape} and points {x.shape} have incompatible batch shapes"
        ) from None
    zero = ~(np.linalg.norm(y, axis=-1) > 0)
    if zero.any():
        i = tuple(int(j) for j in np.argwhere(zero)[0])
        raise ValueError(f"bearings must be non-zero rays; the ray at index {i} is zero")
    for name in ("n_cubic", "n_refine"):
        v = kwargs.get(name)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            raise ValueError(f"{name} must be an integer >= 0, got {v!r}")


def p3p(
    bearings: Float[Array, "*batch 3 3"],
    points: Float[Array, "*batch 3 3"],
    *,
    n_cubic: int | None = None,
    n_refine: int | None = None,
) -> tuple[Float[Array, "*batch 4 3 3"], Float[Array, "*batch 4 3"], Bool[Array, "*batch 4"]]:
    """Up to four camera poses from three bearing–point correspondences.

    **Arguments:**
    - `bearings (..., 3, 3)`: rays in the camera frame, one per row (normalised internally).
    - `points (..., 3, 3)`: the matching world points, one per row.
    - `n_cubic`, `n_refine`: Newton iterations of the cubic and Gauss–Newton iterations of the
      depths (defaults: 5 and 2 in float64, 4 and 2 in float32).

    **Returns:** `R (..., 4, 3, 3)`, `t (..., 4, 3)` (world→camera, ``x_cam = R X + t``) and
    `valid (..., 4)`. Invalid slots hold the identity and zero. Called with concrete arrays,
    the inputs are validated first (``ValueError`` naming the argument: non-finite values,
    wrong shapes, a zero ray); traced (under ``jit``/``vmap``) they are not.
    """
    if not _checks.is_traced(bearings, points):
        _check_p3p(bearings, points, n_cubic=n_cubic, n_refine=n_refine)
    dtype = jnp.result_type(bearings, points)
    if n_cubic is None:
        n_cubic = 5 if dtype == jnp.float64 else 4
    if n_refine is None:
        n_refine = 2
    return _p3p_scalar(*_split(bearings, points), n_cubic, n_refine)
