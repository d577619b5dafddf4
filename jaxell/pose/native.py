"""Native XLA:CPU kernels of the P3P RANSAC, called through XLA's FFI (``jax.ffi``).

Four of ``jaxell.pose``'s functions written again in C++ (``jaxell/csrc/``), the same
algorithms with the same validity rules, each called from inside the jitted RANSAC program as
one custom call:

- ``p3p_native``: ``jaxell.pose.p3p`` (``csrc/p3p.cc``);
- ``prescore_native``: the Bhattacharyya pre-score of every pose (``ransac._prescore``);
- ``pair_iou_native``: the exact IoU (``geometry.ellipse_iou``) of each candidate pair of the
  best poses (``ransac._similarity_iou``);
- ``greedy_native``: the one-to-one matching (``ransac._greedy``).

The library (``jaxell/csrc/``) is built and loaded by ``jaxell.native``, which also binds the
regressor's convolution from the same library.

Why: at the RANSAC's sizes (≤ 1024 minimal sets, 16 poses re-scored, ≤ 20 detections)
XLA:CPU spends its time launching and synchronising small fused loops (262 for the P3P solver
alone), not computing; each native kernel is one loop (the pre-score's vectorised over blocks
of poses). ``python -m benchmarks.ransac`` times both paths in one run; the answers agree to
rounding (``tests/pose/test_native.py``). The JAX functions stay the reference, the path on
GPUs and what gradients go through.

How the library is compiled, cached and refused is ``jaxell.native``'s docstring. Where it is
not available (no compiler, a failed build, not the CPU), ``localize`` uses the JAX functions
(``LocalizeConfig(kernels="auto")``); ``JAXELL_NATIVE=off`` forces that.
"""

from __future__ import annotations

import ctypes

import jax
import jax.numpy as jnp
import numpy as np

from jaxell.native import NativeBuildError, available, build, library, unavailable_reason
from jaxell.native import ffi_target as _target

__all__ = [
    "available",
    "unavailable_reason",
    "p3p_native",
    "pair_iou_native",
    "greedy_native",
    "prescore_native",
    "minimal_sets",
    "build",
    "NativeBuildError",
]


def p3p_native(bearings, points, *, n_cubic: int | None = None, n_refine: int | None = None):
    """``jaxell.pose.p3p`` as one native call: the same ``(R (..., 4, 3, 3), t (..., 4, 3),
    valid (..., 4))`` from ``bearings (..., 3, 3)``, ``points (..., 3, 3)`` (float32 or float64;
    batch shapes must be equal). Works inside ``jit`` and ``vmap``; not differentiable. Raises
    ``NativeBuildError`` if the kernel is not available (``available()``). Inputs are not
    validated (``p3p`` does that for concrete arrays)."""
    bearings, points = jnp.asarray(bearings), jnp.asarray(points)
    dtype = jnp.result_type(bearings, points)
    if bearings.shape != points.shape or bearings.shape[-2:] != (3, 3):
        raise ValueError(
            f"bearings {bearings.shape} and points {points.shape} must both be (..., 3, 3)"
        )
    if n_cubic is None:
        n_cubic = 5 if dtype == jnp.float64 else 4
    batch = bearings.shape[:-2]
    out = (
        jax.ShapeDtypeStruct(batch + (4, 3, 3), dtype),
        jax.ShapeDtypeStruct(batch + (4, 3), dtype),
        jax.ShapeDtypeStruct(batch + (4,), jnp.bool_),
    )
    call = jax.ffi.ffi_call(_target("p3p", dtype), out, vmap_method="broadcast_all")
    return call(
        bearings.astype(dtype),
        points.astype(dtype),
        n_cubic=np.int64(n_cubic),
        n_refine=np.int64(2 if n_refine is None else n_refine),
    )


def pair_iou_native(proj, vis, E, cand, pair_ok):
    """Exact IoU ``(P, D, M)`` of each pose's projection of each candidate with its ellipse:
    ``iou[p, d, m] = ellipse_iou(proj[p, cand[d, m]], E[d, m])`` where ``pair_ok[d, m]`` and
    ``vis[p, cand[d, m]]``, else 0. ``proj``: an ``Ellipse`` of ``(P, O)``; ``vis (P, O)``;
    ``E``: an ``Ellipse`` of ``(D, M)``; ``cand (D, M)`` int32 object indices; ``pair_ok
    (D, M)``. The pairs whose tight boxes are disjoint are skipped (their IoU is 0). One native
    call (``csrc/score.cc``), inside ``jit``; no ``vmap``, no gradient."""
    proj = jax.tree.map(jnp.asarray, proj)
    dtype = proj.center.dtype
    P, D, M = vis.shape[0], cand.shape[0], cand.shape[1]
    call = jax.ffi.ffi_call(_target("pair_iou", dtype), jax.ShapeDtypeStruct((P, D, M), dtype))
    return call(
        proj.center, proj.axes, proj.angle, vis, E.center.astype(dtype), E.axes.astype(dtype),
        E.angle.astype(dtype), cand.astype(jnp.int32), pair_ok,
    )  # fmt: skip


