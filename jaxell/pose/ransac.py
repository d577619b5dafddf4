"""Object-based localisation: one jitted RANSAC over all association hypotheses.

The paper's pose computation (Sec. 3.4–3.5), with fixed padded shapes so that generating,
solving and scoring every hypothesis of a frame is one XLA computation (and a batch of frames
one more ``vmap``):

1. **Candidates.** A detection may be any instance of its category: detection ``d`` has up to
   ``M`` candidate objects ``cand[d, m]`` (the ``m``-th object of its category in scene order)
   and, for each, the ellipse ``E[d, m]`` predicted by that instance's network (or the box's
   inscribed ellipse).
2. **Hypotheses.** ≥ 3 detections: every detection triplet × every choice of candidates with
   three distinct objects (``C(D, 3) · M³`` slots, masked), P3P on ellipse centres ↔ ellipsoid
   centres (4 poses each). Exactly 2: every pair of distinct candidates, P2E (needs the scene's
   up axis). 1 with a known orientation: every candidate, P1E. Up to ``budget`` minimal sets
   are kept: all of them when fewer, else a uniform random subset (``top_k`` of random
   priorities over the valid slots).
3. **Score.** For each pose, every ellipsoid is projected; each detection is matched to a
   same-category projection, greedily (the globally best remaining pair first, each object at
   most once); the cost is ``Σ_d (1 − sim)``, an unmatched detection costing 1; poses whose
   minimal-set objects are not in front of the camera are rejected. ``sim`` is first the
   Bhattacharyya coefficient of the ellipses' Gaussians (closed form, from ``C* = P Q* Pᵀ``
   without eigen-decompositions), then the exact IoU on the ``top_k`` best poses, which decides.
4. Optionally the best pose is refined (``refine_pose``) on its inliers.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxell.detections import Detections
from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    det3,
    ellipse_from_box,
    ellipse_iou,
    inv3,
    project_ellipsoid,
    shape_matrix,
)
from jaxell.geometry import validation as _checks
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
]


@dataclasses.dataclass(frozen=True)
class LocalizeConfig:
    """Options of ``localize``.

    - `budget`: minimal sets per frame (exhaustive below, uniform random sampling above).
    - `top_k`: poses re-scored with the exact IoU after the Bhattacharyya pre-score; with
      ``prescore=False`` every pose is scored with the exact IoU (slow, for checking).
    - `refine`: refine the best pose on its inliers (matches with IoU ≥ `inlier_iou`, at least 3).
    - `dtype`: ``"float32"`` (fast) or ``"float64"``.
    """

    budget: int = 1024
    top_k: int = 16
    prescore: bool = True
    refine: bool = False
    inlier_iou: float = 0.5
    seed: int = 0
    dtype: str = "float32"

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


# ----------------------------------------------------------------------------- static tables


@functools.lru_cache(maxsize=64)
def _p3p_table(D: int, M: int) -> tuple[np.ndarray, np.ndarray]:
    """Detection triplets × candidate choices: ``(dets (S, 3), choices (S, 3))``."""
    trip = np.array(list(itertools.combinations(range(D), 3)), np.int32).reshape(-1, 3)
    ch = np.array(list(itertools.product(range(M), repeat=3)), np.int32).reshape(-1, 3)
    dets = np.repeat(trip, len(ch), axis=0)
    choices = np.tile(ch, (len(trip), 1))
    return dets, choices


@functools.lru_cache(maxsize=64)
def _pair_table(M: int) -> np.ndarray:
    return np.array(list(itertools.product(range(M), repeat=2)), np.int32).reshape(-1, 2)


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


def _prescore(R, t, E_c, E_S, cand, q: Ellipsoid, K):
    """Bhattacharyya coefficients ``(P, D, M)`` of every candidate's projection with its
    ellipse, and projection validity ``(P, O)``.

    Written elementwise (tuples of ``(P, O)`` arrays, no batched 3×3 products), which XLA fuses
    into a few loops: ``S = (K R) R_e diag(axes)``, ``g = (K R) c + K t`` and then the centred
    dual of ``gaussian_from_factors``, per pose and object.
    """
    KR = K @ R  # (P, 3, 3)
    Kt = jnp.einsum("ij,pj->pi", K, t)
    L = q.rotation * q.axes[:, None, :]  # (O, 3, 3)
    m = [[KR[:, i, k][:, None] for k in range(3)] for i in range(3)]  # (P, 1)
    Lx = [[L[None, :, k, j] for j in range(3)] for k in range(3)]  # (1, O)
    cx = [q.center[None, :, k] for k in range(3)]
    S = [
        [m[i][0] * Lx[0][j] + m[i][1] * Lx[1][j] + m[i][2] * Lx[2][j] for j in range(3)]
        for i in range(3)
    ]
    g = [m[i][0] * cx[0] + m[i][1] * cx[1] + m[i][2] * cx[2] + Kt[:, i][:, None] for i in range(3)]
    gz = g[2]
    front = gz * jnp.sign(det3(KR))[:, None] > 0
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
    # Gather each detection's candidates: (P, O) → (P, D, M).
    take = lambda x: jnp.take(x, cand, axis=1)
    px, py, pxx, pxy, pyy, pok = map(take, (mx + ox, my + oy, sxx, sxy, syy, ok))
    dx, dy = px - E_c[None, ..., 0], py - E_c[None, ..., 1]
    axx = 0.5 * (pxx + E_S[None, ..., 0, 0])
    axy = 0.5 * (pxy + E_S[None, ..., 0, 1])
    ayy = 0.5 * (pyy + E_S[None, ..., 1, 1])
    det_a = axx * ayy - axy * axy
    det_p = pxx * pyy - pxy * pxy
    det_e = E_S[None, ..., 0, 0] * E_S[None, ..., 1, 1] - E_S[None, ..., 0, 1] ** 2
    tiny = jnp.finfo(det_a.dtype).tiny
    maha = (ayy * dx * dx - 2.0 * axy * dx * dy + axx * dy * dy) / jnp.maximum(det_a, tiny)
    # exp(−D_B) = exp(−maha / 8) · (det_p det_e)^¼ / det_a^½
    bc = jnp.exp(-0.125 * maha) * jnp.sqrt(
        jnp.sqrt(jnp.maximum(det_p * det_e, 0.0)) / jnp.maximum(det_a, tiny)
    )
    return jnp.where(pok, bc, 0.0), ok


def _similarity_iou(R, t, E: Ellipse, cand, q: Ellipsoid, K):
    """Exact IoU ``(P, D, M)`` of each candidate's projection with its ellipse."""
    Pm = K @ jnp.concatenate([R, t[..., None]], -1)
    n_obj = q.center.shape[0]
    qb = jax.tree.map(lambda x: jnp.broadcast_to(x, (Pm.shape[0],) + x.shape), q)
    proj, ok = project_ellipsoid.kernel(
        qb, jnp.broadcast_to(Pm[:, None], (Pm.shape[0], n_obj, 3, 4))
    )
    pc = jax.tree.map(lambda x: jnp.take(x, cand, axis=1), proj)  # (P, D, M)
    okc = jnp.take(ok, cand, axis=1)
    Eb = jax.tree.map(lambda x: jnp.broadcast_to(x[None], (Pm.shape[0],) + x.shape), E)
    iou = ellipse_iou.kernel(pc, Eb)
    return jnp.where(okc, iou, 0.0)


