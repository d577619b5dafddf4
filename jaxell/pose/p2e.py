"""P2E: the full camera pose from two ellipse–ellipsoid pairs when the camera roll is zero.

The reference implementation of Gaudillière et al. (2020) was never released; this is jaxell's
own derivation under the same assumption: the camera's x axis is horizontal (zero roll about
the optical axis with respect to the scene's ``up``). The orientation is then a pitch θ and a
yaw ψ, and the problem has 5 unknowns (θ, ψ, C).

**Frames.** World directions are expressed in an up-aligned frame (``W up = e_z``). With
forward ``f = (cos θ cos ψ, cos θ sin ψ, sin θ)``, right ``x = (sin ψ, −cos ψ, 0)`` and down
``y = f × x``, the world→camera rotation is ``R(θ, ψ) = R₀(θ) R_z(ψ)ᵀ W``.

**Exact condition.** For a known orientation, each pair gives the camera centre in closed form
by P1E (``jaxell.pose.p1e``: the back-projection cone of the ellipse must be the cone tangent
to the ellipsoid). The two centres must coincide: ``C₁(θ, ψ) = C₂(θ, ψ)``, three equations in
the two angles, exact at the true pose whatever the object shapes.

**One angular parameter, swept.** For a given pitch, yaw and centre follow in closed form from
the directions of the two ellipsoid centres and the known vertical (two points with a known
vertical, as in Kukelova et al., ACCV 2010): with ``v'_k = R₀(θ)ᵀ v_k``,
``Δ = c₁ − c₂ = R_z(ψ)(s₁ v'₁ − s₂ v'₂)``; the vertical component is linear in the depths
``(s₁, s₂)`` and the horizontal norm is kept, a quadratic, so two branches; then
``cos ψ, sin ψ`` from the horizontal vectors. The bearings of the ellipse centres stand in for
the directions of the ellipsoid centres (off by a few pixels: a projected centre is not the
centre of the projection). Sweeping θ on a grid, each (θ, branch) gives a (θ, ψ) whose P1E
consistency ``|C₁ − C₂|²`` is scored; its local minima along θ are the starts.

**Refinement.** From each start, Levenberg–Marquardt on (θ, ψ) solves ``C₁ = C₂``; the pose
is ``R(θ, ψ)`` with the mean of the two centres. The closed form alone is not used for the
pose: when the two objects are a few degrees apart in the image its conditioning is poor
(a 0.1° bearing error moves the centre by a metre), while the P1E positions are not.
A fixed number of hypotheses comes out with a validity mask, for RANSAC to score.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxell.geometry import Ellipse, Ellipsoid, inv3
from jaxell.pose.p1e import p1e_direction

__all__ = ["p2e", "up_frame"]


def up_frame(up: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """A rotation ``W`` with ``W up = e_z`` (rows: two horizontal axes, then ``up``)."""
    up = up / jnp.linalg.norm(up, axis=-1, keepdims=True)
    # A helper axis far from up.
    use_x = jnp.abs(up[..., 0]) < 0.9
    helper = jnp.where(
        use_x[..., None],
        jnp.asarray([1.0, 0.0, 0.0], up.dtype),
        jnp.asarray([0.0, 1.0, 0.0], up.dtype),
    )
    a = jnp.cross(helper, up)
    a = a / jnp.linalg.norm(a, axis=-1, keepdims=True)
    b = jnp.cross(up, a)
    return jnp.stack([a, b, up], axis=-2)


def _r0(theta):
    """Rows ``x, y, f`` of the camera at pitch θ and yaw 0, in the up-aligned frame."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    z = jnp.zeros_like(c)
    f = jnp.stack([c, z, s], axis=-1)
    x = jnp.stack([z, -jnp.ones_like(c), z], axis=-1)
    y = jnp.cross(f, x)
    return jnp.stack([x, y, f], axis=-2)


