"""P1E: the camera position from one ellipse–ellipsoid pair when the orientation is known.

After Gaudillière, Simon & Berger (2019). With the camera orientation ``R`` known, the
back-projection cone of the ellipse, with vertex the unknown camera centre ``C``, must coincide
with the cone tangent to the ellipsoid from ``C``.

- Back-projection cone: the ellipse mapped to the normalised image plane (``K⁻¹``, exactly) has
  primal conic ``E``; points ``X`` seen on it satisfy ``(X − C)ᵀ M (X − C) = 0`` with
  ``M = Rᵀ E R``.
- Tangent cone: for the ellipsoid ``(X − c)ᵀ A (X − c) = 1`` and ``d = C − c``, the rays from
  ``C`` that touch it satisfy ``vᵀ [A d dᵀ A − (dᵀ A d − 1) A] v = 0``.

Equating the two up to a scale σ, ``σ A⁻¹ M = d (A d)ᵀ − μ I`` with ``μ = dᵀ A d − 1``: the
matrix ``A⁻¹ M`` (a generalised eigenproblem ``M u = λ A u``) has a double eigenvalue ``λ_d``
and a simple one ``λ_s``, ``d`` is the eigenvector of ``λ_s``, and taking traces gives
``σ = 1 / λ_s`` and ``dᵀ A d = 1 − λ_d / λ_s``, which fixes ``|d|``; its sign puts the
ellipsoid in front of the camera. With noise the two "double" eigenvalues differ and ``λ_d``
is their mean; the simple one is told apart by its sign (opposite to the other two, by
Sylvester's law of inertia), which keeps P1E defined for any ellipse.

The eigenproblem is symmetrised with ``A^{-1/2} = R_e diag(axes) R_eᵀ`` and solved with
``jnp.linalg.eigh`` (a 3×3 per correspondence; P1E is not an inner loop).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxell.geometry import Ellipse, Ellipsoid, _checks, ellipse_to_conic, transform_ellipse
from jaxell.geometry._checks import entry_point

__all__ = ["position_from_ellipse", "p1e_direction"]


def _inv_K(K):
    """Closed-form inverse of upper-triangular intrinsics (general 3×3 handled too)."""
    return jnp.linalg.inv(K)


def _cone_world(ellipse: Ellipse, K, R):
    """``M = Rᵀ E R`` (..., 3, 3): the back-projection cone of ``ellipse`` in world axes."""
    en, ok = transform_ellipse.kernel(ellipse, _inv_K(K))
    E = ellipse_to_conic.kernel(en)
    return jnp.swapaxes(R, -1, -2) @ E @ R, ok


def p1e_direction(ellipse: Ellipse, ellipsoid: Ellipsoid, K, R):
    """``d = C − c`` (..., 3) from the ellipsoid centre to the camera centre, and validity.

    See the module docstring; ``valid`` is False when the cones cannot coincide (the camera
    would be inside the ellipsoid, or the ellipse maps to no ellipse).
    """
    M, ok_e = _cone_world(ellipse, K, R)
    L = ellipsoid.rotation * ellipsoid.axes[..., None, :]  # A^{-1/2} = L R_eᵀ
    Ah = L @ jnp.swapaxes(ellipsoid.rotation, -1, -2)
    S = Ah @ M @ Ah
    S = 0.5 * (S + jnp.swapaxes(S, -1, -2))
    w, V = jnp.linalg.eigh(S)  # ascending
    # S is congruent to the cone E, so (Sylvester) it has one eigenvalue of one sign and two of
    # the other; the simple eigenvalue is the lone sign: (−, +, +) → w₀, (−, −, +) → w₂. This
    # holds for any real ellipse, noisy or not, so r2 = 1 + |λ_d / λ_s| > 1 below. (Choosing
    # "the eigenvalue farthest from the others" instead fails on noisy ellipses.)
    low = w[..., 1] > 0
    lam_s = jnp.where(low, w[..., 0], w[..., 2])
    lam_d = jnp.where(low, 0.5 * (w[..., 1] + w[..., 2]), 0.5 * (w[..., 0] + w[..., 1]))
    wvec = jnp.where(low[..., None], V[..., :, 0], V[..., :, 2])
    u = jnp.sum(Ah * wvec[..., None, :], axis=-1)  # u = A^{-1/2} w, so uᵀ A u = |w|² = 1
    lam_s_safe = jnp.where(lam_s != 0, lam_s, 1.0)
    r2 = 1.0 - lam_d / lam_s_safe  # = dᵀ A d
    ok = ok_e & (lam_s != 0) & (r2 > 1.0)
    d = u * jnp.sqrt(jnp.where(ok, r2, 1.0))[..., None]
    # In front: the ellipsoid centre, at −d from the camera, has positive depth.
    depth = -jnp.sum(R[..., 2, :] * d, axis=-1)
    d = jnp.where((depth < 0)[..., None], -d, d)
    return jnp.where(ok[..., None], d, 0.0), ok


def _check_p1e(ellipse, ellipsoid, K, R, *args, **kwargs):
    _checks.ellipse("ellipse", ellipse)
    _checks.ellipsoid("ellipsoid", ellipsoid)
    _checks.intrinsics("K", K)
    _checks.rotation("R", R)


@entry_point(_check_p1e)
def position_from_ellipse(
    ellipse: Ellipse,
    ellipsoid: Ellipsoid,
    K: Float[Array, "*batch 3 3"],
    R: Float[Array, "*batch 3 3"],
) -> tuple[Float[Array, "*batch 3"], Bool[Array, "*batch"]]:
    """Camera centre ``C (..., 3)`` (world, metres) from one ellipse–ellipsoid pair and a
    known world→camera rotation ``R``, and ``valid (...)``.

    The translation of the pose is ``t = −R C``. Batches broadcast (same rank).
    """
    d, ok = p1e_direction(ellipse, ellipsoid, K, R)
    return jnp.where(ok[..., None], ellipsoid.center + d, 0.0), ok
