"""Training losses of the ellipse regressor, in crop-normalised coordinates ([0, 1]², y down).

- ``sampling_loss``: the paper's loss (Eq. 3). Each ellipse is represented by an implicit
  function Φ(x) = (x−c)ᵀ R(θ) M R(θ)ᵀ (x−c) (``jaxell.geometry.embedding``) and two ellipses
  are compared by Σᵢ (Φ_pred(xᵢ) − Φ_gt(xᵢ))² over a 25×25 grid covering the crop with a 20 %
  margin. Φ depends on θ only through R(θ) M R(θ)ᵀ, so the loss has no angular discontinuity
  and is indifferent to the angle of a circle. Besides the four quadratic forms of the paper
  (``EMBEDDING_FORMS``), ``form="distance"`` samples ``radial_distance``, a signed-distance
  approximation (the classical level-set embedding the paper mentions but did not train).
- ``gaussian_loss``: not in the paper: the Bhattacharyya distance between the ellipses read as
  Gaussians (centre, Σ = R diag(a², b²) Rᵀ). Invariant to the crop's scale, so a 1 % error of
  a semi-axis costs the same for every ellipse size, as it does in the IoU and in the depth
  that P1E derives from the ellipse's size.
- ``multibin_loss``: the conference version's loss, kept as a baseline. The orientation is
  classified into bins over [−π/2, π/2) (cross-entropy) and a residual inside the true bin is
  regressed; centre and semi-axes are regressed with an L1 loss.

Both return one value per pair and are pure, jit-able, loop-free JAX.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxell.geometry import (
    EMBEDDING_FORMS,
    Ellipse,
    canonical,
    embedding,
    radial_distance,
    sampling_grid,
    shape_matrix,
)
from jaxell.geometry.overlap import bhattacharyya_gaussian

__all__ = [
    "sampling_loss",
    "gaussian_loss",
    "ellipse_loss",
    "LOSS_FORMS",
    "multibin_loss",
    "multibin_targets",
    "log_area_loss",
    "GRID_N",
    "GRID_MARGIN",
    "SAMPLING_FORMS",
]

#: The ``form`` values of ``sampling_loss``: the quadratic embeddings, then the distance one.
SAMPLING_FORMS = EMBEDDING_FORMS + ("distance",)

#: Every ``form`` of ``ellipse_loss``: the sampling forms, then the Gaussian one.
LOSS_FORMS = SAMPLING_FORMS + ("bhattacharyya",)

#: The reference's grid: linspace(-2, 12, 25) on a crop scaled to 10, i.e. 25 points over
#: [-0.2, 1.2] in crop-normalised coordinates.
GRID_N = 25
GRID_MARGIN = 0.2


def sampling_loss(
    pred: Ellipse, gt: Ellipse, form: str = "ab", n: int = GRID_N, margin: float = GRID_MARGIN
) -> Float[Array, "*batch"]:
    """d² = Σ over the ``n × n`` grid of (Φ_pred − Φ_gt)², one value per pair.

    **Arguments:**
    - `pred`, `gt`: ellipses of the same batch shape, crop-normalised (the crop is [0, 1]²).
    - `form`: the central matrix of Φ, one of ``EMBEDDING_FORMS`` (``"ab"`` is the paper's),
      or ``"distance"`` (Φ = ``radial_distance``).
    - `n`, `margin`: the grid, ``linspace(-margin, 1 + margin, n)`` on both axes.

    **Returns:** `d² (*batch)` in the dtype of `pred`.
    """
    if form not in SAMPLING_FORMS:
        raise ValueError(f"form must be one of {SAMPLING_FORMS}, got {form!r}")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must have the same batch shape, got {pred.shape} and {gt.shape}"
        )
    grid = sampling_grid(n, margin, dtype=pred.dtype)
    points = jnp.broadcast_to(grid, pred.shape + grid.shape)
    phi = radial_distance if form == "distance" else functools.partial(embedding, form=form)
    diff = phi(pred, points) - phi(gt, points.astype(gt.dtype)).astype(pred.dtype)
    return jnp.sum(diff * diff, axis=-1)


def gaussian_loss(pred: Ellipse, gt: Ellipse) -> Float[Array, "*batch"]:
    """Bhattacharyya distance ``⅛ Δᵀ Σ⁻¹ Δ + ½ ln(det Σ / √(det Σ_p det Σ_g))`` of the
    ellipses' Gaussians (``Σ = (Σ_p + Σ_g) / 2``), one value per pair, in the dtype of `pred`.
    0 iff the ellipses are equal; near it, ``≈ ⅛ |Δ|²_Σ + ¼ Σ_i (δ_i)²`` for small relative
    errors δ of the semi-axes: scale-free, like the IoU."""
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must have the same batch shape, got {pred.shape} and {gt.shape}"
        )
    g = Ellipse(*(jnp.asarray(v).astype(pred.center.dtype) for v in (gt.center, gt.axes, gt.angle)))
    return bhattacharyya_gaussian(pred.center, shape_matrix(pred), g.center, shape_matrix(g))


def log_area_loss(pred: Ellipse, gt: Ellipse) -> Float[Array, "*batch"]:
    """``(ln(a b) − ln(a* b*))²``, one value per pair: the squared relative error of the area,
    scale-free (a 1 % error of both semi-axes costs ≈ 4·10⁻⁴ at every size).

    Not in the paper: a term added to the sampling loss by ``TrainConfig.area_weight``. The
    sampling loss weighs a 1 % scale error of a typical crop's ellipse about 13× less than a
    1-pixel centre error (0.00084 against 0.011 for semi-axes 0.33 × 0.22 of a 64-px crop),
    while the depth a P1E position reads from the ellipse follows its area: the main job's
    remaining error. Tried with weight 10 (docs/results/linemod_position.md, the levers): a
    tie on the main job, worse on ``full_pose``'s far test; not in a preset."""
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must have the same batch shape, got {pred.shape} and {gt.shape}"
        )
    lp = jnp.log(pred.axes[..., 0] * pred.axes[..., 1])
    lg = jnp.log(gt.axes[..., 0] * gt.axes[..., 1]).astype(lp.dtype)
    return (lp - lg) ** 2