def _rz(cpsi, spsi):
    z, o = jnp.zeros_like(cpsi), jnp.ones_like(cpsi)
    return jnp.stack(
        [jnp.stack([cpsi, -spsi, z], -1), jnp.stack([spsi, cpsi, z], -1), jnp.stack([z, z, o], -1)],
        -2,
    )


def _up_p2p(v1, v2, c1, c2, theta):
    """Both solutions ``(R_up (..., 2, 3, 3), C (..., 2, 3), s (..., 2, 2), ok (..., 2),
    ψ (..., 2))``.

    ``v_k`` unit directions in the camera frame, ``c_k`` centres in the up-aligned frame.
    ``R_up`` maps up-aligned-frame vectors to the camera frame.
    """
    R0 = _r0(theta)
    w1 = jnp.sum(R0 * v1[..., :, None], axis=-2)  # R0ᵀ v1
    w2 = jnp.sum(R0 * v2[..., :, None], axis=-2)
    D = c1 - c2
    # Linear: s1 w1z − s2 w2z = Dz. Eliminate the depth whose coefficient is larger.
    elim2 = jnp.abs(w2[..., 2]) >= jnp.abs(w1[..., 2])
    # s_a = alpha + beta s_b, with (a, b) = (2, 1) if elim2 else (1, 2).
    den = jnp.where(elim2, w2[..., 2], w1[..., 2])
    den_ok = jnp.abs(den) > 1e-9
    den = jnp.where(den_ok, den, 1.0)
    alpha = jnp.where(elim2, -D[..., 2], D[..., 2]) / den
    beta = jnp.where(elim2, w1[..., 2], w2[..., 2]) / den
    # Horizontal part of s1 w1 − s2 w2 = p + s_b q.
    w1h, w2h = w1[..., :2], w2[..., :2]
    p = jnp.where(elim2[..., None], -alpha[..., None] * w2h, alpha[..., None] * w1h)
    q = jnp.where(elim2[..., None], w1h - beta[..., None] * w2h, beta[..., None] * w1h - w2h)
    A = jnp.sum(q * q, -1)
    B = jnp.sum(p * q, -1)
    Cc = jnp.sum(p * p, -1) - jnp.sum(D[..., :2] ** 2, -1)
    disc = B * B - A * Cc
    ok = den_ok & (disc >= 0) & (A > 0)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))  # clamped: the nearest solution when none is real
    A_safe = jnp.where(A > 0, A, 1.0)
    sb = jnp.stack([(-B + sq) / A_safe, (-B - sq) / A_safe], -1)  # (..., 2)
    sa = alpha[..., None] + beta[..., None] * sb
    s1 = jnp.where(elim2[..., None], sb, sa)
    s2 = jnp.where(elim2[..., None], sa, sb)
    wh = s1[..., None] * w1h[..., None, :] - s2[..., None] * w2h[..., None, :]  # (..., 2, 2)
    n2 = jnp.sum(wh * wh, -1)
    n2s = jnp.where(n2 > 0, n2, 1.0)
    Dh = D[..., None, :2]
    cpsi = jnp.sum(wh * Dh, -1) / n2s
    spsi = (wh[..., 0] * Dh[..., 1] - wh[..., 1] * Dh[..., 0]) / n2s
    Rz = _rz(cpsi, spsi)
    R_up = R0[..., None, :, :] @ jnp.swapaxes(Rz, -1, -2)
    C = c1[..., None, :] - s1[..., None] * jnp.einsum("...ij,...j->...i", Rz, w1[..., None, :])
    ok = ok[..., None] & (s1 > 0) & (s2 > 0) & (n2 > 0)
    return R_up, C, jnp.stack([s1, s2], -1), ok, jnp.arctan2(spsi, cpsi)