def _score(R, t, pose_ok, minimal, E, det_ok, cand, cand_ok, q, K, top_k, prescore):
    """Best pose among ``R (P, 3, 3), t (P, 3)``; ``minimal (P, k)`` objects that must be in
    front. Returns R, t, cost, assignment (D,), IoU (D,) of the winner."""
    valid = det_ok[None, :, None] & cand_ok[None]
    n_det = jnp.sum(det_ok).astype(E.center.dtype)
    if prescore:
        # Ranking only: each detection takes its best candidate (objects may repeat); the
        # one-to-one greedy matching is applied to the exact IoU of the top_k below.
        sim, vis = _prescore(R, t, E.center, shape_matrix(E), cand, q, K)
        sim = jnp.where(valid, sim, 0.0)
        front = jnp.all(jnp.take_along_axis(vis, minimal, axis=1), axis=1)
        cost = n_det - jnp.sum(jnp.max(sim, axis=-1), axis=-1)
        cost = jnp.where(pose_ok & front, cost, jnp.inf)
        k = min(top_k, R.shape[0])
        _, idx = jax.lax.top_k(-cost.astype(jnp.float32), k)
        R, t, pose_ok, minimal = (
            R[idx],
            t[idx],
            pose_ok[idx] & jnp.isfinite(cost[idx]),
            minimal[idx],
        )
    iou = _similarity_iou(R, t, E, cand, q, K)
    assign, matched = _greedy(iou, cand, valid)
    Pm = K @ jnp.concatenate([R, t[..., None]], -1)
    qmin = jax.tree.map(lambda x: jnp.take(x, minimal, axis=0), q)
    _, vis_min = project_ellipsoid.kernel(
        qmin, jnp.broadcast_to(Pm[:, None], minimal.shape + (3, 4))
    )
    cost = n_det - jnp.sum(matched, axis=-1)
    cost = jnp.where(pose_ok & jnp.all(vis_min, -1), cost, jnp.inf)
    best = jnp.argmin(cost)
    return R[best], t[best], cost[best], assign[best], matched[best]


