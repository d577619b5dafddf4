"""Ellipses in the image plane: the ``Ellipse`` pytree and its conversions.

Conventions (DESIGN.md): pixels with x right and y down; ``axes`` are semi-axes and
``axes[..., 0]`` lies along ``angle``, measured from +x towards +y. Canonical form (what every
conversion returns): ``axes[..., 0] >= axes[..., 1]`` and ``angle`` in [-π/2, π/2). Primal conics
satisfy ``xᵀ C x = 0`` and are normalised so that ``C = (C*)⁻¹`` with ``C*[2, 2] = -1``, which
makes ``xᵀ C x`` equal to the ellipse's quadratic form minus one.

Every function accepts leading batch dimensions and works in the dtype it is given.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxell.geometry import validation as _checks
from jaxell.geometry.validation import entry_point

__all__ = [
    "Ellipse",
    "canonical",
    "ellipse_to_conic",
    "conic_to_ellipse",
    "ellipse_to_dual",
    "dual_to_ellipse",
    "ellipse_from_box",
    "ellipse_bbox",
    "transform_ellipse",
    "ellipse_points",
    "ellipse_area",
    "embedding",
    "EMBEDDING_FORMS",
    "radial_distance",
    "sampling_grid",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Ellipse:
    """An ellipse, or a batch of them.

    **Fields:**
    - `center (..., 2)`: pixels.
    - `axes (..., 2)`: semi-axes, pixels; `axes[..., 0]` lies along `angle`.
    - `angle (...)`: radians from +x towards +y (towards the bottom of the image).
    """

    center: Float[Array, "*batch 2"]
    axes: Float[Array, "*batch 2"]
    angle: Float[Array, "*batch"]

    @property
    def shape(self) -> tuple[int, ...]:
        """Batch shape."""
        return tuple(jnp.shape(self.angle))

    @property
    def dtype(self):
        return jnp.result_type(self.center)

    def __getitem__(self, index) -> Ellipse:
        """Index the batch dimensions: ``e[3]``, ``e[:, 1]``, ``e[..., 0]``, ``e[mask]``."""
        idx = index if isinstance(index, tuple) else (index,)
        vec = idx + (slice(None),)
        return Ellipse(self.center[vec], self.axes[vec], self.angle[idx])

    @staticmethod
    def stack(ellipses, axis: int = 0) -> Ellipse:
        return jax.tree.map(lambda *xs: jnp.stack(xs, axis=axis), *ellipses)

    @staticmethod
    def create(center, axes, angle, dtype=None) -> Ellipse:
        """Build from array-likes, with a common dtype (default: JAX's default float)."""
        center = jnp.asarray(center, dtype=dtype)
        dtype = center.dtype if dtype is None else dtype
        return Ellipse(center, jnp.asarray(axes, dtype=dtype), jnp.asarray(angle, dtype=dtype))


# ----------------------------------------------------------------------------- helpers


def _wrap_half_pi(angle):
    """Wrap to the canonical interval [-π/2, π/2)."""
    return angle - jnp.pi * jnp.floor((angle + jnp.pi / 2) / jnp.pi)


def canonical(e: Ellipse) -> Ellipse:
    """The same ellipse with ``axes[0] >= axes[1]`` and angle in [-π/2, π/2)."""
    a, b = e.axes[..., 0], e.axes[..., 1]
    swap = b > a
    major = jnp.where(swap, b, a)
    minor = jnp.where(swap, a, b)
    angle = _wrap_half_pi(e.angle + jnp.where(swap, jnp.pi / 2, 0.0))
    return Ellipse(e.center, jnp.stack([major, minor], axis=-1), angle)


def _rotation2(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def shape_factor(e: Ellipse) -> Float[Array, "*batch 2 2"]:
    """``L = R(angle) diag(axes)``: boundary points are ``center + L (cos t, sin t)``."""
    return _rotation2(e.angle) * e.axes[..., None, :]


def shape_matrix(e: Ellipse) -> Float[Array, "*batch 2 2"]:
    """``Σ = R diag(a², b²) Rᵀ`` (pixels²): the ellipse is ``(x-c)ᵀ Σ⁻¹ (x-c) = 1``."""
    L = shape_factor(e)
    return L @ jnp.swapaxes(L, -1, -2)


def _safe_sqrt(x):
    """sqrt with a finite gradient at 0 (the gradient there is taken as 0)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def ellipse_from_sigma(center, sigma) -> tuple[Ellipse, Bool[Array, "*batch"]]:
    """Canonical ellipse from its centre ``(..., 2)`` and shape matrix ``Σ (..., 2, 2)``.

    Closed-form 2×2 eigen-decomposition. For (near-)circles the angle is undefined; it is
    returned as 0 with a zero gradient rather than NaN. ``valid`` is False unless Σ is
    positive definite; invalid slots hold a unit circle.
    """
    p, q, r = sigma[..., 0, 0], 0.5 * (sigma[..., 0, 1] + sigma[..., 1, 0]), sigma[..., 1, 1]
    mean = 0.5 * (p + r)
    half = 0.5 * (p - r)
    d2 = half * half + q * q
    # Below this anisotropy the angle carries no information at the working precision.
    tiny = (8 * jnp.finfo(sigma.dtype).eps * mean) ** 2
    round_ = d2 <= tiny
    d = _safe_sqrt(d2)
    lam_max = mean + d
    det = p * r - q * q
    valid = (det > 0) & (mean > 0) & jnp.isfinite(det)
    lam_max_safe = jnp.where(valid, lam_max, 1.0)
    # det / λmax avoids the cancellation of mean - d for very eccentric ellipses.
    lam_min = jnp.where(valid, det, 1.0) / lam_max_safe
    angle = 0.5 * jnp.arctan2(jnp.where(round_, 0.0, q), jnp.where(round_, 1.0, half))
    angle = _wrap_half_pi(angle)
    axes = jnp.sqrt(jnp.stack([lam_max_safe, lam_min], axis=-1))
    center = jnp.where(valid[..., None], center, 0.0)
    angle = jnp.where(valid, angle, 0.0)
    return Ellipse(center, axes, angle), valid


def gaussian_from_factors(S, g):
    """Centre ``(..., 2)``, shape matrix ``Σ (..., 2, 2)`` and validity of the dual conic
    ``C* = S Sᵀ − g gᵀ`` with ``S (..., 3, k)``, ``g (..., 3)``.

    Both the projection of an ellipsoid (``S = P[:, :3] R diag(axes)``, ``g = P [c; 1]``)
    and the image of an ellipse under a homography have this form. The dual is formed in
    image coordinates centred on the image of the centre ``g``, so that no large pixel
    offset cancels against a small ellipse, which keeps float32 accurate. Smooth in ``S, g``
    (no eigen-decomposition): what a least-squares residual should differentiate.

    ``valid`` is False unless the result is a real ellipse (the line mapped to infinity,
    i.e. the camera's principal plane, misses the quadric).
    """
    gz = g[..., 2]
    gz_ok = jnp.abs(gz) > 0
    gz_safe = jnp.where(gz_ok, gz, 1.0)
    m = g[..., :2] / gz_safe[..., None]
    n2 = S[..., 2, :]
    n0 = S[..., 0, :] - m[..., 0:1] * n2
    n1 = S[..., 1, :] - m[..., 1:2] * n2
    dot = lambda u, v: jnp.sum(u * v, axis=-1)
    s = gz * gz - dot(n2, n2)
    s_ok = s > 0
    s_safe = jnp.where(s_ok, s, 1.0)
    offset = -jnp.stack([dot(n0, n2), dot(n1, n2)], axis=-1) / s_safe[..., None]
    top = jnp.stack(
        [
            jnp.stack([dot(n0, n0), dot(n0, n1)], axis=-1),
            jnp.stack([dot(n0, n1), dot(n1, n1)], axis=-1),
        ],
        axis=-2,
    )
    sigma = top / s_safe[..., None, None] + offset[..., :, None] * offset[..., None, :]
    det = sigma[..., 0, 0] * sigma[..., 1, 1] - sigma[..., 0, 1] * sigma[..., 1, 0]
    valid = gz_ok & s_ok & (det > 0) & (sigma[..., 0, 0] > 0)
    return m + offset, sigma, valid


def ellipse_from_factors(S, g) -> tuple[Ellipse, Bool[Array, "*batch"]]:
    """Canonical ellipse of the dual conic ``C* = S Sᵀ − g gᵀ`` (see ``gaussian_from_factors``)."""
    center, sigma, ok_g = gaussian_from_factors(S, g)
    ell, ok = ellipse_from_sigma(center, sigma)
    valid = ok & ok_g
    return Ellipse(jnp.where(valid[..., None], ell.center, 0.0), ell.axes, ell.angle), valid


def _homogeneous_factor(e: Ellipse):
    """``(S (..., 3, 2), g (..., 3))`` with ``C* = S Sᵀ − g gᵀ`` the ellipse's dual."""
    L = shape_factor(e)
    zeros = jnp.zeros(L.shape[:-2] + (1, 2), L.dtype)
    S = jnp.concatenate([L, zeros], axis=-2)
    one = jnp.ones(e.center.shape[:-1] + (1,), e.center.dtype)
    return S, jnp.concatenate([e.center, one], axis=-1)


# ----------------------------------------------------------------------------- conics


def _check_ellipse(e, *args, **kwargs):
    _checks.ellipse("ellipse", e)


@entry_point(_check_ellipse)
def ellipse_to_conic(ellipse: Ellipse) -> Float[Array, "*batch 3 3"]:
    """Primal conic ``C (..., 3, 3)``: ``[x, y, 1] C [x, y, 1]ᵀ = quadratic form − 1``."""
    a, b = ellipse.axes[..., 0], ellipse.axes[..., 1]
    # M = Σ⁻¹ = L⁻ᵀ L⁻¹ with L⁻¹ = diag(1/a, 1/b) Rᵀ.
    Linv = jnp.swapaxes(_rotation2(ellipse.angle), -1, -2) / jnp.stack([a, b], -1)[..., :, None]
    M = jnp.swapaxes(Linv, -1, -2) @ Linv
    c = ellipse.center
    Mc = jnp.sum(M * c[..., None, :], axis=-1)
    f = jnp.sum(c * Mc, axis=-1) - 1.0
    top = jnp.concatenate([M, -Mc[..., :, None]], axis=-1)
    bottom = jnp.concatenate([-Mc, f[..., None]], axis=-1)[..., None, :]
    return jnp.concatenate([top, bottom], axis=-2)


@entry_point(_check_ellipse)
def ellipse_to_dual(ellipse: Ellipse) -> Float[Array, "*batch 3 3"]:
    """Dual conic ``C* (..., 3, 3)`` normalised so that ``C*[2, 2] = -1``."""
    S, g = _homogeneous_factor(ellipse)
    return S @ jnp.swapaxes(S, -1, -2) - g[..., :, None] * g[..., None, :]


def _check_conic(C, *args, **kwargs):
    _checks.matrix("C", C, (3, 3))


@entry_point(_check_conic)
def conic_to_ellipse(C: Float[Array, "*batch 3 3"]) -> tuple[Ellipse, Bool[Array, "*batch"]]:
    """Canonical ellipse of a primal conic (any scale). ``valid`` is False for non-ellipses.

    A conic matrix in pixel coordinates is ill-conditioned: an ellipse of semi-axis ``b`` at
    distance ``|c|`` from the origin is held to a relative precision of about
    ``eps · (|c| / b)²`` (≈ 1e-2 for 2 px at 600 px in float32). jaxell's own projections and
    homographies never form it in global coordinates (see ``ellipse_from_factors``).
    """
    C = 0.5 * (C + jnp.swapaxes(C, -1, -2))
    A = C[..., :2, :2]
    b = C[..., :2, 2]
    f = C[..., 2, 2]
    det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    det_ok = det > 0
    det_safe = jnp.where(det_ok, det, 1.0)
    adj = jnp.stack(
        [
            jnp.stack([A[..., 1, 1], -A[..., 0, 1]], -1),
            jnp.stack([-A[..., 1, 0], A[..., 0, 0]], -1),
        ],
        -2,
    )
    center = -jnp.sum(adj * b[..., None, :], axis=-1) / det_safe[..., None]
    # The conic's value at its centre, as the full quadratic form: stationary at the centre, so
    # the rounding error of the centre enters only to second order (f + b·c does not).
    Ac = jnp.sum(A * center[..., None, :], axis=-1)
    k = f + jnp.sum(center * (2.0 * b + Ac), axis=-1)
    # Σ = M⁻¹ with M = -A / k, i.e. Σ = -k A⁻¹.
    sigma = (-k / det_safe)[..., None, None] * adj
    ell, ok = ellipse_from_sigma(center, sigma)
    return ell, ok & det_ok


def _check_dual(C_dual, *args, **kwargs):
    _checks.matrix("C_dual", C_dual, (3, 3))


@entry_point(_check_dual)
def dual_to_ellipse(C_dual: Float[Array, "*batch 3 3"]) -> tuple[Ellipse, Bool[Array, "*batch"]]:
    """Canonical ellipse of a dual conic (any scale). ``valid`` is False for non-ellipses.

    The conditioning caveat of ``conic_to_ellipse`` applies to duals in pixel coordinates too.
    """
    C = 0.5 * (C_dual + jnp.swapaxes(C_dual, -1, -2))
    s = -C[..., 2, 2]
    s_ok = jnp.abs(s) > 0
    s_safe = jnp.where(s_ok, s, 1.0)
    Cn = C / s_safe[..., None, None]
    center = -Cn[..., :2, 2]
    sigma = Cn[..., :2, :2] + center[..., :, None] * center[..., None, :]
    ell, ok = ellipse_from_sigma(center, sigma)
    return ell, ok & s_ok


# ----------------------------------------------------------------------------- boxes


def _check_boxes(boxes_xyxy, *args, **kwargs):
    _checks.boxes_xyxy("boxes_xyxy", boxes_xyxy)


@entry_point(_check_boxes)
def ellipse_from_box(boxes_xyxy: Float[Array, "*batch 4"]) -> Ellipse:
    """The axis-aligned ellipse inscribed in each box ``(x0, y0, x1, y1)``, canonical."""
    x0, y0, x1, y1 = (boxes_xyxy[..., i] for i in range(4))
    center = jnp.stack([0.5 * (x0 + x1), 0.5 * (y0 + y1)], axis=-1)
    axes = jnp.stack([0.5 * (x1 - x0), 0.5 * (y1 - y0)], axis=-1)
    return canonical(Ellipse(center, axes, jnp.zeros_like(x0)))


@entry_point(_check_ellipse)
def ellipse_bbox(ellipse: Ellipse) -> Float[Array, "*batch 4"]:
    """Tight axis-aligned box ``(x0, y0, x1, y1)`` of each (rotated) ellipse."""
    a, b = ellipse.axes[..., 0], ellipse.axes[..., 1]
    c, s = jnp.cos(ellipse.angle), jnp.sin(ellipse.angle)
    hx = jnp.sqrt((a * c) ** 2 + (b * s) ** 2)
    hy = jnp.sqrt((a * s) ** 2 + (b * c) ** 2)
    cx, cy = ellipse.center[..., 0], ellipse.center[..., 1]
    return jnp.stack([cx - hx, cy - hy, cx + hx, cy + hy], axis=-1)


# ----------------------------------------------------------------------------- homographies


def _check_transform(ellipse, H, *args, **kwargs):
    _checks.ellipse("ellipse", ellipse)
    _checks.matrix("H", H, (3, 3))


@entry_point(_check_transform)
def transform_ellipse(
    ellipse: Ellipse, H: Float[Array, "*batch 3 3"]
) -> tuple[Ellipse, Bool[Array, "*batch"]]:
    """Exact image of ``ellipse`` under the homography ``H`` (``x' ~ H x``).

    A conic maps to a conic: ``C*' = H C* Hᵀ``. ``valid`` is False where the image is not
    an ellipse (the line that ``H`` sends to infinity meets the ellipse).
    """
    S, g = _homogeneous_factor(ellipse)
    return ellipse_from_factors(H @ S, jnp.sum(H * g[..., None, :], axis=-1))


# ----------------------------------------------------------------------------- sampling


def ellipse_points(ellipse: Ellipse, n: int) -> Float[Array, "*batch n 2"]:
    """``n`` boundary points per ellipse, at parameters ``2πk/n`` (counter-clockwise in x, y)."""
    t = jnp.linspace(0.0, 2 * jnp.pi, n, endpoint=False, dtype=jnp.asarray(ellipse.center).dtype)
    u = jnp.stack([jnp.cos(t), jnp.sin(t)], axis=-1)  # (n, 2)
    L = shape_factor(ellipse)
    return ellipse.center[..., None, :] + jnp.einsum("...ij,nj->...ni", L, u)


def ellipse_area(ellipse: Ellipse) -> Float[Array, "*batch"]:
    return jnp.pi * ellipse.axes[..., 0] * ellipse.axes[..., 1]


# ----------------------------------------------------------------------------- embeddings

#: Central matrices of the implicit functions Φ(x) = (x−c)ᵀ R M Rᵀ (x−c) (paper, Eq. 5–6).
EMBEDDING_FORMS = ("ab", "ab2", "inv_ab", "inv_ab2")


def _central(axes, form: str):
    if form == "ab":
        return axes
    if form == "ab2":
        return axes * axes
    # Clamp only to keep the value finite for degenerate predictions (a, b → 0).
    safe = jnp.maximum(axes, jnp.finfo(axes.dtype).tiny ** 0.25)
    if form == "inv_ab":
        return 1.0 / safe
    if form == "inv_ab2":
        return 1.0 / (safe * safe)
    raise ValueError(f"form must be one of {EMBEDDING_FORMS}, got {form!r}")


def embedding(
    ellipse: Ellipse, points: Float[Array, "*batch n 2"], form: str = "ab"
) -> Float[Array, "*batch n"]:
    """Implicit function Φ of ``ellipse`` at ``points``.

    Φ(x) = (x−c)ᵀ R(θ) M R(θ)ᵀ (x−c), with M = diag(α, β) for ``form="ab"`` (the paper's
    choice), diag(α², β²) for ``"ab2"``, diag(1/α, 1/β) for ``"inv_ab"`` and diag(1/α², 1/β²)
    for ``"inv_ab2"`` (the ellipse's own quadratic form: Φ = 1 on its boundary).

    **Arguments:**
    - `ellipse`: batch shape `B`.
    - `points (..., n, 2)`: batch dimensions broadcast against `B`.

    **Returns:** `Φ (broadcast(B, ...), n)`.
    """
    if form not in EMBEDDING_FORMS:
        raise ValueError(f"form must be one of {EMBEDDING_FORMS}, got {form!r}")
    m = _central(ellipse.axes, form)
    d = points - ellipse.center[..., None, :]
    c = jnp.cos(ellipse.angle)[..., None]
    s = jnp.sin(ellipse.angle)[..., None]
    u = d[..., 0] * c + d[..., 1] * s  # along axes[0]
    v = -d[..., 0] * s + d[..., 1] * c
    return m[..., 0:1] * u * u + m[..., 1:2] * v * v


def radial_distance(
    ellipse: Ellipse, points: Float[Array, "*batch n 2"]
) -> Float[Array, "*batch n"]:
    """A cheap signed-distance approximation: (√q − 1) · min(α, β), q the quadratic form.

    q(x) = (x−c)ᵀ R diag(1/α², 1/β²) Rᵀ (x−c) is 1 on the boundary, so the value is 0 on the
    boundary, negative inside, positive outside. It is the exact signed distance for a circle,
    at the centre and along the minor axis, and 1-Lipschitz in ``x``; along the major axis it
    underestimates the distance by the factor β/α. Unlike the quadratic forms of ``embedding``
    it grows linearly, not quadratically, away from the ellipse. Same shapes as ``embedding``.
    """
    d = points - ellipse.center[..., None, :]
    c = jnp.cos(ellipse.angle)[..., None]
    s = jnp.sin(ellipse.angle)[..., None]
    u = d[..., 0] * c + d[..., 1] * s
    v = -d[..., 0] * s + d[..., 1] * c
    safe = jnp.maximum(ellipse.axes, jnp.finfo(ellipse.axes.dtype).tiny ** 0.25)
    q = (u / safe[..., 0:1]) ** 2 + (v / safe[..., 1:2]) ** 2
    # √q has an infinite slope at the centre: a safe substitute keeps the gradient finite.
    pos = q > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, q, 1.0)), 0.0)
    return (r - 1.0) * jnp.min(safe, axis=-1, keepdims=True)


def sampling_grid(n: int = 25, margin: float = 0.2, dtype=None) -> Float[Array, "n*n 2"]:
    """Square grid of ``n × n`` points covering the unit crop ``[0, 1]²`` with a ``margin``.

    Points lie on ``linspace(-margin, 1 + margin, n)`` along x and y (the reference code's
    ``linspace(-2, 12, 25) / 10``). Row-major: x varies fastest.
    """
    if not (isinstance(n, int | np.integer) and n >= 2):
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be finite and >= 0, got {margin!r}")
    g = np.linspace(-margin, 1.0 + margin, n)
    yy, xx = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel()], axis=-1)
    return jnp.asarray(pts, dtype=dtype)