def greedy_native(sim, cand, valid):
    """``ransac._greedy`` as one native call: the one-to-one matching of ``sim (P, D, M)``
    (the globally best remaining pair first, each detection and object at most once) over
    ``cand (D, M)`` objects where ``valid (D, M)``; returns ``assign (P, D)`` int32 (−1: none)
    and ``matched (P, D)``."""
    sim = jnp.asarray(sim)
    P, D, M = sim.shape
    out = (jax.ShapeDtypeStruct((P, D), jnp.int32), jax.ShapeDtypeStruct((P, D), sim.dtype))
    call = jax.ffi.ffi_call(_target("greedy", sim.dtype), out)
    return call(sim, cand.astype(jnp.int32), valid)


def prescore_native(R, t, ok, minimal, q, K, E, det_ok, cand, cand_ok):
    """``ransac._prescore`` as one native call: the Bhattacharyya pre-score cost ``(N,)`` of
    poses ``R (N, 3, 3)``, ``t (N, 3)``, ``ok (N,)`` whose ``minimal (N, k)`` objects must
    project in front, against the frame's ellipses ``E`` ``(D, M)`` of candidates ``cand
    (D, M)`` (``det_ok (D,)``, ``cand_ok (D, M)``), the scene's ellipsoids ``q`` ``(O,)`` and
    ``K (3, 3)``: ``Σ_d (1 − max_m BC)`` over usable detections, ``inf`` for invalid poses."""
    R = jnp.asarray(R)
    dtype = R.dtype
    call = jax.ffi.ffi_call(_target("prescore", dtype), jax.ShapeDtypeStruct(ok.shape, dtype))
    c = lambda x: jnp.asarray(x).astype(dtype)
    return call(
        R, c(t), ok, minimal.astype(jnp.int32), c(q.center), c(q.axes), c(q.rotation), c(K),
        c(E.center), c(E.axes), c(E.angle), det_ok, cand.astype(jnp.int32), cand_ok,
    )  # fmt: skip


def minimal_sets(n_cand, cand, index=None, capacity: int | None = None):
    """The P3P minimal sets of a frame (host-side, C; ``ransac._set_index`` and ``_decode``'s
    sets in their order): for candidate counts ``n_cand (D,)`` (0: an unusable detection) and
    candidates ``cand (D, M)``, the sets of indices ``index (n,)`` (any order; default every
    index, ascending) with three distinct objects, as ``(dets, choices, objs)`` ``(k, 3)``
    int32, and the number of set indices ``total``: ``(dets, choices, objs, total)``. Without
    ``index``, more than ``capacity`` indices are not decoded: ``(None, None, None, total)``.
    ``NativeBuildError`` if the library is not available."""
    lib = library()
    n = np.ascontiguousarray(n_cand, np.int64)
    c = np.ascontiguousarray(cand, np.int32)
    D, M = c.shape
    if n.shape != (D,):
        raise ValueError(f"n_cand must be ({D},) for cand {c.shape}, got {n.shape}")
    if D and not (n.min() >= 0 and n.max() <= M):
        raise ValueError(f"n_cand must be in [0, {M}] (cand has {M} columns), got {n.tolist()}")
    if index is None:
        rows = int(lib.jaxell_sets_total(n.ctypes.data, D))
        rows, idx_ptr, n_idx = (rows if capacity is None else min(rows, capacity)), None, 0
    else:
        index = np.ascontiguousarray(index, np.int64)
        rows, idx_ptr, n_idx = len(index), index.ctypes.data, len(index)
    out = np.empty((3, rows, 3), np.int32)
    total = ctypes.c_int64()
    k = lib.jaxell_sets_decode(
        n.ctypes.data, D, c.ctypes.data, M, idx_ptr, n_idx, rows, out.ctypes.data,
        ctypes.byref(total),
    )  # fmt: skip
    if k < 0:
        raise ValueError(f"index holds a set index outside [0, {total.value})")
    if index is None and total.value > rows:
        return None, None, None, total.value
    return out[0, :k], out[1, :k], out[2, :k], total.value
