"""Object-based localisation: one jitted RANSAC over all association hypotheses.

The paper's pose computation (Sec. 3.4–3.5), with fixed padded shapes so that solving and
scoring every hypothesis of a frame is one XLA computation (and a batch of frames one more
``vmap``):

1. **Candidates.** A detection may be any instance of its category: detection ``d`` has up to
   ``M`` candidate objects ``cand[d, m]`` (the ``m``-th object of its category in scene order)
   and, for each, the ellipse ``E[d, m]`` predicted by that instance's network (or the box's
   inscribed ellipse).
2. **Hypotheses.** ≥ 3 detections: every detection triplet × every choice of candidates with
   three distinct objects, enumerated on the host (NumPy, ``select_hypotheses``); up to
   ``budget`` of them are kept (all when fewer, else a uniform random subset), padded to a
   power of 4 so that frames share compiled programs; P3P on ellipse centres ↔ ellipsoid
   centres (4 poses each). Exactly 2: every pair of distinct candidates, P2E (needs the scene's
   up axis). 1 with a known orientation: every candidate, P1E.
3. **Score.** For each pose, every ellipsoid is projected; each detection is matched to a
   same-category projection, greedily (the globally best remaining pair first, each object at
   most once); the cost is ``Σ_d (1 − sim)``, an unmatched detection costing 1; poses whose
   minimal-set objects are not in front of the camera are rejected. ``sim`` is first the
   Bhattacharyya coefficient of the ellipses' Gaussians (closed form, from ``C* = P Q* Pᵀ``
   without eigen-decompositions: ``geometry.overlap.bhattacharyya_coefficient_components``),
   then the exact IoU on the ``top_k`` best poses, which decides.
4. Optionally the best pose is refined (``refine_pose``) on its inliers.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxell.detections import Detections
from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    ellipse_bbox,
    ellipse_from_box,
    ellipse_iou,
    inv3,
    project_ellipsoid,
    shape_matrix,
)
from jaxell.geometry import validation as _checks
from jaxell.geometry.overlap import bhattacharyya_coefficient_components
from jaxell.pose import native as _native
from jaxell.pose.p1e import position_from_ellipse
from jaxell.pose.p2e import p2e
from jaxell.pose.p3p import p3p
from jaxell.pose.refine import refine_pose

__all__ = [
    "LocalizeConfig",
    "Localization",
    "localize",
    "localize_batch",
    "prepare_frame",
    "select_hypotheses",
    "count_hypotheses",
    "Frame",
    "Hypotheses",
    "padded_count",
]


@dataclasses.dataclass(frozen=True)
class LocalizeConfig:
    """Options of ``localize``.

    - `budget`: minimal sets per frame (exhaustive below, uniform random sampling above).
    - `top_k`: poses re-scored with the exact IoU after the Bhattacharyya pre-score; with
      ``prescore=False`` every pose is scored with the exact IoU (slow, for checking).
    - `refine`: refine the best pose on its inliers (matches with IoU ≥ `inlier_iou`, at least 3).
    - `dtype`: ``"float32"`` (fast) or ``"float64"``.
    - `kernels`: how the P3P RANSAC's P3P, pre-score, exact IoU and matching run: ``"native"``
      (``jaxell.pose.native``: the same algorithms in C++, called through XLA's FFI from the
      same jitted program, built on first use; an error if they cannot be), ``"xla"`` (the
      JAX functions: ``p3p``, ``ellipse_iou`` …) or ``"auto"`` (native where they build and
      the backend is the CPU, else XLA). The answers agree to rounding.
    """

    budget: int = 1024
    top_k: int = 16
    prescore: bool = True
    refine: bool = False
    inlier_iou: float = 0.5
    seed: int = 0
    dtype: str = "float32"
    kernels: str = "auto"

    def __post_init__(self):
        for name in ("budget", "top_k"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"LocalizeConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("prescore", "refine"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(
                    f"LocalizeConfig.{name} must be True or False, got {getattr(self, name)!r}"
                )
        v = self.inlier_iou
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v <= 1:
            raise ValueError(f"LocalizeConfig.inlier_iou must be in [0, 1], got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"LocalizeConfig.seed must be an integer, got {self.seed!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"LocalizeConfig.dtype must be 'float32' or 'float64', got "
                             f"{self.dtype!r}")  # fmt: skip
        if self.kernels not in ("auto", "native", "xla"):
            raise ValueError(
                f"LocalizeConfig.kernels must be 'auto', 'native' or 'xla', got {self.kernels!r}"
            )

    def use_native(self) -> bool:
        """Whether the P3P RANSAC runs the native kernels (``NativeBuildError`` if
        ``kernels="native"`` and they cannot be built)."""
        if self.kernels == "xla":
            return False
        if self.kernels == "native":
            if not _native.available():
                raise _native.NativeBuildError(
                    f"LocalizeConfig.kernels='native', but the native kernels are unavailable: "
                    f"{_native.unavailable_reason()}"
                )
            return True
        return _native.available()


@dataclasses.dataclass
class Localization:
    """The result for one frame. ``R, t`` world→camera; ``inliers[d]`` the object id matched to
    detection ``d`` (−1: unmatched); ``iou[d]`` its IoU; ``score`` the cost ``Σ (1 − IoU)``."""

    R: np.ndarray
    t: np.ndarray
    score: float
    inliers: np.ndarray
    iou: np.ndarray
    solver: str
    n_hypotheses: int
    ok: bool
    reason: str = ""


# ----------------------------------------------------------------------------- records


class Frame(NamedTuple):
    """The padded inputs of one frame (a pytree): ``E (Dp, M)`` each candidate's ellipse,
    ``det_ok (Dp,)`` usable detections, ``cand (Dp, M)`` candidate object indices and
    ``cand_ok (Dp, M)`` (``prepare_frame`` builds it)."""

    E: Ellipse
    det_ok: Any
    cand: Any
    cand_ok: Any


class Hypotheses(NamedTuple):
    """P3P minimal sets (``select_hypotheses``): detections ``dets (B, 3)``, candidate columns
    ``choices (B, 3)``, objects ``objects (B, 3)``, ``ok (B,)`` (False: padding)."""

    dets: Any
    choices: Any
    objects: Any
    ok: Any


class _Poses(NamedTuple):
    """Poses to score: ``R (P, 3, 3)``, ``t (P, 3)``, ``ok (P,)`` and the ``minimal (P, k)``
    objects that must project in front of the camera."""

    R: Any
    t: Any
    ok: Any
    minimal: Any


# ----------------------------------------------------------------------------- hypotheses


@functools.lru_cache(maxsize=64)
def _triplets(D: int) -> np.ndarray:
    return np.array(list(itertools.combinations(range(D), 3)), np.int32).reshape(-1, 3)


@functools.lru_cache(maxsize=64)
def _pair_table(M: int) -> np.ndarray:
    return np.array(list(itertools.product(range(M), repeat=2)), np.int32).reshape(-1, 2)


class _SetIndex(NamedTuple):
    """The candidate minimal sets of a frame, indexed ``0 … total − 1`` without listing them:
    detection triplets ``trip (T, 3)`` in lexicographic order, the candidate counts ``n3``
    of their detections, and where each triplet's sets start. Set ``j`` is a choice of one
    candidate per detection, in product order (it may repeat an object: ``_decode`` drops
    those)."""

    trip: np.ndarray
    n3: np.ndarray
    start: np.ndarray
    total: int


def _set_index(det_ok, cand_ok) -> _SetIndex:
    # cand_ok[d] is a prefix of its row (prepare_frame): detection d has n_c[d] candidates.
    n_c = np.where(np.asarray(det_ok), np.asarray(cand_ok).sum(1), 0)
    trip = _triplets(len(n_c))
    n3 = n_c[trip]
    count = n3.prod(1)
    keep = count > 0
    trip, n3, count = trip[keep], n3[keep], count[keep]
    return _SetIndex(trip, n3, np.cumsum(count) - count, int(count.sum()))


def _decode(index: _SetIndex, j: np.ndarray, cand):
    """Sets ``j`` of ``index`` with three distinct objects: ``(dets, choices, objects)``."""
    w = np.searchsorted(index.start, j, side="right") - 1
    local = j - index.start[w]
    nb, nc = index.n3[w, 1], index.n3[w, 2]
    choices = np.stack([local // (nb * nc), (local // nc) % nb, local % nc], -1).astype(np.int32)
    dets = index.trip[w]
    objs = np.asarray(cand)[dets, choices]
    distinct = (objs[:, 0] != objs[:, 1]) & (objs[:, 0] != objs[:, 2]) & (objs[:, 1] != objs[:, 2])
    return dets[distinct], choices[distinct], objs[distinct]


def _bucket(n: int, budget: int) -> int:
    """Compiled number of minimal sets: a power of 4 from 16 (few distinct programs), at most
    ``budget``."""
    b = 16
    while b < n:
        b *= 4
    return max(1, min(budget, b))


def select_hypotheses(
    det_ok, cand, cand_ok, budget: int, seed: int = 0, size: int | None = None, native=None
):
    """The P3P minimal sets of a frame (host-side) and how many valid ones exist.

    A set is a detection triplet and one candidate object per detection, three distinct
    objects. All of them when at most ``budget`` exist, else a uniform random subset of
    ``budget`` (``numpy.random.default_rng(seed)``: the same frame gets the same subset in
    ``localize`` and ``localize_batch``), padded to ``size`` rows (default ``_bucket``) with
    ``ok = False``. Returns ``(Hypotheses, n_valid)``; ``n_valid`` is exact up to twice the
    budget and ``≥ budget`` above (the subset is then drawn among the sets' indices and only
    those are built: enumerating 14,000 sets took longer than solving 1,024). The benchmarks'
    peers solve the same sets. ``native``: enumerate them in C (``native.minimal_sets``, the
    same sets in the same order: 60–250 µs per frame here against NumPy's 180–600); default
    where available.
    """
    if native is None:
        native = _native.available()
    if native:
        n_c = np.where(np.asarray(det_ok), np.asarray(cand_ok).sum(1), 0)
        # One C call enumerates every set when there are at most twice the budget.
        *every, total = _native.minimal_sets(n_c, cand, capacity=2 * budget)
        decode = lambda j: _native.minimal_sets(n_c, cand, j)[:3]
        everything = lambda: every if every[0] is not None else _native.minimal_sets(n_c, cand)[:3]
    else:
        index = _set_index(det_ok, cand_ok)
        total = index.total
        decode = lambda j: _decode(index, j, cand)
        everything = lambda: _decode(index, np.arange(index.total), cand)
    rng = np.random.default_rng(seed)
    sample = None
    if total > 2 * budget:
        # Rejection sampling: a uniform sample of all indices, repeats of an object dropped.
        draw = rng.choice(total, min(total, budget + budget // 4 + 16), replace=False)
        sample = decode(draw)
        if len(sample[0]) >= budget:
            dets, choices, objs = (x[:budget] for x in sample)
            n_valid = max(budget, int(len(sample[0]) / len(draw) * total))
    if sample is None or len(sample[0]) < budget:
        dets, choices, objs = everything()
        n_valid = len(dets)
        if n_valid > budget:
            pick = np.sort(rng.choice(n_valid, budget, replace=False))
            dets, choices, objs = dets[pick], choices[pick], objs[pick]
    size = _bucket(len(dets), budget) if size is None else size

    def pad(x):
        out = np.zeros((size, 3), np.int32)
        out[: len(x)] = x
        return out

    ok = np.arange(size) < len(dets)
    return Hypotheses(pad(dets), pad(choices), pad(objs), ok), n_valid


def count_hypotheses(det_ok, cand, cand_ok) -> int:
    """Number of valid P3P minimal sets of a frame (host-side, NumPy; every set is built)."""
    index = _set_index(det_ok, cand_ok)
    return len(_decode(index, np.arange(index.total), cand)[0])


# ----------------------------------------------------------------------------- kernels


def _greedy(sim, cand, valid):
    """Greedy one-to-one matching. ``sim (P, D, M)`` ≥ 0 (0: impossible), ``cand (D, M)``
    object indices. Returns the matched object ``(P, D)`` (−1: none) and its similarity."""
    P, D, M = sim.shape
    sim = jnp.where(valid, sim, 0.0)
    assign = jnp.full((P, D), -1, jnp.int32)
    matched = jnp.zeros((P, D), sim.dtype)
    flat_cand = cand.reshape(-1)
    rows = jnp.arange(D)
    for _ in range(D):
        flat = sim.reshape(P, D * M)
        k = jnp.argmax(flat, axis=-1)
        val = jnp.take_along_axis(flat, k[:, None], -1)[:, 0]
        take = val > 0
        d, o = k // M, flat_cand[k]
        hit = (rows[None, :] == d[:, None]) & take[:, None]  # (P, D)
        assign = jnp.where(hit, o[:, None], assign)
        matched = jnp.where(hit, val[:, None], matched)
        gone = hit[:, :, None] | ((cand[None] == o[:, None, None]) & take[:, None, None])
        sim = jnp.where(gone, 0.0, sim)
    return assign, matched


def _projected_gaussians(R, t, q: Ellipsoid, K):
    """The projection of every ellipsoid under every pose as a Gaussian, one array ``(O, P)``
    per component: centre ``cx, cy``, shape matrix ``sxx, sxy, syy`` (its level set 1 is the
    projected ellipse) and ``ok`` (a real ellipse, in front of the camera).

    ``gaussian_from_factors`` written elementwise, poses on the minor axis: ``S = (K R) R_e
    diag(axes)``, ``g = (K R) c + K t``, then the dual conic centred on the image of the centre.
    XLA fuses it into a few vectorised loops; the batched 3×3 form, the pose-major layout
    (whose candidate gather reads scattered elements) and building ``K R`` with an einsum (a
    transposing dot) were slower.
    """
    r = [[R[None, :, j, k] for k in range(3)] for j in range(3)]  # (1, P)
    m = [[K[i, 0] * r[0][k] + K[i, 1] * r[1][k] + K[i, 2] * r[2][k] for k in range(3)]
         for i in range(3)]  # fmt: skip
    Kt = [K[i, 0] * t[None, :, 0] + K[i, 1] * t[None, :, 1] + K[i, 2] * t[None, :, 2]
          for i in range(3)]  # fmt: skip
    L = q.rotation * q.axes[:, None, :]  # (O, 3, 3)
    Lx = [[L[:, k, j][:, None] for j in range(3)] for k in range(3)]  # (O, 1)
    cx = [q.center[:, k][:, None] for k in range(3)]
    S = [
        [m[i][0] * Lx[0][j] + m[i][1] * Lx[1][j] + m[i][2] * Lx[2][j] for j in range(3)]
        for i in range(3)
    ]
    g = [m[i][0] * cx[0] + m[i][1] * cx[1] + m[i][2] * cx[2] + Kt[i] for i in range(3)]
    det_m = (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )
    gz = g[2]
    front = gz * jnp.sign(det_m) > 0
    gzs = jnp.where(gz != 0, gz, 1.0)
    mx, my = g[0] / gzs, g[1] / gzs
    n0 = [S[0][j] - mx * S[2][j] for j in range(3)]
    n1 = [S[1][j] - my * S[2][j] for j in range(3)]
    n2 = S[2]
    dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    s = gz * gz - dot(n2, n2)
    ok = front & (s > 0)
    inv_s = 1.0 / jnp.where(ok, s, 1.0)
    ox, oy = -dot(n0, n2) * inv_s, -dot(n1, n2) * inv_s
    sxx = dot(n0, n0) * inv_s + ox * ox
    sxy = dot(n0, n1) * inv_s + ox * oy
    syy = dot(n1, n1) * inv_s + oy * oy
    ok = ok & (sxx * syy - sxy * sxy > 0)
    return mx + ox, my + oy, sxx, sxy, syy, ok


def _prescore(poses: _Poses, frame: Frame, q: Ellipsoid, K):
    """Pre-score cost ``(P,)``: ``Σ_d (1 − max_m BC)`` over usable detections, with ``BC`` the
    Bhattacharyya coefficient ``exp(−D_B)`` of each candidate's projection and its ellipse
    (objects may repeat: a ranking only); ``inf`` for invalid poses and poses whose minimal
    objects do not project in front.

    The max over candidates and the sum over detections are unrolled into elementwise
    operations on ``(P,)`` rows: XLA:CPU's reductions over the leading axes of the
    ``(D, M, P)`` array took 2.6 ms per frame of 4096 poses, the unrolled form 0.2 ms.
    """
    cx, cy, sxx, sxy, syy, vis = _projected_gaussians(poses.R, poses.t, q, K)
    take = lambda x: jnp.take(x, frame.cand, axis=0)  # (O, P) → (D, M, P): whole rows
    px, py, pxx, pxy, pyy, pok = map(take, (cx, cy, sxx, sxy, syy, vis))
    E_S = shape_matrix(frame.E)
    col = lambda x: x[..., None]
    bc = bhattacharyya_coefficient_components(
        px - col(frame.E.center[..., 0]),
        py - col(frame.E.center[..., 1]),
        (pxx, pxy, pyy),
        (col(E_S[..., 0, 0]), col(E_S[..., 0, 1]), col(E_S[..., 1, 1])),
    )
    bc = jnp.where(col(frame.det_ok[:, None] & frame.cand_ok) & pok, bc, 0.0)
    D, M = frame.cand.shape
    total = jnp.zeros(bc.shape[-1], bc.dtype)
    for d in range(D):
        best = bc[d, 0]
        for m in range(1, M):
            best = jnp.maximum(best, bc[d, m])
        total = total + best
    cost = jnp.sum(frame.det_ok).astype(bc.dtype) - total
    front = poses.ok
    for k in range(poses.minimal.shape[1]):
        front = front & jnp.take_along_axis(vis, poses.minimal[None, :, k], axis=0)[0]
    return jnp.where(front, cost, jnp.inf)


#: Poses pre-scored per loop step, as a fraction of all pose slots (see ``_prescore_valid``).
_PRESCORE_CHUNKS = 4


def _prescore_valid(poses: _Poses, frame: Frame, q: Ellipsoid, K):
    """``_prescore`` of the valid poses only: ``(P,)``, ``inf`` elsewhere.

    P3P fills two of its four solution slots on most minimal sets; the valid poses are
    gathered to the front (``nonzero``) and scored ``P / 4`` at a time in a loop that stops
    after the last one, so that the pre-score's cost follows the poses that exist.
    """
    P = poses.ok.shape[0]
    if P < 256 or _PRESCORE_CHUNKS <= 1:
        return _prescore(poses, frame, q, K)
    chunk = -(-P // _PRESCORE_CHUNKS)
    order = jnp.nonzero(poses.ok, size=chunk * _PRESCORE_CHUNKS, fill_value=P)[0]
    n_valid = jnp.sum(poses.ok, dtype=jnp.int32)

    def body(state):
        i, cost = state
        sel = jax.lax.dynamic_slice(order, (i * chunk,), (chunk,))
        part = jax.tree.map(lambda x: x[jnp.minimum(sel, P - 1)], poses)
        part = part._replace(ok=part.ok & (sel < P))
        return i + 1, cost.at[sel].set(_prescore(part, frame, q, K), mode="drop")

    init = (jnp.int32(0), jnp.full(P, jnp.inf, poses.R.dtype))
    return jax.lax.while_loop(lambda st: st[0] * chunk < n_valid, body, init)[1]


def _similarity_iou(R, t, frame: Frame, q: Ellipsoid, K, native: bool = False):
    """Exact IoU ``(P, D, M)`` of each candidate's projection with its ellipse, and the
    projections' validity ``(P, O)``.

    Only the pairs whose tight bounding boxes overlap can have a nonzero IoU (typically one or
    two candidates per detection); they are gathered to the front (``nonzero``) and their IoU
    computed ``P · D`` pairs at a time in a loop that stops after the last one, the others
    being exactly 0. On the RANSAC's top 16 poses this computes a quarter to a third of the
    ``P · D · M`` IoUs the full grid did. With ``native``, one call of the same IoU in C++
    (``native.pair_iou_native``), which skips the same pairs.
    """
    P = R.shape[0]
    Pm = K @ jnp.concatenate([R, t[..., None]], -1)
    n_obj = q.center.shape[0]
    qb = jax.tree.map(lambda x: jnp.broadcast_to(x, (P,) + x.shape), q)
    proj, ok = project_ellipsoid.kernel(qb, jnp.broadcast_to(Pm[:, None], (P, n_obj, 3, 4)))
    if native:
        pair_ok = frame.det_ok[:, None] & frame.cand_ok
        return _native.pair_iou_native(proj, ok, frame.E, frame.cand, pair_ok), ok
    D, M = frame.cand.shape
    valid = jnp.take(ok, frame.cand, axis=1) & (frame.det_ok[:, None] & frame.cand_ok)[None]
    box_p = jnp.take(ellipse_bbox.kernel(proj), frame.cand, axis=1)  # (P, D, M, 4)
    box_e = ellipse_bbox.kernel(frame.E)[None]
    overlap = (box_p[..., :2] < box_e[..., 2:]) & (box_e[..., :2] < box_p[..., 2:])
    near = (valid & jnp.all(overlap, -1)).reshape(-1)
    n_pairs = near.shape[0]
    chunk = min(n_pairs, max(P * D, 1))
    n_chunks = -(-n_pairs // chunk)
    order = jnp.nonzero(near, size=n_chunks * chunk, fill_value=n_pairs)[0]
    n_near = jnp.sum(near, dtype=jnp.int32)
    flat_e1 = jax.tree.map(
        lambda x: jnp.take(x, frame.cand, axis=1).reshape((-1,) + x.shape[2:]), proj
    )
    flat_e2 = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (P,) + x.shape).reshape((-1,) + x.shape[2:]), frame.E
    )

    def body(state):
        i, iou = state
        sel = jax.lax.dynamic_slice(order, (i * chunk,), (chunk,))
        safe = jnp.minimum(sel, n_pairs - 1)
        pick = lambda e: jax.tree.map(lambda x: x[safe], e)
        value = ellipse_iou.kernel(pick(flat_e1), pick(flat_e2))
        return i + 1, iou.at[sel].set(value, mode="drop")

    zero = jnp.zeros(n_pairs, R.dtype)
    _, iou = jax.lax.while_loop(lambda st: st[0] * chunk < n_near, body, (jnp.int32(0), zero))
    return iou.reshape(P, D, M), ok


def _score(
    poses: _Poses, frame: Frame, q: Ellipsoid, K, *, top_k: int, prescore: bool, native=False
):
    """The best of ``poses``: ``(R, t, cost, assignment (D,), IoU (D,))``.

    With ``prescore``, the ``top_k`` poses of the Bhattacharyya pre-score are re-scored with
    the exact IoU and the greedy one-to-one matching, which decide; without, every pose is.
    With ``native``, the pre-score, the exact IoU and the matching are the native kernels
    (``jaxell.pose.native``)."""
    if prescore:
        if native:
            cost = _native.prescore_native(
                *poses, q, K, frame.E, frame.det_ok, frame.cand, frame.cand_ok
            )
        else:
            cost = _prescore_valid(poses, frame, q, K)
        k = min(top_k, cost.shape[0])
        _, idx = jax.lax.top_k(-cost.astype(jnp.float32), k)
        poses = jax.tree.map(lambda x: x[idx], poses)
        poses = poses._replace(ok=poses.ok & jnp.isfinite(cost[idx]))
    iou, vis = _similarity_iou(poses.R, poses.t, frame, q, K, native)
    if native:
        valid = frame.det_ok[:, None] & frame.cand_ok
        assign, matched = _native.greedy_native(iou, frame.cand, valid)
    else:
        valid = frame.det_ok[None, :, None] & frame.cand_ok[None]
        assign, matched = _greedy(iou, frame.cand, valid)
    n_det = jnp.sum(frame.det_ok).astype(matched.dtype)
    cost = n_det - jnp.sum(matched, axis=-1)
    front = jnp.all(jnp.take_along_axis(vis, poses.minimal, axis=1), axis=1)
    cost = jnp.where(poses.ok & front, cost, jnp.inf)
    best = jnp.argmin(cost)
    return poses.R[best], poses.t[best], cost[best], assign[best], matched[best]


def _bearings(centers, K):
    h = jnp.concatenate([centers, jnp.ones_like(centers[..., :1])], -1)
    Kinv = inv3(K)
    v = jnp.einsum("ij,...j->...i", Kinv, h)
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _kernel_p3p(frame: Frame, hyp: Hypotheses, q, K, *, top_k, prescore, native=False):
    centers = frame.E.center[hyp.dets, hyp.choices]  # (B, 3, 2)
    solve = _native.p3p_native if native else p3p
    Rs, ts, v = solve(_bearings(centers, K), q.center[hyp.objects])
    poses = _Poses(
        Rs.reshape(-1, 3, 3),
        ts.reshape(-1, 3),
        (v & hyp.ok[:, None]).reshape(-1),
        jnp.repeat(hyp.objects, 4, axis=0),
    )
    return _score(poses, frame, q, K, top_k=top_k, prescore=prescore, native=native)


def _kernel_p2e(frame: Frame, q, K, up, *, top_k, prescore):
    E, cand, cand_ok = frame.E, frame.cand, frame.cand_ok
    pairs = jnp.asarray(_pair_table(cand.shape[1]))  # (S, 2) choices for detections 0 and 1
    o2 = jnp.stack([cand[0, pairs[:, 0]], cand[1, pairs[:, 1]]], -1)
    ok = cand_ok[0, pairs[:, 0]] & cand_ok[1, pairs[:, 1]] & (o2[:, 0] != o2[:, 1])
    ells = Ellipse(
        jnp.stack([E.center[0, pairs[:, 0]], E.center[1, pairs[:, 1]]], 1),
        jnp.stack([E.axes[0, pairs[:, 0]], E.axes[1, pairs[:, 1]]], 1),
        jnp.stack([E.angle[0, pairs[:, 0]], E.angle[1, pairs[:, 1]]], 1),
    )
    qs = jax.tree.map(lambda x: x[o2], q)
    S = pairs.shape[0]
    Rs, ts, v = p2e(ells, qs, jnp.broadcast_to(K, (S, 3, 3)), jnp.broadcast_to(up, (S, 3)))
    H = v.shape[-1]
    poses = _Poses(
        Rs.reshape(-1, 3, 3),
        ts.reshape(-1, 3),
        (v & ok[:, None]).reshape(-1),
        jnp.repeat(o2, H, axis=0),
    )
    return _score(poses, frame, q, K, top_k=top_k, prescore=prescore)


def _kernel_p1e(frame: Frame, q, K, R_known, *, top_k, prescore):
    objs = frame.cand[0]
    M = objs.shape[0]
    qs = jax.tree.map(lambda x: x[objs], q)
    C, ok = position_from_ellipse.kernel(
        frame.E[0], qs, jnp.broadcast_to(K, (M, 3, 3)), jnp.broadcast_to(R_known, (M, 3, 3))
    )
    Rs = jnp.broadcast_to(R_known, (M, 3, 3))
    ts = -jnp.einsum("mij,mj->mi", Rs, C)
    poses = _Poses(Rs, ts, ok & frame.cand_ok[0], objs[:, None])
    return _score(poses, frame, q, K, top_k=top_k, prescore=prescore)


@functools.lru_cache(maxsize=64)
def _compiled(
    solver: str, top_k: int, prescore: bool, batched: bool, sharding=None, native: bool = False
):
    kernel = {"p3p": _kernel_p3p, "p2e": _kernel_p2e, "p1e": _kernel_p1e}[solver]
    f = functools.partial(kernel, top_k=top_k, prescore=prescore)
    if solver == "p3p":
        f = functools.partial(f, native=native)
    if batched:
        # Frames and their minimal sets are batched; the scene model and K are shared. A loop
        # over frames (``lax.map``), not ``vmap``: batched gathers and the pre-score's and
        # IoU's loops run for the slowest frame of a batch and made a frame 2-4× slower.
        one = f
        f = lambda frames, hyps, q, K: jax.lax.map(lambda fh: one(*fh, q, K), (frames, hyps))
        if sharding is not None:
            # Each device maps over its own frames; nothing is communicated, so the
            # replication checks (which reject the loops' per-device carries) are off.
            spec, rep = sharding.spec, jax.sharding.PartitionSpec()
            f = jax.shard_map(
                f,
                mesh=sharding.mesh,
                in_specs=(spec, spec, rep, rep),
                out_specs=spec,
                check_vma=False,
            )
    # The legacy XLA:CPU emitter is several times faster on this scalar-heavy code.
    return jax.jit(f, compiler_options={"xla_cpu_use_fusion_emitters": False})


# ----------------------------------------------------------------------------- host side


def padded_count(n: int, minimum: int) -> int:
    """Padded size: the next multiple of 4 (compiled kernels are shared across frames)."""
    return max(minimum, -(-n // 4) * 4)


def prepare_frame(detections: Detections, scene: Any, dtype, n_det: int | None = None) -> Frame:
    """Padded kernel inputs of one frame, a ``Frame`` of NumPy arrays ``(E (Dp, M),
    det_ok (Dp,), cand (Dp, M), cand_ok (Dp, M))``. ``scene``: a ``SceneModel``."""
    D = len(detections)
    Dp = n_det if n_det is not None else D
    index, valid = scene.candidates(detections.categories)
    M = index.shape[1]
    cand = np.zeros((Dp, M), np.int32)
    cand_ok = np.zeros((Dp, M), bool)
    cand[:D], cand_ok[:D] = index, valid
    det_ok = cand_ok.any(axis=1)
    center = np.zeros((Dp, M, 2))
    axes = np.ones((Dp, M, 2))
    angle = np.zeros((Dp, M))
    if detections.ellipses is None:
        ins = _inscribed(detections.boxes)
        center[:D] = np.asarray(ins.center)[:, None]
        axes[:D] = np.asarray(ins.axes)[:, None]
        angle[:D] = np.asarray(ins.angle)[:, None]
    else:
        H = min(detections.ellipses.shape[1], M)
        center[:D, :H] = np.asarray(detections.ellipses.center)[:, :H]
        axes[:D, :H] = np.asarray(detections.ellipses.axes)[:, :H]
        angle[:D, :H] = np.asarray(detections.ellipses.angle)[:, :H]
    E = Ellipse(center.astype(dtype), axes.astype(dtype), angle.astype(dtype))
    return Frame(E, det_ok, cand, cand_ok)


_inscribed = jax.jit(ellipse_from_box.kernel)


def _scene_arrays(scene, dtype) -> Ellipsoid:
    """The scene's ellipsoids as NumPy arrays of ``dtype`` (jitted calls take NumPy inputs
    directly: converting each with ``jnp.asarray`` first cost more than the call)."""
    q = scene.ellipsoids
    return Ellipsoid(*(np.asarray(x, dtype) for x in (q.center, q.axes, q.rotation)))


def _solver_for(n_usable: int, orientation, scene) -> tuple[str | None, str]:
    if n_usable >= 3:
        return "p3p", ""
    if n_usable == 2:
        if scene.up is None:
            return None, "two usable detections need P2E, which needs the scene's up axis"
        return "p2e", ""
    if n_usable == 1:
        if orientation is None:
            return None, "one usable detection needs a known orientation (P1E)"
        return "p1e", ""
    return None, "no detection has a same-category object in the scene model"


def _finish(
    out, *, detections, scene, frame: Frame, q, K, config, solver: str, n_hypotheses: int
) -> Localization:
    """The ``Localization`` of a kernel's output ``(R, t, cost, assign, iou)`` for the frame
    (``frame``: NumPy, in detection order), refined on its inliers if ``config.refine``."""
    R, t, cost, assign, iou = (np.asarray(x) for x in out)
    D = len(detections)
    ok = bool(np.isfinite(cost))
    if ok and config.refine:
        inl = (assign[:D] >= 0) & (iou[:D] >= config.inlier_iou)
        if inl.sum() >= 3:
            dets = np.flatnonzero(inl)
            objs = assign[:D][inl]
            pick = np.asarray(
                [np.flatnonzero(frame.cand[d] == o)[0] for d, o in zip(dets, objs, strict=True)]
            )
            e = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[dets, pick]), frame.E)
            qs = jax.tree.map(lambda x: x[objs], q)
            Kj = np.asarray(K, q.center.dtype)
            Rr, tr, _, _ = _refine_jit(jnp.asarray(R), jnp.asarray(t), e, qs, Kj)
            R, t = np.asarray(Rr), np.asarray(tr)
            poses = _Poses(
                jnp.asarray(R)[None], jnp.asarray(t)[None], jnp.ones(1, bool),
                jnp.asarray(objs[:1])[None],
            )  # fmt: skip
            out2 = _rescore_jit(poses, frame, q, Kj)
            cost, assign, iou = (np.asarray(x) for x in out2[2:])
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    ids = np.asarray(scene.object_ids)
    inliers = np.where(assign[:D] >= 0, ids[np.maximum(assign[:D], 0)], -1)
    reason = "" if ok else "no hypothesis gave a pose with its objects in front of the camera"
    return Localization(
        R=R,
        t=t,
        score=float(cost),
        inliers=inliers,
        iou=iou[:D],
        solver=solver,
        n_hypotheses=int(n_hypotheses),
        ok=ok,
        reason=reason,
    )


_refine_jit = jax.jit(refine_pose)
#: The refined pose, scored exactly (one pose: no pre-score).
_rescore_jit = jax.jit(functools.partial(_score, top_k=1, prescore=False))


def _failure(detections, solver, reason):
    D = len(detections)
    return Localization(
        R=np.eye(3),
        t=np.zeros(3),
        score=float(D),
        inliers=np.full(D, -1),
        iou=np.zeros(D),
        solver=solver or "none",
        n_hypotheses=0,
        ok=False,
        reason=reason,
    )


# ----------------------------------------------------------------------------- public entries


def _check_K(K) -> np.ndarray:
    a = np.asarray(K)
    if a.dtype.kind not in "iuf" or a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(
            f"K must be a finite 3x3 matrix, got {a.dtype} {a.shape}"
            + (f": {a.tolist()}" if a.size <= 16 else "")
        )
    a = a.astype(np.float64)
    # np.allclose(a[2], [0, 0, 1]) written out (it cost more than the rest of the check).
    last_ok = abs(a[2, 0]) <= 1e-8 and abs(a[2, 1]) <= 1e-8 and abs(a[2, 2] - 1) <= 1e-8 + 1e-5
    if not (a[0, 0] > 0 and a[1, 1] > 0 and last_ok and a[1, 0] == 0):
        raise ValueError(
            f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {a.tolist()}"
        )
    return a


def _check_scene(scene, config: LocalizeConfig):
    """``scene`` as a validated, non-empty ``SceneModel`` (an object with its fields is
    converted, its categories named by their ids); ``ValueError`` otherwise, or unless
    ``config`` is a `LocalizeConfig`."""
    from jaxell.data.scene import SceneModel

    if not isinstance(config, LocalizeConfig):
        raise ValueError(f"config must be a LocalizeConfig, got {type(config).__name__}")
    if not isinstance(scene, SceneModel):
        try:
            fields = (scene.ellipsoids, scene.category_ids, scene.object_ids)
        except AttributeError:
            raise ValueError(
                f"scene must be a jaxell SceneModel, got {type(scene).__name__}"
            ) from None
        labels = dict(getattr(scene, "category_id_to_label", None) or {})
        for c in np.unique(_checks.integers("scene.category_ids", fields[1])).tolist():
            labels.setdefault(c, str(c))
        scene = SceneModel(*fields, labels, getattr(scene, "up", None))
    if len(scene) == 0:
        raise ValueError("scene has no objects: nothing to localise against")
    return scene


def _check_detections(detections, scene, name: str = "detections") -> None:
    if not isinstance(detections, Detections):
        raise ValueError(f"{name} must be jaxell Detections, got {type(detections).__name__}")
    if detections.ellipses is None or len(detections) == 0:
        return
    # ellipses[d, h] is instance h of the detection's category: every instance needs one,
    # or the missing hypotheses would be padding taken for predictions.
    H = detections.ellipses.shape[1]
    cats, counts = np.unique(np.asarray(scene.category_ids), return_counts=True)
    need = dict(zip(cats.tolist(), counts.tolist(), strict=True))
    for d, c in enumerate(detections.categories.tolist()):
        if need.get(c, 0) > H:
            raise ValueError(
                f"{name}.ellipses has {H} hypotheses per detection, but detection {d}'s "
                f"category {c} has {need[c]} instances in the scene model (one ellipse each)"
            )


def _recentre(scene, dtype):
    """The scene's ellipsoids moved so that their mean centre is the origin, as ``dtype``
    NumPy arrays (the kernels' ``q``), and that origin.

    The kernels run in ``dtype`` (float32 by default): a geo-referenced scene (UTM coordinates,
    1e5–1e6 m) would lose its centimetres there. Poses are computed in the centred frame and
    moved back in float64 (``t = t' − R o``). A scene whose extent, once centred, float32 (or
    float64) still cannot hold to 1 % of its smallest object is refused.
    """
    q = scene.ellipsoids
    center = np.asarray(q.center, np.float64)
    origin = center.mean(axis=0)
    centred = center - origin
    extent = float(np.abs(centred).max())
    smallest = float(np.asarray(q.axes).min())
    eps = float(np.finfo(dtype).eps)
    if extent * eps > 0.01 * smallest:
        raise ValueError(
            f"the scene spans {extent:.3g} m around its centre with objects as small as "
            f"{smallest:.3g} m: {np.dtype(dtype).name} cannot hold that to 1 % of an object"
            + (" (use LocalizeConfig(dtype='float64'))" if dtype == np.float32 else "")
        )
    moved = Ellipsoid(centred.astype(dtype), *(np.asarray(x, dtype) for x in (q.axes, q.rotation)))
    return moved, origin


def _to_world(res: Localization, origin: np.ndarray) -> Localization:
    """The pose of the centred frame in the scene's: ``t = t' − R o``, with ``R`` first made
    orthonormal in float64 (a float32 rotation is orthonormal to ~1e-7 only, which times a
    geo-referenced ``o`` of 5e6 m would put the camera centre metres off)."""
    if res.ok:
        u, _, vt = np.linalg.svd(res.R)
        R = u @ vt
        res.R, res.t = R, res.t - R @ origin
    return res


def _count_p2e(frame: Frame) -> int:
    objs = frame.cand[:2]
    ok = frame.cand_ok[0][:, None] & frame.cand_ok[1][None, :]
    return int(np.sum(ok & (objs[0][:, None] != objs[1][None, :])))


def localize(
    detections: Detections,
    scene: Any,
    K,
    *,
    orientation=None,
    config: LocalizeConfig = LocalizeConfig(),
) -> Localization:
    """Camera pose of one image from its detections and the ellipsoidal scene model.

    **Arguments:**
    - `detections`: ``jaxell.Detections`` (boxes, categories, optional ellipses (D, H)).
    - `scene`: ``jaxell.data.scene.SceneModel``.
    - `K (3, 3)`: intrinsics.
    - `orientation (3, 3)`: the world→camera rotation, if known (enables P1E for one
      detection).

    Invalid input raises ``ValueError`` naming the argument (before any work); a frame without
    a valid pose does not raise: ``ok = False`` with a ``reason``. The scene is re-centred on
    its objects before the kernels (float32 by default), so that geo-referenced coordinates
    give the float64 answer; ``t`` is returned in the scene's own frame.
    """
    scene = _check_scene(scene, config)
    _check_detections(detections, scene)
    dtype = np.dtype(config.dtype)
    K = _check_K(K)
    if orientation is not None:
        orientation = _checks.rotation("orientation", orientation)
        if orientation.shape != (3, 3):
            raise ValueError(f"orientation must be one 3x3 rotation, got {orientation.shape}")
    q, origin = _recentre(scene, dtype)
    return _to_world(_localize(detections, scene, K, orientation, config, dtype, q), origin)


def _localize(detections, scene, K, orientation, config, dtype, q=None) -> Localization:
    """``localize`` on validated input; ``q``: the ellipsoids the kernels use (default the
    scene's, not re-centred)."""
    if len(detections) == 0:
        return _failure(detections, None, "no detections")
    frame = prepare_frame(detections, scene, dtype, padded_count(len(detections), 3))
    solver, reason = _solver_for(int(frame.det_ok.sum()), orientation, scene)
    if solver is None:
        return _failure(detections, None, reason)
    q = _scene_arrays(scene, dtype) if q is None else q
    Kj = K.astype(dtype)
    native = solver == "p3p" and config.use_native()
    f = _compiled(solver, config.top_k, config.prescore, False, native=native)
    if solver == "p3p":
        hyp, n_hyp = select_hypotheses(
            frame.det_ok, frame.cand, frame.cand_ok, config.budget, config.seed, native=native
        )
        out = f(frame, hyp, q, Kj)
        return _finish(
            out, detections=detections, scene=scene, frame=frame, q=q, K=K, config=config,
            solver=solver, n_hypotheses=min(n_hyp, config.budget),
        )  # fmt: skip
    # P2E and P1E read detections 0 (and 1): move the usable ones first, and back after.
    order = np.concatenate([np.flatnonzero(frame.det_ok), np.flatnonzero(~frame.det_ok)])
    inv = np.argsort(order)
    moved = jax.tree.map(lambda x: np.asarray(x)[order], frame)
    if solver == "p2e":
        extra, n_hyp = np.asarray(scene.up, dtype), _count_p2e(moved)
    else:
        extra, n_hyp = np.asarray(orientation, dtype), int(moved.cand_ok[0].sum())
    R, t, cost, assign, iou = f(moved, q, Kj, extra)
    out = (R, t, cost, np.asarray(assign)[inv], np.asarray(iou)[inv])
    return _finish(
        out, detections=detections, scene=scene, frame=frame, q=q, K=K, config=config,
        solver=solver, n_hypotheses=n_hyp,
    )  # fmt: skip


def localize_batch(
    frames: list[Detections],
    scene: Any,
    K,
    *,
    config: LocalizeConfig = LocalizeConfig(),
    sharding=None,
) -> list[Localization]:
    """``localize`` for many frames with ≥ 3 usable detections each, in one batched call.

    Frames are padded to the largest detection count and the largest number of minimal sets,
    and ``vmap``-ed; pass a ``jax.sharding.NamedSharding`` over a leading frame axis to spread
    them over devices (the frame count must then divide by the number of devices).
    """
    scene = _check_scene(scene, config)
    if isinstance(frames, Detections) or not isinstance(frames, list | tuple) or not frames:
        raise ValueError("frames must be a non-empty list of Detections")
    for i, d in enumerate(frames):
        _check_detections(d, scene, f"frames[{i}]")
    dtype = np.dtype(config.dtype)
    K = _check_K(K)
    q, origin = _recentre(scene, dtype)
    Dp = padded_count(max(len(d) for d in frames), 3)
    prepared = [prepare_frame(d, scene, dtype, Dp) for d in frames]
    few = [i for i, p in enumerate(prepared) if p.det_ok.sum() < 3]
    if few:
        raise ValueError(
            f"localize_batch: every frame needs >= 3 usable detections (use localize); frames "
            f"{few[:5]} have fewer"
        )
    # An upper bound on each frame's sets sizes the batch (the padding is cheap: P3P only).
    totals = [_set_index(p.det_ok, p.cand_ok).total for p in prepared]
    size = _bucket(max(totals), config.budget)
    native = config.use_native()
    picked = [
        select_hypotheses(p.det_ok, p.cand, p.cand_ok, config.budget, config.seed, size, native)
        for p in prepared
    ]
    hyps, counts = [h for h, _ in picked], [n for _, n in picked]
    stack = lambda items: jax.tree.map(lambda *xs: np.stack(xs), *items)
    args = (stack(prepared), stack(hyps))
    if sharding is not None:
        args = jax.device_put(args, sharding)
    f = _compiled("p3p", config.top_k, config.prescore, True, sharding, native)
    outs = [np.asarray(o) for o in f(*args, q, K.astype(dtype))]
    return [
        _to_world(
            _finish(
                tuple(o[i] for o in outs),
                detections=det,
                scene=scene,
                frame=prepared[i],
                q=q,
                K=K,
                config=config,
                solver="p3p",
                n_hypotheses=min(counts[i], config.budget),
            ),
            origin,
        )  # fmt: skip
        for i, det in enumerate(frames)
    ]