def _bearings(centers, K):
    h = jnp.concatenate([centers, jnp.ones_like(centers[..., :1])], -1)
    Kinv = inv3(K)
    v = jnp.einsum("ij,...j->...i", Kinv, h)
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def select_hypotheses(det_ok, cand, cand_ok, key, budget: int):
    """The P3P minimal sets of a frame: ``(dets (B, 3), choices (B, 3), objects (B, 3),
    ok (B,), n_valid)`` with ``B = min(budget, C(D, 3) M³)``; all valid ones when they fit,
    else a uniform random subset of them (jit-able; the loop benchmark uses the same sets)."""
    D, M = cand.shape
    dets_np, ch_np = _p3p_table(D, M)
    dets, ch = jnp.asarray(dets_np), jnp.asarray(ch_np)
    objs = cand[dets, ch]  # (S, 3)
    ok = jnp.all(det_ok[dets], -1) & jnp.all(cand_ok[dets, ch], -1)
    ok = ok & (objs[:, 0] != objs[:, 1]) & (objs[:, 0] != objs[:, 2]) & (objs[:, 1] != objs[:, 2])
    b = min(budget, len(dets_np))
    prio = jnp.where(ok, 1.0 + jax.random.uniform(key, ok.shape, jnp.float32), 0.0)
    _, sel = jax.lax.top_k(prio, b)
    return dets[sel], ch[sel], objs[sel], ok[sel], jnp.sum(ok)


def count_hypotheses(det_ok, cand, cand_ok) -> int:
    """Number of valid P3P minimal sets of a frame (host-side, NumPy)."""
    dets, ch = _p3p_table(*cand.shape)
    objs = cand[dets, ch]
    ok = det_ok[dets].all(-1) & cand_ok[dets, ch].all(-1)
    ok &= (objs[:, 0] != objs[:, 1]) & (objs[:, 0] != objs[:, 2]) & (objs[:, 1] != objs[:, 2])
    return int(ok.sum())


def _kernel_p3p(E, det_ok, cand, cand_ok, q, K, key, *, budget, top_k, prescore):
    d3, c3, o3, sel_ok, n_valid = select_hypotheses(det_ok, cand, cand_ok, key, budget)
    centers = E.center[d3, c3]  # (B, 3, 2)
    Rs, ts, v = p3p(_bearings(centers, K), q.center[o3])
    pose_ok = (v & sel_ok[:, None]).reshape(-1)
    minimal = jnp.repeat(o3, 4, axis=0)
    out = _score(
        Rs.reshape(-1, 3, 3),
        ts.reshape(-1, 3),
        pose_ok,
        minimal,
        E,
        det_ok,
        cand,
        cand_ok,
        q,
        K,
        top_k,
        prescore,
    )
    return out + (jnp.minimum(n_valid, d3.shape[0]),)