def ellipse_loss(pred: Ellipse, gt: Ellipse, form: str = "ab") -> Float[Array, "*batch"]:
    """The loss of a ``form`` of ``LOSS_FORMS``: ``sampling_loss`` or ``gaussian_loss``."""
    if form == "bhattacharyya":
        return gaussian_loss(pred, gt)
    return sampling_loss(pred, gt, form)


def multibin_targets(gt: Ellipse, bins: int):
    """Bin index ``(*batch,) int32`` and residual in [−1, 1] (fraction of half a bin) of θ_gt.

    θ is taken from the canonical form (major axis first, θ ∈ [−π/2, π/2)).
    """
    g = canonical(gt)
    width = jnp.pi / bins
    t = (g.angle + jnp.pi / 2) / width
    idx = jnp.clip(jnp.floor(t), 0, bins - 1).astype(jnp.int32)
    res = 2.0 * (t - idx.astype(t.dtype)) - 1.0
    return idx, res, g


def multibin_loss(
    out: Float[Array, "*batch k"], gt: Ellipse, bins: int, angle_weight: float = 1.0
) -> Float[Array, "*batch"]:
    """Loss of the multibin head (``out = (cx, cy, a, b, logits[bins], residuals[bins])``).

    L = |centre − c_gt|₁ + |axes − axes_gt|₁ + w · (CE(logits, bin_gt) + smooth-L1(residual of
    the true bin − residual_gt)), with the canonical ground truth (a ≥ b, θ ∈ [−π/2, π/2)).
    """
    if out.shape[-1] != 4 + 2 * bins:
        raise ValueError(f"out must have {4 + 2 * bins} values for {bins} bins, got {out.shape}")
    idx, res, g = multibin_targets(gt, bins)
    g_center = g.center.astype(out.dtype)
    g_axes = g.axes.astype(out.dtype)
    res = res.astype(out.dtype)
    reg = jnp.sum(jnp.abs(out[..., 0:2] - g_center), -1) + jnp.sum(
        jnp.abs(out[..., 2:4] - g_axes), -1
    )
    logits = out[..., 4 : 4 + bins]
    ce = -jnp.take_along_axis(jax.nn.log_softmax(logits, axis=-1), idx[..., None], axis=-1)[..., 0]
    r = jnp.take_along_axis(out[..., 4 + bins :], idx[..., None], axis=-1)[..., 0]
    d = jnp.abs(r - res)
    smooth = jnp.where(d < 1.0, 0.5 * d * d, d - 0.5)
    return reg + angle_weight * (ce + smooth)
