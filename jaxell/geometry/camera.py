"""Pinhole cameras and the projection of ellipsoids, ``C* = P Q* Pᵀ``.

Pose convention (DESIGN.md): world→camera, ``x_cam = R X + t``; camera centre ``C = −Rᵀ t``;
``P = K [R | t]``. Pixels: x right, y down, origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxell.geometry import validation as _checks
from jaxell.geometry.ellipse import Ellipse, ellipse_from_factors, gaussian_from_factors
from jaxell.geometry.ellipsoid import Ellipsoid, cross3, shape_factor
from jaxell.geometry.validation import entry_point

__all__ = [
    "projection_matrix",
    "camera_center",
    "project_points",
    "project_ellipsoid",
    "project_ellipsoid_gaussian",
    "det3",
    "inv3",
]


def det3(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch"]:
    """Closed-form 3×3 determinant (``jnp.linalg.det`` is slow on small batches)."""
    return jnp.sum(M[..., 0, :] * cross3(M[..., 1, :], M[..., 2, :]), axis=-1)


def inv3(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    """Closed-form 3×3 inverse, ``adj(M) / det(M)`` (inf/nan where ``M`` is singular).

    Used instead of ``jnp.linalg.inv``/``solve`` inside jitted code: those are LAPACK custom
    calls, which are slow on 3×3 batches and, on XLA:CPU, can deadlock when several run at once
    (each waits in the shared intra-op pool for work that no free thread is left to run).
    """
    r0, r1, r2 = M[..., 0, :], M[..., 1, :], M[..., 2, :]
    # The columns of adj(M) are the cross products of pairs of rows.
    adj = jnp.stack([cross3(r1, r2), cross3(r2, r0), cross3(r0, r1)], axis=-1)
    det = jnp.sum(r0 * adj[..., :, 0], axis=-1)
    return adj / det[..., None, None]


def _check_krt(K, R, t, *args, **kwargs):
    _checks.intrinsics("K", K)
    _checks.rotation("R", R)
    _checks.matrix("t", t, (3,))


@entry_point(_check_krt)
def projection_matrix(
    K: Float[Array, "*batch 3 3"], R: Float[Array, "*batch 3 3"], t: Float[Array, "*batch 3"]
) -> Float[Array, "*batch 3 4"]:
    """``P = K [R | t]`` (world→camera pose)."""
    return K @ jnp.concatenate([R, t[..., :, None]], axis=-1)


def camera_center(R: Float[Array, "*batch 3 3"], t: Float[Array, "*batch 3"]):
    """Camera centre ``C = −Rᵀ t`` (..., 3), world frame."""
    return -jnp.sum(R * t[..., :, None], axis=-2)


def project_points(
    P: Float[Array, "*batch 3 4"], X: Float[Array, "*batch n 3"]
) -> tuple[Float[Array, "*batch n 2"], Float[Array, "*batch n"]]:
    """Pixels ``(..., n, 2)`` and depths ``(..., n)`` (positive in front) of world points."""
    h = jnp.einsum("...ij,...nj->...ni", P[..., :3], X) + P[..., None, :, 3]
    sign = jnp.sign(det3(P[..., :3]))[..., None]
    w = h[..., 2]
    w_safe = jnp.where(w == 0, 1.0, w)
    return h[..., :2] / w_safe[..., None], w * sign


def _check_project(ellipsoid, P, *args, **kwargs):
    _checks.ellipsoid("ellipsoid", ellipsoid)
    Pm = _checks.matrix("P", P, (3, 4)).astype(np.float64)
    # g = P[:, :3] c + P[:, 3] cancels two terms as large as the coordinates: far from the
    # origin (geo-referenced scenes) float32 loses the ellipse itself (at 1e8 m: 351 px off,
    # reported valid). Refuse what the computing dtype cannot hold to 1 % of the smallest axis.
    dtype = jnp.result_type(ellipsoid.center, ellipsoid.axes, ellipsoid.rotation, P)
    eps = float(jnp.finfo(dtype).eps)
    c = np.asarray(ellipsoid.center, np.float64)
    M = Pm[..., :3]
    big = np.maximum(np.abs(np.einsum("...ij,...j->...i", M, c)), np.abs(Pm[..., 3])).max(-1)
    scale = np.abs(M).max(axis=(-1, -2)) * np.asarray(ellipsoid.axes, np.float64).min(-1)
    bad = eps * big > 0.01 * scale
    if np.any(bad):
        raise ValueError(
            f"{np.dtype(dtype).name} cannot project this ellipsoid: its coordinates "
            f"(|P c| up to {float(np.max(big)):.3g}) are too large for its axes (as small as "
            f"{float(np.min(np.asarray(ellipsoid.axes))):.3g}); re-centre the scene or use "
            "float64 (jax_enable_x64)"
        )


@entry_point(_check_project)
def project_ellipsoid(
    ellipsoid: Ellipsoid, P: Float[Array, "*batch 3 4"]
) -> tuple[Ellipse, Bool[Array, "*batch"]]:
    """The image ellipse of ``ellipsoid`` under the camera ``P``: ``C* = P Q* Pᵀ``.

    With ``Q* = H diag(a², b², c², −1) Hᵀ`` and ``H = [[R, c], [0, 1]]``, the dual conic is
    ``C* = S Sᵀ − g gᵀ`` for ``S = P[:, :3] R diag(axes)`` and ``g = P [c; 1]``; it is
    evaluated around the image of the centre for accuracy (see ``ellipse_from_factors``).

    **Returns:** the canonical `Ellipse` (batch = broadcast of the batches) and `valid`, False
    where the ellipsoid is not entirely in front of the camera (the principal plane meets it, or
    it lies behind), where the image is not an ellipse.
    """
    M = P[..., :3]
    S = M @ shape_factor(ellipsoid)
    g = jnp.sum(M * ellipsoid.center[..., None, :], axis=-1) + P[..., 3]
    ell, ok = ellipse_from_factors(S, g)
    in_front = g[..., 2] * jnp.sign(det3(M)) > 0
    return ell, ok & in_front


def project_ellipsoid_gaussian(ellipsoid: Ellipsoid, P: Float[Array, "*batch 3 4"]):
    """``project_ellipsoid`` as centre ``(..., 2)``, shape matrix ``Σ (..., 2, 2)`` (pixels²)
    and validity: smooth everywhere, circles included, for use inside least squares."""
    M = P[..., :3]
    S = M @ shape_factor(ellipsoid)
    g = jnp.sum(M * ellipsoid.center[..., None, :], axis=-1) + P[..., 3]
    center, sigma, ok = gaussian_from_factors(S, g)
    in_front = g[..., 2] * jnp.sign(det3(M)) > 0
    return center, sigma, ok & in_front