def _kernel_p2e(E, det_ok, cand, cand_ok, q, K, up, *, top_k, prescore):
    D, M = cand.shape
    pairs = jnp.asarray(_pair_table(M))  # (S, 2) choices for detections 0 and 1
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
    pose_ok = (v & ok[:, None]).reshape(-1)
    minimal = jnp.repeat(o2, H, axis=0)
    out = _score(
        Rs.reshape(-1, 3, 3),
        ts.reshape(-1, 3),
        pose_ok,
        minimal,
        E,
        det_ok,
        cand,
        cand_ok,
        q,
        K,
        top_k,
        prescore,
    )
    return out + (jnp.sum(ok),)


def _kernel_p1e(E, det_ok, cand, cand_ok, q, K, R_known, *, top_k, prescore):
    D, M = cand.shape
    objs = cand[0]
    qs = jax.tree.map(lambda x: x[objs], q)
    e = E[0]
    C, ok = position_from_ellipse.kernel(
        e, qs, jnp.broadcast_to(K, (M, 3, 3)), jnp.broadcast_to(R_known, (M, 3, 3))
    )
    Rs = jnp.broadcast_to(R_known, (M, 3, 3))
    ts = -jnp.einsum("mij,mj->mi", Rs, C)
    pose_ok = ok & cand_ok[0]
    out = _score(Rs, ts, pose_ok, objs[:, None], E, det_ok, cand, cand_ok, q, K, top_k, prescore)
    return out + (jnp.sum(cand_ok[0]),)


@functools.lru_cache(maxsize=64)
def _compiled(solver: str, budget: int, top_k: int, prescore: bool, batched: bool):
    if solver == "p3p":
        f = functools.partial(_kernel_p3p, budget=budget, top_k=top_k, prescore=prescore)
    elif solver == "p2e":
        f = functools.partial(_kernel_p2e, top_k=top_k, prescore=prescore)
    else:
        f = functools.partial(_kernel_p1e, top_k=top_k, prescore=prescore)
    if batched:
        # Frames are batched; the scene model, K and the extra argument are shared.
        f = jax.vmap(f, in_axes=(0, 0, 0, 0, None, None, 0))
    # The legacy XLA:CPU emitter is several times faster on this scalar-heavy code.
    return jax.jit(f, compiler_options={"xla_cpu_use_fusion_emitters": False})


# ----------------------------------------------------------------------------- host side


