"""Ellipsoid from ellipse observations in calibrated views (Rubino, Crocco & Del Bue, 2018).

Each view ``i`` gives ``β_i C*_i = P_i Q* P_iᵀ`` for an unknown scale ``β_i``. With ``vech``
the 6 (10) upper-triangular entries of a symmetric 3×3 (4×4) matrix, this is linear,
``G(P_i) vech(Q*) − β_i vech(C*_i) = 0``, and stacking the views gives a homogeneous system in
``(vech Q*, β_1 … β_n)`` solved by SVD. Conditioning, which the closed form needs to be
accurate in pixel and metre units:

- per view, the image is centred on the ellipse and scaled by its size (``H_i``), so that
  ``C*'_i = H_i C*_i H_iᵀ`` is O(1), and its ``vech`` is scaled to unit norm;
- in the world, coordinates are centred on the triangulated ellipse centres and scaled by the
  object's apparent size, ``X = s X' + X₀``.

The solution is mapped back, normalised so that ``Q*[3, 3] = −1`` and converted to a canonical
``Ellipsoid``. Observations that no ellipsoid explains exactly (ellipses inscribed in boxes, the
paper's annotation procedure) can make the free quadric a hyperboloid: 9 % of 3-view problems
with 2 px box noise in ``tests/geometry/test_reconstruct.py``'s setting. Those fall back on a
centre-constrained solve: the centre is the triangulated ellipse centres, the shape matrix is
the least-squares solution of the then linear system, its eigenvalues clamped to ≥ 1 % of the
largest. ``valid`` is False only when the system is rank-deficient (fewer than three usable
views, or views that do not constrain the shape) or no ellipsoid results.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxell.geometry import validation as _checks
from jaxell.geometry.ellipse import Ellipse, ellipse_to_dual
from jaxell.geometry.ellipsoid import Ellipsoid, dual_to_ellipsoid
from jaxell.geometry.validation import is_traced

__all__ = ["reconstruct_ellipsoid"]

_PAIRS3 = list(itertools.combinations_with_replacement(range(3), 2))  # 6
_PAIRS4 = list(itertools.combinations_with_replacement(range(4), 2))  # 10


def _vech_map(P):
    """``G (..., 6, m)`` with ``vech(P Q Pᵀ) = G vech(Q)`` for symmetric ``Q (n, n)``.

    ``P (..., 3, n)`` with ``n`` 3 (m = 6) or 4 (m = 10).
    """
    pairs = _PAIRS4 if P.shape[-1] == 4 else _PAIRS3
    rows = []
    for i, j in _PAIRS3:
        cols = []
        for k, l in pairs:
            if k == l:
                cols.append(P[..., i, k] * P[..., j, k])
            else:
                cols.append(P[..., i, k] * P[..., j, l] + P[..., i, l] * P[..., j, k])
        rows.append(jnp.stack(cols, axis=-1))
    return jnp.stack(rows, axis=-2)


def _eye(n, dtype, batch):
    return jnp.broadcast_to(jnp.eye(n, dtype=dtype), tuple(batch) + (n, n))


def _vech3(C):
    return jnp.stack([C[..., i, j] for i, j in _PAIRS3], axis=-1)


def _unvech4(v):
    rows = [[None] * 4 for _ in range(4)]
    for n, (k, l) in enumerate(_PAIRS4):
        rows[k][l] = rows[l][k] = v[..., n]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _triangulate(centers, P, w):
    """Least-squares point ``(..., 3)`` seen at ``centers (..., V, 2)``; views weighted by ``w``."""
    Pn = P / jnp.linalg.norm(P, axis=(-1, -2), keepdims=True)
    r1 = centers[..., 0:1] * Pn[..., 2, :] - Pn[..., 0, :]
    r2 = centers[..., 1:2] * Pn[..., 2, :] - Pn[..., 1, :]
    A = jnp.concatenate([r1, r2], axis=-2) * jnp.concatenate([w, w], axis=-1)[..., None]
    _, _, vt = jnp.linalg.svd(A, full_matrices=False)
    X = vt[..., -1, :]
    return X[..., :3] / jnp.where(X[..., 3:] == 0, 1.0, X[..., 3:])


def _kernel(ellipses: Ellipse, P, mask):
    dtype = P.dtype
    V = P.shape[-3]
    w = mask.astype(dtype)
    # Per-view image conditioning: centre on the ellipse, scale by its size.
    scale = jnp.sqrt(ellipses.axes[..., 0] * ellipses.axes[..., 1])
    zero, one = jnp.zeros_like(scale), jnp.ones_like(scale)
    cx, cy = ellipses.center[..., 0], ellipses.center[..., 1]
    H = jnp.stack(
        [
            jnp.stack([1 / scale, zero, -cx / scale], -1),
            jnp.stack([zero, 1 / scale, -cy / scale], -1),
            jnp.stack([zero, zero, one], -1),
        ],
        -2,
    )
    # World conditioning: X = s X' + X0 around the triangulated centres.
    X0 = _triangulate(ellipses.center, P, w)
    Ph = H @ P
    h = jnp.sum(Ph[..., :3] * X0[..., None, None, :], axis=-1) + Ph[..., 3]  # (..., V, 3)
    hz = jnp.where(h[..., 2] == 0, 1.0, h[..., 2])
    proj = h[..., :2] / hz[..., None]
    J = (Ph[..., :2, :3] - proj[..., :, None] * Ph[..., None, 2, :3]) / hz[..., None, None]
    size = 1.0 / jnp.sqrt(jnp.sum(J * J, axis=(-1, -2)) / 2.0)  # apparent radius ⇒ metres
    s = jnp.sum(size * w, axis=-1) / jnp.maximum(jnp.sum(w, axis=-1), 1.0)
    T = jnp.concatenate(
        [
            jnp.concatenate([s[..., None, None] * _eye(3, dtype, s.shape), X0[..., :, None]], -1),
            jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], dtype), s.shape + (1, 4)),
        ],
        -2,
    )
    Pc = Ph @ T[..., None, :, :]

    Cn = H @ ellipse_to_dual.kernel(ellipses) @ jnp.swapaxes(H, -1, -2)
    c = _vech3(Cn)
    c = c / jnp.linalg.norm(c, axis=-1, keepdims=True)
    G = _vech_map(Pc)
    G = G / jnp.linalg.norm(G, axis=(-1, -2), keepdims=True)
    G = G * w[..., None, None]
    # Rows: 6 per view, [G_i | −c_i in column i]; plus one row per view pinning β_i = 0 when
    # the view is masked out, so that masked views do not enlarge the null space.
    eye = _eye(V, dtype, w.shape[:-1])
    beta_cols = -(c * w[..., None])[..., :, :, None] * eye[..., :, None, :]  # (..., V, 6, V)
    top = jnp.concatenate([G, beta_cols], axis=-1).reshape(G.shape[:-3] + (6 * V, 10 + V))
    pin = jnp.concatenate(
        [jnp.zeros(w.shape + (10,), dtype), eye * (1.0 - w)[..., :, None]], axis=-1
    )
    M = jnp.concatenate([top, pin], axis=-2)
    _, sv, vt = jnp.linalg.svd(M, full_matrices=False)
    sol = vt[..., -1, :]
    Qc = _unvech4(sol[..., :10])
    Q = T @ Qc @ jnp.swapaxes(T, -1, -2)
    ellipsoid, ok = dual_to_ellipsoid.kernel(Q)
    # A second (near-)null vector means the views do not determine the quadric.
    rank_ok = sv[..., -2] > 1e3 * jnp.finfo(dtype).eps * sv[..., 0]
    enough = jnp.sum(mask, axis=-1) >= 3
    beta = sol[..., 10:] * w
    consistent = (jnp.all(beta >= 0, axis=-1) | jnp.all(beta <= 0, axis=-1)) & jnp.all(
        jnp.isfinite(sol), axis=-1
    )
    ok = ok & consistent

    # Fallback for inconsistent observations (e.g. ellipses inscribed in boxes), where the free
    # quadric can come out a hyperboloid: fix the centre at the triangulated ellipse centres
    # (the origin of the conditioned frame) and solve β_i C*_i = M_i Σ M_iᵀ − g_i g_iᵀ for the
    # shape Σ in least squares, then clamp its eigenvalues to a proper ellipsoid.
    Mi, gi = Pc[..., :3], Pc[..., 3]
    Gs = _vech_map(Mi)  # (..., V, 6, 6)
    rhs = _vech3(gi[..., :, None] * gi[..., None, :])
    norm = jnp.linalg.norm(Gs, axis=(-1, -2))
    Gs, rhs = Gs / norm[..., None, None], rhs / norm[..., None]
    A = jnp.concatenate([Gs * w[..., None, None], beta_cols], axis=-1)
    A = A.reshape(Gs.shape[:-3] + (6 * V, 6 + V))
    b = (rhs * w[..., None]).reshape(rhs.shape[:-2] + (6 * V,))
    A = jnp.concatenate([A, pin[..., 4:]], axis=-2)
    b = jnp.concatenate([b, jnp.zeros(w.shape, dtype)], axis=-1)
    # Keep the module's LAPACK calls in one chain: unordered ones in one XLA:CPU program can
    # deadlock its thread pool (jaxell.hlo). Nothing else orders this SVD after the free
    # solution's SVD and eigh, so scale the system by a factor read from their result: 1 or 2,
    # which leaves the solution unchanged, and which XLA cannot fold away as it does an
    # optimization barrier (tests/test_hlo.py checks the compiled program).
    f = jnp.where(ellipsoid.axes[..., :1] >= 0, 1.0, 2.0).astype(dtype)
    A, b = A * f[..., None], b * f
    x = _lstsq(A, b)
    S = _unvech3(x[..., :6])
    lam, vec = jnp.linalg.eigh(S)
    lam = jnp.maximum(lam, 1e-2 * lam[..., -1:])
    S = (vec * lam[..., None, :]) @ jnp.swapaxes(vec, -1, -2)
    zero3 = jnp.zeros(S.shape[:-1] + (1,), dtype)
    Qf = jnp.concatenate(
        [
            jnp.concatenate([S, zero3], -1),
            jnp.concatenate(
                [jnp.swapaxes(zero3, -1, -2), -jnp.ones(S.shape[:-2] + (1, 1), dtype)], -1
            ),
        ],
        -2,
    )
    fixed, ok_fixed = dual_to_ellipsoid.kernel(T @ Qf @ jnp.swapaxes(T, -1, -2))
    ok_fixed = ok_fixed & (lam[..., -1] > 0) & jnp.all(jnp.isfinite(x), axis=-1)
    out = jax.tree.map(
        lambda a, b: jnp.where(ok.reshape(ok.shape + (1,) * (a.ndim - ok.ndim)), a, b),
        ellipsoid,
        fixed,
    )
    return out, (ok | ok_fixed) & rank_ok & enough


def _unvech3(v):
    rows = [[None] * 3 for _ in range(3)]
    for n, (k, l) in enumerate(_PAIRS3):
        rows[k][l] = rows[l][k] = v[..., n]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _lstsq(A, b):
    """Least squares for a batch of full-column-rank systems, by SVD."""
    u, sv, vt = jnp.linalg.svd(A, full_matrices=False)
    sv_inv = jnp.where(sv > 1e3 * jnp.finfo(A.dtype).eps * sv[..., :1], 1.0 / sv, 0.0)
    return jnp.einsum("...ji,...j,...kj,...k->...i", vt, sv_inv, u, b)


def _first(mask: np.ndarray) -> tuple[int, ...]:
    """Index of the first True entry, ``()`` for a scalar."""
    return tuple(int(j) for j in np.argwhere(mask)[0]) if mask.ndim else ()


def reconstruct_ellipsoid(
    ellipses: Ellipse,
    P: Float[Array, "*batch V 3 4"],
    mask: Bool[Array, "*batch V"] | None = None,
) -> tuple[Ellipsoid, Bool[Array, "*batch"]]:
    """Ellipsoid(s) from ellipse observations in ``V ≥ 3`` views with known cameras.

    **Arguments:**
    - `ellipses`: batch shape `(..., V)`, pixels; one observation per view.
    - `P (..., V, 3, 4)`: projection matrices ``K [R | t]``.
    - `mask (..., V)`: views to use (default: all); lets objects seen in different numbers of
      views share one batch.

    **Returns:** the canonical `Ellipsoid (...)` (metres) and `valid (...)`.

    Called with concrete arrays this validates its inputs and raises ``ValueError`` for fewer
    than three views or a degenerate configuration (naming the object's index); under
    ``jit``/``vmap`` it never raises and reports failures in ``valid``.
    """
    if mask is None:
        mask = jnp.ones(jnp.shape(P)[:-2], dtype=bool)
    if is_traced(ellipses, P, mask):
        return _kernel(ellipses, P, mask)
    _checks.ellipse("ellipses", ellipses)
    Pa = _checks.matrix("P", P, (3, 4))
    m = np.asarray(mask, dtype=bool)
    if Pa.shape[:-2] != tuple(ellipses.shape) or m.shape != tuple(ellipses.shape):
        raise ValueError(
            f"ellipses (batch {tuple(ellipses.shape)}), P {Pa.shape} and mask {m.shape} must "
            "share the batch shape (..., V)"
        )
    n_views = m.sum(axis=-1)
    if (n_views < 3).any():
        i = _first(n_views < 3)
        raise ValueError(
            f"reconstruct_ellipsoid needs >= 3 views per object; object {i} has {int(n_views[i])}"
        )
    ellipsoid, valid = _jit_kernel(ellipses, jnp.asarray(P), jnp.asarray(m))
    bad = ~np.asarray(valid)
    if bad.any():
        i = _first(bad)
        raise ValueError(
            f"reconstruct_ellipsoid: degenerate configuration for object {i}: the views do not "
            "determine a real ellipsoid (too few distinct viewpoints, or ellipses inconsistent "
            "with the cameras)"
        )
    return ellipsoid, valid


_jit_kernel = jax.jit(_kernel)
reconstruct_ellipsoid.kernel = _kernel
