"""Pose metrics, with the BOP / PVNet definitions. Poses are world→camera ``(R, t)``.

- ``rotation_error_deg``: the angle of ``R_est R_gtᵀ``, in degrees.
- ``position_error``: distance between the camera centres ``−Rᵀ t``, metres.
- ``add``: mean distance between model points moved by the two poses (Hinterstoisser et al.,
  ACCV 2012); a pose is usually accepted when below 10 % of the object's diameter.
- ``adds``: ADD for symmetric objects, with the closest moved point instead of the same one.
- ``proj_2d``: mean distance between the projections of the model points (Brachmann et al.,
  CVPR 2016; PVNet's "2D projection" metric, accepted below 5 px).

All take leading batch dimensions (same rank) and work in the dtype they are given.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxell.geometry import camera_center

__all__ = ["rotation_error_deg", "position_error", "add", "adds", "proj_2d"]


def rotation_error_deg(R_est: Float[Array, "*b 3 3"], R_gt: Float[Array, "*b 3 3"]):
    """Geodesic angle between two rotations, degrees ``(...)``.

    ``atan2(sin θ, cos θ)`` with ``sin θ = |D − Dᵀ|_F / 2√2`` and ``cos θ = (tr D − 1) / 2`` for
    ``D = R_est R_gtᵀ``: accurate at 0° and 180°, where ``arccos`` of the trace is not.
    """
    D = R_est @ jnp.swapaxes(R_gt, -1, -2)
    s = jnp.sqrt(jnp.sum((D - jnp.swapaxes(D, -1, -2)) ** 2, axis=(-1, -2))) / (
        2.0 * math.sqrt(2.0)
    )
    c = 0.5 * (D[..., 0, 0] + D[..., 1, 1] + D[..., 2, 2] - 1.0)
    return jnp.degrees(jnp.arctan2(s, c))


def position_error(R_est, t_est, R_gt, t_gt):
    """Distance between the camera centres ``(...)``, metres."""
    d = camera_center(R_est, t_est) - camera_center(R_gt, t_gt)
    return jnp.sqrt(jnp.sum(d * d, axis=-1))


def _move(R, t, X):
    return jnp.einsum("...ij,...nj->...ni", R, X) + t[..., None, :]


def add(R_est, t_est, R_gt, t_gt, points: Float[Array, "*b n 3"]):
    """ADD: mean ``|(R_est X + t_est) − (R_gt X + t_gt)|`` over model points ``(...)``."""
    d = _move(R_est, t_est, points) - _move(R_gt, t_gt, points)
    return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1)), axis=-1)


def adds(R_est, t_est, R_gt, t_gt, points: Float[Array, "*b n 3"]):
    """ADD-S: mean over ground-truth points of the distance to the closest estimated point.

    Quadratic in the number of points (``n × n`` distances): subsample large models.
    """
    a = _move(R_est, t_est, points)
    b = _move(R_gt, t_gt, points)
    d2 = jnp.sum((b[..., :, None, :] - a[..., None, :, :]) ** 2, axis=-1)
    return jnp.mean(jnp.sqrt(jnp.min(d2, axis=-1)), axis=-1)


def proj_2d(R_est, t_est, R_gt, t_gt, K: Float[Array, "*b 3 3"], points: Float[Array, "*b n 3"]):
    """Mean reprojection distance (pixels) of the model points between the two poses."""

    def project(R, t):
        h = jnp.einsum("...ij,...nj->...ni", K, _move(R, t, points))
        return h[..., :2] / h[..., 2:3]

    d = project(R_est, t_est) - project(R_gt, t_gt)
    return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1)), axis=-1)
