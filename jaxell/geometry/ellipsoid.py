"""Ellipsoids in the world: the ``Ellipsoid`` pytree and its dual quadric.

Conventions (DESIGN.md): metres; ``rotation`` columns are the ellipsoid's axes in world
coordinates, ``axes`` the matching semi-axes. Dual quadrics are normalised so that
``Q*[3, 3] = -1``: ``Q* = [[R D² Rᵀ − c cᵀ, −c], [−cᵀ, −1]]``. Canonical form (what
``dual_to_ellipsoid`` returns): semi-axes in decreasing order, ``det R = +1``, the first two
columns with a positive largest-magnitude entry, and ``R = I`` for a sphere.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxell.geometry import validation as _checks
from jaxell.geometry.validation import entry_point

__all__ = [
    "Ellipsoid",
    "ellipsoid_to_dual",
    "dual_to_ellipsoid",
    "ellipsoid_points",
    "cross3",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid, or a batch of them.

    **Fields:**
    - `center (..., 3)`: metres, world frame.
    - `axes (..., 3)`: semi-axes, metres.
    - `rotation (..., 3, 3)`: columns are the axis directions in the world frame.
    """

    center: Float[Array, "*batch 3"]
    axes: Float[Array, "*batch 3"]
    rotation: Float[Array, "*batch 3 3"]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(jnp.shape(self.center))[:-1]

    @property
    def dtype(self):
        return jnp.result_type(self.center)

    def __getitem__(self, index) -> Ellipsoid:
        """Index the batch dimensions: ``q[3]``, ``q[:, 1]``, ``q[..., 0]``, ``q[mask]``."""
        idx = index if isinstance(index, tuple) else (index,)
        vec, mat = idx + (slice(None),), idx + (slice(None), slice(None))
        return Ellipsoid(self.center[vec], self.axes[vec], self.rotation[mat])

    @staticmethod
    def stack(ellipsoids, axis: int = 0) -> Ellipsoid:
        return jax.tree.map(lambda *xs: jnp.stack(xs, axis=axis), *ellipsoids)

    @staticmethod
    def create(center, axes, rotation=None, dtype=None) -> Ellipsoid:
        center = jnp.asarray(center, dtype=dtype)
        dtype = center.dtype if dtype is None else dtype
        axes = jnp.asarray(axes, dtype=dtype)
        if rotation is None:
            rotation = jnp.broadcast_to(jnp.eye(3, dtype=dtype), center.shape[:-1] + (3, 3))
        return Ellipsoid(center, axes, jnp.asarray(rotation, dtype=dtype))


def cross3(a, b):
    """Cross product of ``(..., 3)`` vectors without ``jnp.cross`` dispatch overhead."""
    return jnp.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


def shape_factor(q: Ellipsoid) -> Float[Array, "*batch 3 3"]:
    """``L = R diag(axes)``: surface points are ``center + L u`` with ``|u| = 1``."""
    return q.rotation * q.axes[..., None, :]


def _check_ellipsoid(q, *args, **kwargs):
    _checks.ellipsoid("ellipsoid", q)


@entry_point(_check_ellipsoid)
def ellipsoid_to_dual(ellipsoid: Ellipsoid) -> Float[Array, "*batch 4 4"]:
    """Dual quadric ``Q* (..., 4, 4)`` with ``Q*[3, 3] = -1``."""
    L = shape_factor(ellipsoid)
    c = ellipsoid.center
    top = L @ jnp.swapaxes(L, -1, -2) - c[..., :, None] * c[..., None, :]
    upper = jnp.concatenate([top, -c[..., :, None]], axis=-1)
    lower = jnp.concatenate([-c, -jnp.ones_like(c[..., :1])], axis=-1)[..., None, :]
    return jnp.concatenate([upper, lower], axis=-2)


def _canonical_rotation(V, w):
    """Order eigenpairs by decreasing ``w`` and fix signs (see module docstring)."""
    order = jnp.argsort(-w, axis=-1)
    w = jnp.take_along_axis(w, order, axis=-1)
    V = jnp.take_along_axis(V, order[..., None, :], axis=-1)
    cols = []
    for k in range(2):
        v = V[..., :, k]
        big = jnp.take_along_axis(v, jnp.argmax(jnp.abs(v), axis=-1)[..., None], axis=-1)
        cols.append(v * jnp.where(big < 0, -1.0, 1.0))
    cols.append(cross3(cols[0], cols[1]))
    return jnp.stack(cols, axis=-1), w


def _check_dual_quadric(Q_dual, *args, **kwargs):
    _checks.matrix("Q_dual", Q_dual, (4, 4))


@entry_point(_check_dual_quadric)
def dual_to_ellipsoid(
    Q_dual: Float[Array, "*batch 4 4"],
) -> tuple[Ellipsoid, Bool[Array, "*batch"]]:
    """Canonical ellipsoid of a dual quadric (any scale).

    ``valid`` is False unless the quadric is a real ellipsoid; invalid slots hold a unit sphere.
    Not a hot path: uses ``jnp.linalg.eigh``.
    """
    Q = 0.5 * (Q_dual + jnp.swapaxes(Q_dual, -1, -2))
    s = -Q[..., 3, 3]
    s_ok = jnp.abs(s) > 0
    Qn = Q / jnp.where(s_ok, s, 1.0)[..., None, None]
    c = -Qn[..., :3, 3]
    sigma = Qn[..., :3, :3] + c[..., :, None] * c[..., None, :]
    w, V = jnp.linalg.eigh(sigma)
    R, w = _canonical_rotation(V, w)
    eps = jnp.finfo(Q.dtype).eps
    valid = s_ok & (w[..., 2] > 0) & jnp.all(jnp.isfinite(Qn), axis=(-1, -2))
    # A sphere has no preferred axes: return the identity (canonical, not eigh's choice).
    sphere = (w[..., 0] - w[..., 2]) <= 64 * eps * jnp.abs(w[..., 0])
    eye = jnp.broadcast_to(jnp.eye(3, dtype=Q.dtype), R.shape)
    R = jnp.where(sphere[..., None, None], eye, R)
    axes = jnp.sqrt(jnp.where(valid[..., None], w, 1.0))
    R = jnp.where(valid[..., None, None], R, eye)
    c = jnp.where(valid[..., None], c, 0.0)
    return Ellipsoid(c, axes, R), valid


def ellipsoid_points(ellipsoid: Ellipsoid, n: int) -> Float[Array, "*batch n 3"]:
    """``n`` points on each surface: a Fibonacci lattice on the unit sphere, mapped by ``L``."""
    dtype = ellipsoid.center.dtype
    k = jnp.arange(n, dtype=dtype) + 0.5
    z = 1.0 - 2.0 * k / n
    r = jnp.sqrt(jnp.maximum(1.0 - z * z, 0.0))
    phi = jnp.pi * (3.0 - jnp.sqrt(jnp.asarray(5.0, dtype))) * k
    u = jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi), z], axis=-1)
    L = shape_factor(ellipsoid)
    return ellipsoid.center[..., None, :] + jnp.einsum("...ij,nj->...ni", L, u)
