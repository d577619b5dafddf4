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

The eigenproblem is symmetrised with ``A^{-1/2} = R_e diag(axes) R_eᵀ`` and solved in closed
form (``_lone_eigenpair``: the trigonometric roots of the characteristic cubic, and the
eigenvector as a cross product of two rows of ``S − λ_s I``). Only the simple eigenpair is
needed, and it is always well conditioned: the other two eigenvalues have the other sign, so
the gap is at least ``|λ_d|``. No LAPACK call (``jnp.linalg.eigh`` was used before): several
in one program (P2E runs P1E twice per iteration) deadlocked the XLA:CPU thread pool
(``jaxell.hlo``), and the closed form is also faster; the tests hold it to ``numpy.linalg.eigh``
with nearly double eigenvalues and to noise-free P1E at 1e-8 m.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    det3,
    ellipse_to_conic,
    inv3,
    transform_ellipse,
)
from jaxell.geometry import validation as _checks
from jaxell.geometry.ellipsoid import cross3
from jaxell.geometry.validation import entry_point

__all__ = ["position_from_ellipse", "p1e_direction"]


def _cone_world(ellipse: Ellipse, K, R):
    """``M = Rᵀ E R`` (..., 3, 3): the back-projection cone of ``ellipse`` in world axes."""
    en, ok = transform_ellipse.kernel(ellipse, inv3(K))
    E = ellipse_to_conic.kernel(en)
    return jnp.swapaxes(R, -1, -2) @ E @ R, ok


def _lone_eigenpair(S):
    """The eigenpair of symmetric ``S (..., 3, 3)`` whose eigenvalue has the lone sign.

    **Returns:** ``lam_s (...)``, its unit eigenvector ``w (..., 3)`` (sign arbitrary) and
    ``lam_d (...)``, the mean of the other two eigenvalues.

    ``S`` is scaled to unit max-norm first (the ratio ``λ_d / λ_s`` and the eigenvector are
    scale-free). Eigenvalues: ``m + 2p cos(φ + 2πk/3)`` with ``m = tr S / 3``,
    ``p² = tr (S − mI)² / 6`` and ``cos 3φ = det(S − mI) / 2p³``. The lone one is the smallest
    when the middle one is positive (inertia −, +, +), else the largest; either sits where
    ``cos`` is flat in ``φ`` when the other two nearly meet, so it keeps full precision there,
    where ``arccos`` loses half of it.
    """
    scale = jnp.max(jnp.abs(S), axis=(-2, -1))
    S = S / jnp.where(scale > 0, scale, 1.0)[..., None, None]
    m = (S[..., 0, 0] + S[..., 1, 1] + S[..., 2, 2]) / 3.0
    eye = jnp.broadcast_to(jnp.eye(3, dtype=S.dtype), S.shape)
    B = S - m[..., None, None] * eye
    p2 = jnp.sum(B * B, axis=(-2, -1)) / 6.0
    p = jnp.sqrt(p2)
    p_safe = jnp.where(p > 0, p, 1.0)
    r = jnp.clip(det3(B) / (2.0 * p_safe**3), -1.0, 1.0)
    phi = jnp.arccos(r) / 3.0
    lam_max = m + 2.0 * p * jnp.cos(phi)
    lam_min = m + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    lam_mid = 3.0 * m - lam_max - lam_min
    low = lam_mid > 0
    lam_s = jnp.where(low, lam_min, lam_max)
    lam_d = 0.5 * (3.0 * m - lam_s)
    # The eigenvector spans the null space of T = S − λ_s I (rank 2, gap ≥ |λ_d|): the largest
    # of the three cross products of its rows.
    T = S - lam_s[..., None, None] * eye
    c = jnp.stack(
        [
            cross3(T[..., 0, :], T[..., 1, :]),
            cross3(T[..., 0, :], T[..., 2, :]),
            cross3(T[..., 1, :], T[..., 2, :]),
        ],
        axis=-2,
    )  # (..., 3, 3): one candidate per row
    n2 = jnp.sum(c * c, axis=-1)
    best = jnp.argmax(n2, axis=-1)
    w = jnp.take_along_axis(c, best[..., None, None], axis=-2)[..., 0, :]
    nw = jnp.sqrt(jnp.max(n2, axis=-1))
    w = w / jnp.where(nw > 0, nw, 1.0)[..., None]
    return lam_s * scale, w, lam_d * scale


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
    # S is congruent to the cone E, so (Sylvester) it has one eigenvalue of one sign and two of
    # the other; the simple eigenvalue is the lone sign. This holds for any real ellipse, noisy
    # or not, so r2 = 1 + |λ_d / λ_s| > 1 below. (Choosing "the eigenvalue farthest from the
    # others" instead fails on noisy ellipses.)
    lam_s, wvec, lam_d = _lone_eigenpair(S)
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