def _pad_to(n: int, minimum: int) -> int:
    """Padded size: the next multiple of 4 (compiled kernels are shared across frames)."""
    return max(minimum, -(-n // 4) * 4)


def prepare_frame(detections: Detections, scene: Any, dtype, n_det: int | None = None):
    """Padded kernel inputs of one frame: ``(E (Dp, M), det_ok (Dp,), cand (Dp, M),
    cand_ok (Dp, M))`` with NumPy arrays. ``scene``: a ``SceneModel``."""
    cats = np.asarray(scene.category_ids)
    per_cat = {int(c): np.flatnonzero(cats == c) for c in np.unique(cats)}
    M = max(len(v) for v in per_cat.values())
    D = len(detections)
    Dp = n_det if n_det is not None else D
    cand = np.zeros((Dp, M), np.int32)
    cand_ok = np.zeros((Dp, M), bool)
    det_ok = np.zeros(Dp, bool)
    for d in range(D):
        objs = per_cat.get(int(detections.categories[d]), np.zeros(0, int))
        cand[d, : len(objs)] = objs
        cand_ok[d, : len(objs)] = True
        det_ok[d] = len(objs) > 0
    center = np.zeros((Dp, M, 2))
    axes = np.ones((Dp, M, 2))
    angle = np.zeros((Dp, M))
    if detections.ellipses is None:
        ins = ellipse_from_box.kernel(jnp.asarray(detections.boxes))
        center[:D] = np.asarray(ins.center)[:, None]
        axes[:D] = np.asarray(ins.axes)[:, None]
        angle[:D] = np.asarray(ins.angle)[:, None]
    else:
        H = min(detections.ellipses.shape[1], M)
        center[:D, :H] = np.asarray(detections.ellipses.center)[:, :H]
        axes[:D, :H] = np.asarray(detections.ellipses.axes)[:, :H]
        angle[:D, :H] = np.asarray(detections.ellipses.angle)[:, :H]
    E = Ellipse(center.astype(dtype), axes.astype(dtype), angle.astype(dtype))
    return E, det_ok, cand, cand_ok


def _scene_arrays(scene, dtype):
    q = scene.ellipsoids
    return Ellipsoid(*(jnp.asarray(np.asarray(x), dtype) for x in (q.center, q.axes, q.rotation)))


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


def _finish(out, detections, scene, solver, K, config, E, cand, cand_ok, det_ok, q, dtype):
    R, t, cost, assign, iou, n_hyp = (np.asarray(x) for x in out)
    D = len(detections)
    ok = bool(np.isfinite(cost))
    if ok and config.refine:
        inl = (assign[:D] >= 0) & (iou[:D] >= config.inlier_iou)
        if inl.sum() >= 3:
            objs = assign[:D][inl]
            pick = np.asarray(
                [
                    np.flatnonzero(cand[d] == o)[0]
                    for d, o in zip(np.flatnonzero(inl), objs, strict=True)
                ]
            )
            e = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[np.flatnonzero(inl), pick]), E)
            qs = jax.tree.map(lambda x: x[jnp.asarray(objs)], q)
            Rr, tr, _, _ = _refine_jit(jnp.asarray(R), jnp.asarray(t), e, qs, jnp.asarray(K, dtype))
            R, t = np.asarray(Rr), np.asarray(tr)
            out2 = _score(
                jnp.asarray(R)[None],
                jnp.asarray(t)[None],
                jnp.ones(1, bool),
                jnp.asarray(objs[:1])[None],
                E,
                jnp.asarray(det_ok),
                jnp.asarray(cand),
                jnp.asarray(cand_ok),
                q,
                jnp.asarray(K, dtype),
                1,
                False,
            )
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
        n_hypotheses=int(n_hyp),
        ok=ok,
        reason=reason,
    )


_refine_jit = jax.jit(refine_pose)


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
    if not (a[0, 0] > 0 and a[1, 1] > 0 and np.allclose(a[2], [0, 0, 1]) and a[1, 0] == 0):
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
    """The scene moved so that its objects' mean centre is the origin, and that origin.

    The kernels run in ``dtype`` (float32 by default): a geo-referenced scene (UTM coordinates,
    1e5–1e6 m) would lose its centimetres there. Poses are computed in the centred frame and
    moved back in float64 (``t = t' − R o``). A scene whose extent, once centred, float32 (or
    float64) still cannot hold to 1 % of its smallest object is refused.
    """
    import dataclasses as dc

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
    moved = dc.replace(scene, ellipsoids=Ellipsoid(centred, q.axes, q.rotation))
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
    scene, origin = _recentre(scene, dtype)
    return _to_world(_localize(detections, scene, K, orientation, config, dtype), origin)