def _bearing(ellipse: Ellipse, K):
    h = jnp.concatenate([ellipse.center, jnp.ones_like(ellipse.center[..., :1])], -1)
    v = jnp.einsum("...ij,...j->...i", inv3(K), h)
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _insert(tree, nb: int, dims: tuple[int, ...]):
    """Broadcast every leaf to have ``dims`` inserted after its ``nb`` batch dimensions."""
    return jax.tree.map(
        lambda a: jnp.broadcast_to(
            jnp.expand_dims(a, tuple(range(nb, nb + len(dims)))),
            a.shape[:nb] + dims + a.shape[nb:],
        ),
        tree,
    )


def _rotation(theta, psi, W):
    """``R(θ, ψ) = R₀(θ) R_z(ψ)ᵀ W`` (..., 3, 3), world→camera."""
    return _r0(theta) @ jnp.swapaxes(_rz(jnp.cos(psi), jnp.sin(psi)), -1, -2) @ W


def _consistency(x, e1, e2, q1, q2, K, W, scale):
    """P1E positions of both pairs at orientation ``x = (θ, ψ) (..., 2)``: their difference
    over ``scale`` (the residual), their mean, the rotation and validity."""
    R = _rotation(x[..., 0], x[..., 1], W)
    d1, ok1 = p1e_direction(e1, q1, K, R)
    d2, ok2 = p1e_direction(e2, q2, K, R)
    C1, C2 = q1.center + d1, q2.center + d2
    return (C1 - C2) / scale[..., None], 0.5 * (C1 + C2), R, ok1 & ok2


def _gauss_newton(x, fun, n_iter, h):
    """Levenberg–Marquardt on ``x (..., 2)`` for ``fun(x) -> (r (..., 3), ok)``; central
    differences for the Jacobian (the P1E eigenvector is not differentiable where its other
    two eigenvalues meet, which is exactly the noise-free case).

    One loop iteration evaluates ``fun`` once, on the five points (x and x ± h along each
    axis) stacked: the program holds one copy of P1E, not ``5 · n_iter`` unrolled ones (which
    took 45–83 s to compile, float64, 2026-12-21)."""
    offsets = jnp.asarray([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], x.dtype)

    def iteration(_, x):
        xs = x[None] + h * offsets.reshape((5,) + (1,) * (x.ndim - 1) + (2,))
        r = jax.vmap(lambda xi: fun(xi)[0])(xs)
        j0 = (r[1] - r[2]) / (2 * h)
        j1 = (r[3] - r[4]) / (2 * h)
        r = r[0]
        a = jnp.sum(j0 * j0, -1)
        b = jnp.sum(j0 * j1, -1)
        c = jnp.sum(j1 * j1, -1)
        mu = 1e-9 * (a + c)
        a, c = a + mu, c + mu
        g0, g1 = jnp.sum(j0 * r, -1), jnp.sum(j1 * r, -1)
        det = a * c - b * b
        det = jnp.where(det > 0, det, 1.0)
        step = jnp.stack([(c * g0 - b * g1) / det, (a * g1 - b * g0) / det], -1)
        step = jnp.clip(step, -0.2, 0.2)  # radians: keep a wild first step in the basin
        return x - step

    return jax.lax.fori_loop(0, n_iter, iteration, x)


