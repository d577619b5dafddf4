"""Analytic solids for the ray caster: ellipsoids, boxes, capped cylinders, half-spaces.

Every primitive is one convex solid described in its own *local* coordinates ``p = A X + b``
(``X`` world, metres) as the intersection of a quadric and three slabs::

    Σ_i w_i p_i² ≤ 1   (w_i ∈ {0, 1})   and   lo_i ≤ p_i ≤ hi_i,

so that one branch-free ray test serves all of them: an ellipsoid is ``w = (1, 1, 1)`` with no
slabs, a box ``w = 0`` with slabs ``[-1, 1]³``, a capped cylinder ``w = (1, 1, 0)`` with
``|p_z| ≤ 1``, a half-space (table, floor, wall) ``w = 0`` with ``p_z ≤ 0``. Clipping an
ellipsoid by a slab gives domes and bowls. Textures are evaluated in the same local
coordinates, so they stick to the primitive.

`Solids` is a batch of primitives as NumPy arrays (a pytree, so it can be passed to ``jit``).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

__all__ = [
    "Solids",
    "TEXTURES",
    "ellipsoid",
    "box",
    "cylinder",
    "half_space",
    "rotation",
    "concat",
]

#: Procedural textures: flat colour, stripes along a local axis, value noise, 3D checker,
#: wood grain (stripes warped by noise).
TEXTURES = {"flat": 0, "stripes": 1, "noise": 2, "checker": 3, "wood": 4}

_INF = np.inf


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solids:
    """A batch of ``P`` primitives (see the module docstring).

    **Fields:**
    - `A (P, 3, 3)`, `b (P, 3)`: world → local, ``p = A X + b``.
    - `w (P, 3)`: quadric weights in {0, 1}; `lo (P, 3)`, `hi (P, 3)`: slab bounds (±inf).
    - `color (P, 3)`, `color2 (P, 3)`: linear RGB albedos in [0, 1] mixed by the texture.
    - `texture (P,)` int (`TEXTURES`), `tex_freq (P,)` cycles per local unit,
      `tex_axis (P,)` int, the axis stripes run across.
    - `obj (P,)` int: the object instance a primitive belongs to, −1 for the background.
    """

    A: np.ndarray
    b: np.ndarray
    w: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    color: np.ndarray
    color2: np.ndarray
    texture: np.ndarray
    tex_freq: np.ndarray
    tex_axis: np.ndarray
    obj: np.ndarray

    def __len__(self) -> int:
        return int(np.shape(self.A)[0])

    def __getitem__(self, index) -> Solids:
        return jax.tree.map(lambda x: x[index], self)

    def with_obj(self, obj: int) -> Solids:
        return dataclasses.replace(self, obj=np.full(len(self), obj, np.int32))

    def transformed(self, R: np.ndarray, t: np.ndarray) -> Solids:
        """The same solids moved by ``X ↦ R X + t`` (e.g. object → world)."""
        R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
        A = self.A @ R.T
        b = self.b - np.einsum("pij,j->pi", A, t)
        return dataclasses.replace(self, A=A, b=b)

    def local_to_world(self) -> tuple[np.ndarray, np.ndarray]:
        """``(M (P, 3, 3), c (P, 3))`` with ``X = M p + c``."""
        M = np.linalg.inv(self.A)
        return M, -np.einsum("pij,pj->pi", M, self.b)

    def local_extent(self) -> np.ndarray:
        """``(P, 2, 3)`` local box ``[lo, hi]`` clipped to the quadric's ``[-1, 1]`` (or inf)."""
        e = np.where(self.w > 0, 1.0, _INF)
        return np.stack([np.maximum(self.lo, -e), np.minimum(self.hi, e)], axis=1)

    def bounded(self) -> np.ndarray:
        """``(P,)`` True where the solid is finite."""
        return np.all(np.isfinite(self.local_extent()), axis=(1, 2))

    def inside(self, X: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``(P, n)``: world points ``X (n, 3)`` inside each solid (shrunk by local ``margin``)."""
        p = np.matmul(X[None], np.swapaxes(self.A, 1, 2)) + self.b[:, None, :]
        q = np.sum(self.w[:, None, :] * p * p, axis=-1)
        lo, hi = self.lo[:, None, :] + margin, self.hi[:, None, :] - margin
        return (q <= 1.0 - 2 * margin) & np.all((p >= lo) & (p <= hi), axis=-1)


def rotation(*axis_angles: tuple[str, float]) -> np.ndarray:
    """Rotation from successive (axis, degrees) steps, e.g. ``rotation(("z", 30), ("x", 90))``;
    the first step is applied first (``R = R_n … R_1``).
    """
    R = np.eye(3)
    for axis, deg in axis_angles:
        a = np.deg2rad(deg)
        c, s = np.cos(a), np.sin(a)
        i = "xyz".index(axis)
        j, k = (i + 1) % 3, (i + 2) % 3
        S = np.eye(3)
        S[j, j], S[j, k], S[k, j], S[k, k] = c, -s, s, c
        R = S @ R
    return R


def _make(
    center,
    scale,
    R,
    w,
    lo,
    hi,
    color,
    color2=None,
    texture="flat",
    tex_freq=4.0,
    tex_axis=2,
) -> Solids:
    """One primitive whose local unit shape is scaled by ``scale``, rotated by ``R``, moved to
    ``center``: ``X = R diag(scale) p + center``.
    """
    center = np.asarray(center, np.float64)
    scale = np.asarray(scale, np.float64)
    R = np.eye(3) if R is None else np.asarray(R, np.float64)
    A = (R / scale[None, :]).T  # (R diag(s))⁻¹ = diag(1/s) Rᵀ
    b = -A @ center
    color = np.asarray(color, np.float64)
    color2 = color * 0.6 if color2 is None else np.asarray(color2, np.float64)
    one = lambda x, dt=np.float64: np.asarray([x], dt)
    return Solids(
        A[None],
        b[None],
        np.asarray(w, np.float64)[None],
        np.asarray(lo, np.float64)[None],
        np.asarray(hi, np.float64)[None],
        color[None],
        color2[None],
        one(TEXTURES[texture], np.int32),
        one(tex_freq),
        one(tex_axis, np.int32),
        one(-1, np.int32),
    )


def ellipsoid(center, axes, R=None, clip_z=(-_INF, _INF), **material) -> Solids:
    """Ellipsoid with semi-axes ``axes`` (metres) along ``R``'s columns; ``clip_z`` keeps the
    part with local ``z`` (in units of the third semi-axis) in that range: ``(0, 1)`` is a dome.
    """
    lo = [-_INF, -_INF, clip_z[0]]
    hi = [_INF, _INF, clip_z[1]]
    return _make(center, axes, R, [1, 1, 1], lo, hi, **material)


def box(center, half, R=None, **material) -> Solids:
    """Box with half-sizes ``half`` along ``R``'s columns."""
    return _make(center, half, R, [0, 0, 0], [-1, -1, -1], [1, 1, 1], **material)


def cylinder(center, radius, half_height, R=None, clip_x=(-_INF, _INF), **material) -> Solids:
    """Capped cylinder along ``R``'s third column; ``radius`` a number or ``(rx, ry)`` (elliptic);
    ``clip_x`` keeps local ``x`` (in units of ``rx``) in that range (half-cylinders).
    """
    r = np.broadcast_to(np.asarray(radius, np.float64), (2,))
    scale = [r[0], r[1], half_height]
    lo = [clip_x[0], -_INF, -1]
    hi = [clip_x[1], _INF, 1]
    return _make(center, scale, R, [1, 1, 0], lo, hi, **material)


def half_space(point, normal, texture_scale: float = 1.0, **material) -> Solids:
    """The solid ``(X − point)·normal ≤ 0`` (a table top, floor or wall seen from outside).

    Local ``x, y`` span the boundary plane in units of ``texture_scale`` metres.
    """
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(helper, n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    R = np.stack([u, v, n], axis=1)
    s = float(texture_scale)
    return _make(
        point, [s, s, 1.0], R, [0, 0, 0], [-_INF, -_INF, -_INF], [_INF, _INF, 0.0], **material
    )


def concat(parts) -> Solids:
    parts = list(parts)
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def empty(n: int) -> Solids:
    """``n`` padding primitives that no ray hits (an empty slab)."""
    s = box([0, 0, 0], [1, 1, 1], color=[0, 0, 0])
    s = dataclasses.replace(s, lo=np.ones((1, 3)), hi=-np.ones((1, 3)))
    return jax.tree.map(lambda x: np.repeat(x, n, axis=0), s)
