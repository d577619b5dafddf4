"""Pose refinement on ellipse–ellipsoid correspondences, with optimistix.

The paper lists this as future work. The pose is updated as ``R = exp([ω]ₓ) R₀``,
``t = t₀ + δ`` (a minimal, singularity-free parameterisation around the start), and
Levenberg–Marquardt minimises one of two ellipse-to-ellipse residuals between each detected
ellipse and the projection of its ellipsoid (``project_ellipsoid_gaussian``: smooth, no
eigen-decomposition, circles included):

- ``"gaussian"`` (default): per pair ``[c_p − c_d, vech(Σ_p^½ − Σ_d^½)]`` in pixels, 5 values,
  whose squared norm is ``|Δc|² + |Σ_p^½ − Σ_d^½|²_F``, the Gaussian Wasserstein distance of the
  two ellipses when their axes are aligned and an upper bound otherwise; closed form
  (``√Σ = (Σ + √det Σ I) / √(tr Σ + 2√det Σ)`` for 2×2).
- ``"level_set"``: per pair, at ``n_samples`` points ``p`` of the detected ellipse,
  ``(√((p − c_p)ᵀ Σ_p⁻¹ (p − c_p)) − 1) · √(a_d b_d)``: the projected ellipse's implicit
  function, scaled to approximately pixels of radial distance.

``python -m benchmarks.refine`` compares both on synthetic frames; the numbers and the reason
for the default are in its docstring and the project notes.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    ellipse_points,
    project_ellipsoid_gaussian,
    projection_matrix,
    shape_matrix,
)

__all__ = ["refine_pose", "RESIDUALS", "so3_exp", "pose_residuals"]

RESIDUALS = ("gaussian", "level_set")


def so3_exp(w: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Rodrigues' formula with a series near zero: value and gradient finite at ``w = 0``."""
    th2 = jnp.sum(w * w, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    z = jnp.zeros_like(w[..., 0])
    W = jnp.stack(
        [
            jnp.stack([z, -w[..., 2], w[..., 1]], -1),
            jnp.stack([w[..., 2], z, -w[..., 0]], -1),
            jnp.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )
    eye = jnp.broadcast_to(jnp.eye(3, dtype=w.dtype), W.shape)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def _sqrtm2(S):
    """Square root of 2×2 SPD matrices, closed form."""
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    sd = jnp.sqrt(jnp.maximum(det, 0.0))
    tr = S[..., 0, 0] + S[..., 1, 1]
    eye = jnp.broadcast_to(jnp.eye(2, dtype=S.dtype), S.shape)
    return (S + sd[..., None, None] * eye) / jnp.sqrt(jnp.maximum(tr + 2 * sd, 1e-30))[
        ..., None, None
    ]


def pose_residuals(R, t, ellipses: Ellipse, ellipsoids: Ellipsoid, K, mask, residual, n_samples):
    """Residual vector ``(n · m,)`` of a pose; masked or invalid pairs contribute zeros."""
    P = projection_matrix.kernel(K, R, t)
    n = ellipses.shape[-1]
    Pb = jnp.broadcast_to(P, (n, 3, 4))
    c_p, S_p, ok = project_ellipsoid_gaussian(ellipsoids, Pb)
    use = mask & ok
    if residual == "gaussian":
        S_d = shape_matrix(ellipses)
        dS = _sqrtm2(S_p) - _sqrtm2(S_d)
        r = jnp.concatenate(
            [
                c_p - ellipses.center,
                jnp.stack([dS[:, 0, 0], math.sqrt(2.0) * dS[:, 0, 1], dS[:, 1, 1]], -1),
            ],
            -1,
        )
    elif residual == "level_set":
        pts = ellipse_points(ellipses, n_samples)  # (n, m, 2)
        det = S_p[:, 0, 0] * S_p[:, 1, 1] - S_p[:, 0, 1] ** 2
        det = jnp.where(use, det, 1.0)
        inv = (
            jnp.stack(
                [
                    jnp.stack([S_p[:, 1, 1], -S_p[:, 0, 1]], -1),
                    jnp.stack([-S_p[:, 1, 0], S_p[:, 0, 0]], -1),
                ],
                -2,
            )
            / det[:, None, None]
        )
        d = pts - c_p[:, None, :]
        q = jnp.einsum("nmi,nij,nmj->nm", d, inv, d)
        scale = jnp.sqrt(ellipses.axes[:, 0] * ellipses.axes[:, 1])
        r = (jnp.sqrt(jnp.maximum(q, 1e-30)) - 1.0) * scale[:, None]
    else:
        raise ValueError(f"residual must be one of {RESIDUALS}, got {residual!r}")
    return jnp.where(use[:, None], r, 0.0).reshape(-1)


def refine_pose(
    R: Float[Array, "*batch 3 3"],
    t: Float[Array, "*batch 3"],
    ellipses: Ellipse,
    ellipsoids: Ellipsoid,
    K: Float[Array, "*batch 3 3"],
    mask: Bool[Array, "*batch n"] | None = None,
    *,
    residual: str = "gaussian",
    n_samples: int = 12,
    max_steps: int = 50,
    rtol: float = 1e-8,
    atol: float = 1e-8,
) -> tuple[
    Float[Array, "*batch 3 3"], Float[Array, "*batch 3"], Int[Array, "*batch"], Int[Array, "*batch"]
]:
    """Refine world→camera poses on ``n`` ellipse–ellipsoid pairs each.

    **Arguments:**
    - `R (..., 3, 3)`, `t (..., 3)`: starting poses.
    - `ellipses`: batch `(..., n)`, pixels; `ellipsoids`: batch `(..., n)`; `K (..., 3, 3)`.
    - `mask (..., n)`: pairs to use (inliers); default all.
    - `residual`: ``"gaussian"`` or ``"level_set"`` (module docstring).

    **Returns:** refined `R`, `t`, the optimistix result code (0 = success; the solver never
    throws, so a batch is never interrupted) and the number of steps. jit- and vmap-able.
    """
    if residual not in RESIDUALS:
        raise ValueError(f"residual must be one of {RESIDUALS}, got {residual!r}")
    if mask is None:
        mask = jnp.ones(ellipses.shape, dtype=bool)
    batch = jnp.shape(t)[:-1]
    if batch:
        f = lambda *a: refine_pose(
            *a, residual=residual, n_samples=n_samples, max_steps=max_steps, rtol=rtol, atol=atol
        )
        return jax.vmap(f)(R, t, ellipses, ellipsoids, K, mask)
    dtype = t.dtype

    def fn(y, _):
        Ry = so3_exp(y[:3]) @ R
        return pose_residuals(Ry, t + y[3:], ellipses, ellipsoids, K, mask, residual, n_samples)

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(fn, solver, jnp.zeros(6, dtype), max_steps=max_steps, throw=False)
    y = sol.value
    return so3_exp(y[:3]) @ R, t + y[3:], sol.result._value, sol.stats["num_steps"]