def p2e(
    ellipses: Ellipse,
    ellipsoids: Ellipsoid,
    K: Float[Array, "*batch 3 3"],
    up: Float[Array, "*batch 3"],
    *,
    n_pitch: int = 48,
    n_hypotheses: int = 4,
    n_iter: int = 10,
    pitch_range: tuple[float, float] = (-1.45, 1.45),
    tolerance: float = 0.05,
) -> tuple[Float[Array, "*batch H 3 3"], Float[Array, "*batch H 3"], Bool[Array, "*batch H"]]:
    """Camera poses from two ellipse–ellipsoid pairs, assuming zero camera roll.

    **Arguments:**
    - `ellipses`: batch `(..., 2)`, pixels; `ellipsoids`: batch `(..., 2)`, world, metres.
    - `K (..., 3, 3)`; `up (..., 3)`: the world's up direction (``SceneModel.up``).
    - `n_pitch`: pitch grid over `pitch_range` (radians); `n_hypotheses`: starts refined (H);
      `n_iter`: Levenberg–Marquardt iterations on (pitch, yaw).
    - `tolerance`: a hypothesis is valid when the two P1E positions agree to this fraction of
      the camera–object distance (0 for exact data; noise leaves a residual).

    **Returns:** `R (..., H, 3, 3)`, `t (..., H, 3)` (world→camera) and `valid (..., H)`.
    """
    e1, e2 = ellipses[..., 0], ellipses[..., 1]
    q1, q2 = ellipsoids[..., 0], ellipsoids[..., 1]
    dtype = e1.center.dtype
    batch = e1.shape
    nb = len(batch)
    W = up_frame(up)
    v1, v2 = _bearing(e1, K), _bearing(e2, K)
    c1 = jnp.einsum("...ij,...j->...i", W, q1.center)
    c2 = jnp.einsum("...ij,...j->...i", W, q2.center)
    scale = jnp.linalg.norm(q1.center - q2.center, axis=-1) + jnp.max(q1.axes, -1)

    # 1. Sweep the pitch: the closed form with the ellipse-centre bearings gives yaw and
    #    position on two branches; the P1E consistency scores each (pitch, yaw).
    grid = jnp.asarray(np.linspace(pitch_range[0], pitch_range[1], n_pitch), dtype)
    th = jnp.broadcast_to(grid, batch + (n_pitch,))
    _, _, _, ok_g, psi_g = _up_p2p(*_insert((v1, v2, c1, c2), nb, (n_pitch,)), th)  # (..., G, 2)
    x_g = jnp.stack([jnp.broadcast_to(th[..., None], psi_g.shape), psi_g], -1)  # (..., G, 2, 2)
    r_g, _, _, ok_p = _consistency(x_g, *_insert((e1, e2, q1, q2, K, W, scale), nb, (n_pitch, 2)))
    cost = jnp.where(ok_g & ok_p, jnp.sum(r_g * r_g, -1), jnp.inf)  # (..., G, 2)
    # Local minima along the pitch, per branch; keep the H lowest.
    inf = jnp.full_like(cost[..., :1, :], jnp.inf)
    left = jnp.concatenate([inf, cost[..., :-1, :]], -2)
    right = jnp.concatenate([cost[..., 1:, :], inf], -2)
    is_min = jnp.isfinite(cost) & (cost <= left) & (cost <= right)
    score = jnp.where(is_min, -jnp.log(cost + 1e-300), -jnp.inf).reshape(batch + (2 * n_pitch,))
    _, idx = jax.lax.top_k(score.astype(jnp.float32), n_hypotheses)
    found = jnp.isfinite(jnp.take_along_axis(score, idx, -1))
    x0 = jnp.take_along_axis(x_g.reshape(batch + (2 * n_pitch, 2)), idx[..., None], -2)

    # 2. Refine (pitch, yaw) jointly so that the two P1E positions coincide.
    argsH = jax.tree.map(
        lambda a: jnp.broadcast_to(
            jnp.expand_dims(a, nb), a.shape[:nb] + (n_hypotheses,) + a.shape[nb:]
        ),
        (e1, e2, q1, q2, K, W, scale),
    )
    fun = lambda x: (lambda out: (out[0], out[3]))(_consistency(x, *argsH))
    h = 1e-6 if dtype == jnp.float64 else 3e-3
    x = _gauss_newton(x0, fun, n_iter, h)
    r, C, R, ok = _consistency(x, *argsH)
    dist = jnp.linalg.norm(C - argsH[2].center, axis=-1)
    agree = jnp.linalg.norm(r, axis=-1) * argsH[-1] <= tolerance * dist
    valid = found & ok & agree & jnp.all(jnp.isfinite(x), -1)
    t = -jnp.einsum("...ij,...j->...i", R, C)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), R.shape)
    return jnp.where(valid[..., None, None], R, eye), jnp.where(valid[..., None], t, 0.0), valid