def _localize(detections, scene, K, orientation, config, dtype) -> Localization:
    if len(detections) == 0:
        return _failure(detections, None, "no detections")
    D = len(detections)
    Dp = _pad_to(D, 3)
    E, det_ok, cand, cand_ok = prepare_frame(detections, scene, dtype, Dp)
    solver, reason = _solver_for(int(det_ok.sum()), orientation, scene)
    if solver is None:
        return _failure(detections, None, reason)
    if solver != "p3p":
        # P2E and P1E read detections 0 (and 1): move the usable ones first.
        order = np.concatenate([np.flatnonzero(det_ok), np.flatnonzero(~det_ok)])
        E = jax.tree.map(lambda x: np.asarray(x)[order], E)
        det_ok, cand, cand_ok = det_ok[order], cand[order], cand_ok[order]
        inv = np.argsort(order)
    q = _scene_arrays(scene, dtype)
    Kj = jnp.asarray(K, dtype)
    budget = config.budget
    if solver == "p3p":
        # Compile for the hypotheses there are (a power of two), up to the budget.
        n = count_hypotheses(det_ok, cand, cand_ok)
        budget = min(config.budget, 1 << max(n - 1, 1).bit_length())
    f = _compiled(solver, budget, config.top_k, config.prescore, False)
    args = (
        jax.tree.map(jnp.asarray, E),
        jnp.asarray(det_ok),
        jnp.asarray(cand),
        jnp.asarray(cand_ok),
        q,
        Kj,
    )
    if solver == "p3p":
        extra = jax.random.key(config.seed)
    elif solver == "p2e":
        extra = jnp.asarray(scene.up, dtype)
    else:
        extra = jnp.asarray(orientation, dtype)
    out = f(*args, extra)
    if solver != "p3p":
        out = list(out)
        out[3] = jnp.asarray(np.asarray(out[3])[inv])
        out[4] = jnp.asarray(np.asarray(out[4])[inv])
        E = jax.tree.map(lambda x: np.asarray(x)[inv], E)
        det_ok, cand, cand_ok = det_ok[inv], cand[inv], cand_ok[inv]
    return _finish(out, detections, scene, solver, K, config, E, cand, cand_ok, det_ok, q, dtype)


def localize_batch(
    frames: list[Detections],
    scene: Any,
    K,
    *,
    config: LocalizeConfig = LocalizeConfig(),
    sharding=None,
) -> list[Localization]:
    """``localize`` for many frames with ≥ 3 usable detections each, in one batched call.

    Frames are padded to the largest detection count and ``vmap``-ed; pass a
    ``jax.sharding.NamedSharding`` over a leading frame axis to spread them over devices
    (the frame count must then divide by the number of devices).
    """
    scene = _check_scene(scene, config)
    if isinstance(frames, Detections) or not isinstance(frames, list | tuple) or not frames:
        raise ValueError("frames must be a non-empty list of Detections")
    for i, d in enumerate(frames):
        _check_detections(d, scene, f"frames[{i}]")
    dtype = np.dtype(config.dtype)
    K = _check_K(K)
    scene, origin = _recentre(scene, dtype)
    Dp = _pad_to(max(len(d) for d in frames), 3)
    prepared = [prepare_frame(d, scene, dtype, Dp) for d in frames]
    few = [i for i, p in enumerate(prepared) if p[1].sum() < 3]
    if few:
        raise ValueError(
            f"localize_batch: every frame needs >= 3 usable detections (use localize); frames "
            f"{few[:5]} have fewer"
        )
    stack = lambda i: jnp.asarray(np.stack([p[i] for p in prepared]))
    E = Ellipse(
        *(
            jnp.asarray(np.stack([getattr(p[0], f) for p in prepared]))
            for f in ("center", "axes", "angle")
        )
    )
    det_ok, cand, cand_ok = stack(1), stack(2), stack(3)
    # The same key as ``localize`` for every frame: batched and frame-by-frame results agree.
    keys = jnp.stack([jax.random.key(config.seed)] * len(frames))
    args = (E, det_ok, cand, cand_ok)
    if sharding is not None:
        args = jax.device_put(args, sharding)
        keys = jax.device_put(keys, sharding)
    q = _scene_arrays(scene, dtype)
    n = max(count_hypotheses(p[1], p[2], p[3]) for p in prepared)
    budget = min(config.budget, 1 << max(n - 1, 1).bit_length())
    f = _compiled("p3p", budget, config.top_k, config.prescore, True)
    outs = f(*args, q, jnp.asarray(K, dtype), keys)
    outs = [np.asarray(o) for o in outs]
    results = []
    for i, det in enumerate(frames):
        out_i = tuple(o[i] for o in outs)
        p = prepared[i]
        res = _finish(out_i, det, scene, "p3p", K, config, p[0], p[2], p[3], p[1], q, dtype)
        results.append(_to_world(res, origin))
    return results
