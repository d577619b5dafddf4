"""Input validation for the public, eager entry points of ``jaxell.geometry`` and ``jaxell.pose``.

Jitted kernels never raise (DESIGN.md): they return masks. The public functions are plain
Python wrappers that, when called with concrete arrays, validate them here and then call a
jitted kernel; when traced (inside a user's ``jit``/``vmap``/``grad``) they skip validation
and inline the kernel. This gives one name per operation that is both safe and composable.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import numpy as np


def is_traced(*trees: Any) -> bool:
    """True when any leaf of ``trees`` is a JAX tracer (we are inside jit/vmap/grad)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


def entry_point(check: Callable[..., None] | None, static_argnames: tuple[str, ...] = ()):
    """Decorator: validate concrete inputs with ``check``, run the kernel jitted.

    The wrapped kernel stays available as ``wrapper.kernel`` for code that wants no checks.
    """

    def decorate(kernel: Callable) -> Callable:
        jitted = jax.jit(kernel, static_argnames=static_argnames)

        @functools.wraps(kernel)
        def wrapper(*args, **kwargs):
            if is_traced(args, kwargs):
                return kernel(*args, **kwargs)
            if check is not None:
                check(*args, **kwargs)
            return jitted(*args, **kwargs)

        wrapper.kernel = kernel
        return wrapper

    return decorate


def _describe(x: np.ndarray, mask: np.ndarray, limit: int = 3) -> str:
    idx = np.argwhere(mask)[:limit]
    parts = [f"{tuple(int(i) for i in ix)}: {x[tuple(ix)]!r}" for ix in idx]
    more = "" if mask.sum() <= limit else f" (and {int(mask.sum()) - limit} more)"
    return ", ".join(parts) + more


def finite(name: str, x: Any) -> np.ndarray:
    """Raise ``ValueError`` naming ``name`` unless every entry of ``x`` is finite."""
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {a.dtype}")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{name} has non-finite values at {_describe(a, bad)}")
    return a


def integers(name: str, x: Any) -> np.ndarray:
    """``x`` as int64, raising ``ValueError`` naming ``name`` unless every entry is an integer
    (integer dtype, or integral floats): ``1.7``, booleans and strings are refused, not cast."""
    a = np.asarray(x)
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a) | (a != np.round(a))
        if bad.any():
            raise ValueError(f"{name} must be integers, got {_describe(a, bad)}")
        return a.astype(np.int64)
    raise ValueError(f"{name} must be integers, got dtype {a.dtype}")


def shape_tail(name: str, x: Any, tail: tuple[int, ...]) -> np.ndarray:
    """Raise unless the trailing dimensions of ``x`` are ``tail``."""
    a = np.asarray(x)
    if a.ndim < len(tail) or tuple(a.shape[a.ndim - len(tail) :]) != tail:
        want = "(..., " + ", ".join(map(str, tail)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


def positive(name: str, x: Any) -> np.ndarray:
    a = finite(name, x)
    bad = ~(a > 0)
    if bad.any():
        raise ValueError(f"{name} must be positive, got {_describe(a, bad)}")
    return a


def rotation(name: str, R: Any, tol: float = 1e-4) -> np.ndarray:
    """Raise unless ``R (..., 3, 3)`` is orthonormal with det +1 (to ``tol``)."""
    a = shape_tail(name, finite(name, R), (3, 3)).astype(np.float64)
    err = np.abs(np.swapaxes(a, -1, -2) @ a - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(a)
    bad = (err > tol) | (det < 0)
    if bad.any():
        i = tuple(int(j) for j in np.argwhere(bad)[0]) if bad.ndim else ()
        raise ValueError(
            f"{name} must be a rotation matrix (orthonormal, det +1); at index {i} "
            f"|RᵀR - I| = {np.atleast_1d(err)[i] if i else float(err):.2e}, "
            f"det = {np.atleast_1d(det)[i] if i else float(det):.3f}"
        )
    return a


def intrinsics(name: str, K: Any) -> np.ndarray:
    """Raise unless ``K (..., 3, 3)`` is finite and non-singular."""
    a = shape_tail(name, finite(name, K), (3, 3)).astype(np.float64)
    det = np.linalg.det(a)
    scale = np.abs(a).max(axis=(-1, -2)) ** 3
    bad = ~(np.abs(det) > 1e-12 * np.maximum(scale, 1e-300))
    if bad.any():
        raise ValueError(f"{name} must be a non-singular 3x3 matrix, got det = {det[bad]!r}")
    return a


def boxes_xyxy(name: str, boxes: Any) -> np.ndarray:
    a = shape_tail(name, finite(name, boxes), (4,))
    bad = (a[..., 2] <= a[..., 0]) | (a[..., 3] <= a[..., 1])
    if bad.any():
        i = tuple(int(j) for j in np.argwhere(bad)[0])
        raise ValueError(
            f"{name} must be xyxy with x1 > x0 and y1 > y0; box at index {i} is {a[i].tolist()}"
        )
    return a


def ellipse(name: str, e: Any) -> None:
    """Validate an ``Ellipse``: finite centre and angle, positive axes, matching shapes."""
    center = shape_tail(f"{name}.center", finite(f"{name}.center", e.center), (2,))
    axes = shape_tail(f"{name}.axes", positive(f"{name}.axes", e.axes), (2,))
    angle = finite(f"{name}.angle", e.angle)
    if not (center.shape[:-1] == axes.shape[:-1] == angle.shape):
        raise ValueError(
            f"{name} fields disagree on batch shape: center {center.shape}, axes {axes.shape}, "
            f"angle {angle.shape}"
        )


def ellipsoid(name: str, q: Any) -> None:
    """Validate an ``Ellipsoid``: finite centre, positive axes, rotation matrices."""
    center = shape_tail(f"{name}.center", finite(f"{name}.center", q.center), (3,))
    axes = shape_tail(f"{name}.axes", positive(f"{name}.axes", q.axes), (3,))
    R = rotation(f"{name}.rotation", q.rotation)
    if not (center.shape[:-1] == axes.shape[:-1] == R.shape[:-2]):
        raise ValueError(
            f"{name} fields disagree on batch shape: center {center.shape}, axes {axes.shape}, "
            f"rotation {R.shape}"
        )


def matrix(name: str, x: Any, tail: tuple[int, ...]) -> np.ndarray:
    return shape_tail(name, finite(name, x), tail)
