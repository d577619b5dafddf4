"""The JAX-batched RANSAC benchmark: ``jaxell.pose.localize`` against the same algorithm in
NumPy + PoseLib + shapely (the fair peer), and against a loop of the reference design.

    python -m benchmarks.ransac [--frames 40] [--loop-frames 4] [--json PATH]

Frames come from ``jaxell.testing.localization_frames``: room scenes of 5, 10 and 20 ellipsoids
(repeated categories), cameras 5–8 m away, detections = projected ellipses with 1–3 px noise,
10 % missed, 1–2 false positives per frame; the predicted ellipse of every candidate instance is
the detected one.

Compared on the same frames and the same minimal sets (``select_hypotheses``):

(a) jaxell ``localize``: one jitted call per frame (frame by frame), and ``localize_batch``
    (all frames of a scene in one call); compile time listed separately.
(b) **the fair peer** (the headline ratio): jaxell's algorithm written as a user of the
    native tools would: PoseLib's C++ P3P (``poselib.p3p``, one call per minimal set), the
    Bhattacharyya pre-score of every pose and object in vectorised NumPy (the same closed form,
    the same dtype), the ``top_k`` best poses re-scored by IoU of 64-vertex shapely polygons
    (vectorised shapely over every candidate pair whose bounding boxes overlap) and the same
    greedy matching, vectorised over poses. Run on every frame.
(c) the reference design as a Python loop: every minimal set solved by ``cv2.solveP3P``, every
    pose scored by shapely 64-gon IoU on every detection–candidate pair (no pre-score), greedy
    matching; a transcription of the paper's procedure, not the authors' C++ code. Run on the
    first ``--loop-frames`` frames (seconds per frame).

jaxell and the fair peer are timed alternately, ``--repeats`` times over all frames, the best
pass of each reported. Reported per scene: hypotheses per frame, ms per frame, the speedups,
the fraction of frames where each peer picks jaxell's association (detection → object), and
the median rotation and position errors.
"""

from __future__ import annotations

import dataclasses
import os
import time

import cv2
import jax
import numpy as np
import poselib
import shapely

from benchmarks._common import machine, parser, table, write_json
from jaxell.data.scene import SceneModel
from jaxell.geometry import Ellipsoid, ellipsoid_to_dual
from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose.ransac import (
    LocalizeConfig,
    localize,
    localize_batch,
    padded_count,
    prepare_frame,
    select_hypotheses,
)
from jaxell.testing import CAMERA_K, localization_frames


def _Scene(centers, axes, rots, cats) -> SceneModel:
    """A scene model of the generated ellipsoids, object ids 0…n−1, up = +z."""
    labels = {int(c): str(int(c)) for c in np.unique(cats)}
    return SceneModel(
        Ellipsoid(centers, axes, rots), cats, np.arange(len(cats)), labels, np.array([0, 0, 1.0])
    )


# ----------------------------------------------------------------------------- the fair peer (b)


def _np_gaussians(R, t, centers, axes, rots, K):
    """Projected Gaussians of every ellipsoid under every pose, NumPy: mean ``(P, O, 2)``,
    shape matrix ``(P, O, 2, 2)`` (the projected ellipse is its level set 1) and validity
    ``(P, O)`` (in front, a real ellipse). The closed form of jaxell's prescore, vectorised."""
    KR = K @ R  # (P, 3, 3)
    Kt = t @ K.T  # (P, 3)
    L = rots * axes[:, None, :]  # (O, 3, 3)
    S = KR[:, None] @ L[None]  # (P, O, 3, 3)
    g = centers @ KR.transpose(0, 2, 1) + Kt[:, None]  # (P, O, 3)
    gz = g[..., 2]
    front = gz * np.sign(np.linalg.det(KR))[:, None] > 0
    m = g[..., :2] / np.where(gz != 0, gz, 1.0)[..., None]
    n01 = S[..., :2, :] - m[..., None] * S[..., 2:3, :]  # (P, O, 2, 3)
    n2 = S[..., 2, :]
    s = gz * gz - np.sum(n2 * n2, -1)
    ok = front & (s > 0)
    inv_s = 1.0 / np.where(ok, s, 1.0)
    o = -np.sum(n01 * n2[..., None, :], -1) * inv_s[..., None]  # (P, O, 2)
    sig = (n01 @ n01.transpose(0, 1, 3, 2)) * inv_s[..., None, None] + o[..., :, None] * o[
        ..., None, :
    ]
    ok &= sig[..., 0, 0] * sig[..., 1, 1] - sig[..., 0, 1] ** 2 > 0
    return m + o, sig, ok


def _np_bhattacharyya_coefficient(c1, S1, c2, S2):
    """``exp(−D_B)`` of two Gaussians (centres ``(..., 2)``, shape matrices ``(..., 2, 2)``)."""
    a = 0.5 * (S1 + S2)
    det_a = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] ** 2
    det1 = S1[..., 0, 0] * S1[..., 1, 1] - S1[..., 0, 1] ** 2
    det2 = S2[..., 0, 0] * S2[..., 1, 1] - S2[..., 0, 1] ** 2
    d = c1 - c2
    tiny = np.finfo(a.dtype).tiny
    maha = (
        a[..., 1, 1] * d[..., 0] ** 2 - 2 * a[..., 0, 1] * d[..., 0] * d[..., 1]
        + a[..., 0, 0] * d[..., 1] ** 2
    ) / np.maximum(det_a, tiny)  # fmt: skip
    return np.exp(-0.125 * maha) * np.sqrt(
        np.sqrt(np.maximum(det1 * det2, 0.0)) / np.maximum(det_a, tiny)
    )


def _np_greedy(sim, cand):
    """jaxell's greedy one-to-one matching, vectorised over poses: ``sim (P, D, M)`` ≥ 0."""
    P, D, M = sim.shape
    sim = sim.copy()
    assign = np.full((P, D), -1)
    matched = np.zeros((P, D), sim.dtype)
    flat_cand = cand.reshape(-1)
    rows = np.arange(P)
    for _ in range(D):
        k = np.argmax(sim.reshape(P, D * M), axis=-1)
        val = sim.reshape(P, D * M)[rows, k]
        take = val > 0
        if not take.any():
            break
        d, o = k // M, flat_cand[k]
        assign[rows[take], d[take]] = o[take]
        matched[rows[take], d[take]] = val[take]
        sim[rows[take], d[take]] = 0.0
        sim[(cand[None] == o[:, None, None]) & take[:, None, None]] = 0.0
    return assign, matched


def _polygons(center, S, n):
    """shapely polygons (``n`` vertices) of the ellipses ``{x : (x−c)ᵀ S⁻¹ (x−c) = 1}``."""
    # Any square root A of S maps the unit circle onto the ellipse: closed-form Cholesky.
    a = np.sqrt(S[:, 0, 0])
    b = S[:, 0, 1] / a
    c = np.sqrt(np.maximum(S[:, 1, 1] - b * b, 0.0))
    u = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    cu, su = np.cos(u), np.sin(u)
    x = center[:, 0, None] + a[:, None] * cu
    y = center[:, 1, None] + b[:, None] * cu + c[:, None] * su
    return shapely.polygons(np.stack([x, y], -1))


def fair_localize(E, det_ok, cand, cand_ok, scene_np, K, hypotheses, top_k, dtype, vertices=64):
    """jaxell's algorithm with NumPy, PoseLib's C++ P3P and vectorised shapely.

    The same minimal sets (``hypotheses``: ``(dets (B, 3), choices (B, 3), objects (B, 3))``,
    the valid ones of ``select_hypotheses``), P3P on ellipse centres ↔ ellipsoid centres
    (``poselib.p3p``, one call per minimal set), the Bhattacharyya pre-score of every pose
    (vectorised NumPy in ``dtype``), the ``top_k`` best poses re-scored by shapely polygon IoU
    (vectorised over all pairs, a bounding-box test first) and the same greedy matching.
    Returns ``(cost, R, t, assign (D,))``.
    """
    centers, axes, rots = scene_np
    d3, c3, o3 = hypotheses
    D, M = cand.shape
    # P3P, one native call per minimal set.
    img = E.center[d3, c3]  # (B, 3, 2)
    v = np.concatenate([img, np.ones(img.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    Rt, minimal = [], []
    for i in range(len(d3)):
        for pose in poselib.p3p(v[i], centers[o3[i]]):
            Rt.append(pose.Rt)
            minimal.append(o3[i])
    if not Rt:
        return np.inf, None, None, None
    Rt, minimal = np.asarray(Rt, dtype), np.asarray(minimal)
    finite = np.isfinite(Rt).all((1, 2))
    R, t, minimal = Rt[finite, :, :3], Rt[finite, :, 3], minimal[finite]
    if not len(R):
        return np.inf, None, None, None
    K_, cen, ax, rot = (np.asarray(x, dtype) for x in (K, centers, axes, rots))
    # Pre-score: each detection's best candidate by Bhattacharyya coefficient.
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # masked below
        mean, sig, vis = _np_gaussians(R, t, cen, ax, rot, K_)
    valid = det_ok[:, None] & cand_ok  # (D, M)
    e_c = E.center.astype(dtype)
    cth, sth = np.cos(E.angle).astype(dtype), np.sin(E.angle).astype(dtype)
    a2, b2 = (E.axes.astype(dtype) ** 2).transpose(2, 0, 1)
    e_s = np.stack(
        [
            np.stack([a2 * cth**2 + b2 * sth**2, (a2 - b2) * cth * sth], -1),
            np.stack([(a2 - b2) * cth * sth, a2 * sth**2 + b2 * cth**2], -1),
        ],
        -2,
    )  # (D, M, 2, 2)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        bc = _np_bhattacharyya_coefficient(mean[:, cand], sig[:, cand], e_c, e_s)
    bc = np.where(valid & vis[:, cand], bc, 0.0)
    n_det = det_ok.sum()
    cost = n_det - bc.max(-1).sum(-1)
    cost = np.where(np.take_along_axis(vis, minimal, 1).all(1), cost, np.inf)
    k = min(top_k, len(cost))
    top = np.argpartition(cost, k - 1)[:k]
    top = top[np.isfinite(cost[top])]
    if len(top) == 0:
        return np.inf, None, None, None
    # IoU of 64-gons for the top poses, on the pairs whose bounding boxes overlap; each
    # detection polygon and each (pose, object) projection polygon built once.
    mean, sig, vis = mean[top], sig[top], vis[top]
    pi, di, mi = np.nonzero(valid[None] & vis[:, cand])
    oi = cand[di, mi]
    half = lambda S: np.sqrt(np.stack([S[..., 0, 0], S[..., 1, 1]], -1))
    near = np.all(np.abs(mean[pi, oi] - e_c[di, mi]) < half(sig[pi, oi]) + half(e_s[di, mi]), -1)
    pi, di, mi, oi = pi[near], di[near], mi[near], oi[near]
    iou = np.zeros((len(top), D, M), dtype)
    if len(pi):
        det_poly = np.empty((D, M), object)
        det_poly[valid] = _polygons(e_c[valid], e_s[valid], vertices)
        O = len(centers)
        used, inv = np.unique(pi * O + oi, return_inverse=True)
        proj_poly = _polygons(mean[used // O, used % O], sig[used // O, used % O], vertices)
        p1, p2 = proj_poly[inv], det_poly[di, mi]
        inter = shapely.area(shapely.intersection(p1, p2))
        union = shapely.area(p1) + shapely.area(p2) - inter
        iou[pi, di, mi] = inter / union
    assign, matched = _np_greedy(iou, cand)
    cost = n_det - matched.sum(-1)
    best = int(np.argmin(cost))
    return float(cost[best]), R[top[best]], t[top[best]], assign[best]


# ----------------------------------------------------------------------------- the loop (c)


def _np_dual_to_ellipse(C):
    """Ellipse parameters ``(cx, cy, a, b, theta)`` of a dual conic, or None."""
    if abs(C[2, 2]) < 1e-300:
        return None
    C = C / -C[2, 2]
    c = -C[:2, 2]
    S = C[:2, :2] + np.outer(c, c)
    w, V = np.linalg.eigh(S)
    if w[0] <= 0:
        return None
    return c[0], c[1], np.sqrt(w[1]), np.sqrt(w[0]), np.arctan2(V[1, 1], V[0, 1])


def _polygon(e, n=64):
    cx, cy, a, b, th = e
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = a * np.cos(t), b * np.sin(t)
    c, s = np.cos(th), np.sin(th)
    return shapely.Polygon(np.stack([cx + c * x - s * y, cy + s * x + c * y], -1))


def _iou(p1, p2):
    inter = p1.intersection(p2).area
    return inter / (p1.area + p2.area - inter)


def loop_localize(E, det_ok, cand, cand_ok, duals, centers, K, hypotheses):
    """The reference design as a Python loop: cv2.solveP3P per minimal set, shapely IoU of
    every pose on every pair, greedy matching (no pre-score)."""
    D, M = cand.shape
    det_polys = {
        (d, m): _polygon((E[0][d, m, 0], E[0][d, m, 1], E[1][d, m, 0], E[1][d, m, 1], E[2][d, m]))
        for d in range(D)
        for m in range(M)
        if det_ok[d] and cand_ok[d, m]
    }
    best = (np.inf, None, None, None)
    for d3, c3, o3 in hypotheses:
        img = np.stack([E[0][d, m] for d, m in zip(d3, c3, strict=True)]).astype(np.float64)
        obj = centers[o3].astype(np.float64)
        n, rvecs, tvecs = cv2.solveP3P(obj, img, K, None, flags=cv2.SOLVEPNP_P3P)
        for r, tv in zip(rvecs[:n], tvecs[:n], strict=True):
            R = cv2.Rodrigues(r)[0]
            t = tv.ravel()
            P = K @ np.concatenate([R, t[:, None]], 1)
            proj = {}
            for o in range(len(centers)):
                depth = R[2] @ centers[o] + t[2]
                Cs = P @ duals[o] @ P.T
                proj[o] = _np_dual_to_ellipse(Cs) if (depth > 0 and Cs[2, 2] < 0) else None
            if any(proj[o] is None for o in o3):
                continue
            pairs = []
            for (d, m), poly in det_polys.items():
                o = cand[d, m]
                if proj[o] is not None:
                    pairs.append((_iou(poly, _polygon(proj[o])), d, o))
            pairs.sort(reverse=True)
            used_d, used_o, total = set(), set(), 0.0
            assign = -np.ones(D, int)
            ious = np.zeros(D)
            for s, d, o in pairs:
                if s > 0 and d not in used_d and o not in used_o:
                    used_d.add(d)
                    used_o.add(o)
                    assign[d], ious[d] = o, s
                    total += s
            cost = det_ok.sum() - total
            if cost < best[0]:
                best = (cost, R, t, assign)
    return best


# ----------------------------------------------------------------------------- main


def _peer_inputs(det, scene, config):
    """A frame's inputs for the peers (float64 NumPy) and jaxell's minimal sets for it."""
    E, det_ok, cand, cand_ok = prepare_frame(det, scene, np.float64, padded_count(len(det), 3))
    hyp, _ = select_hypotheses(det_ok, cand, cand_ok, config.budget, config.seed)
    hyps = (hyp.dets[hyp.ok], hyp.choices[hyp.ok], hyp.objects[hyp.ok])
    return E, det_ok, cand, cand_ok, hyps


def _ids(assign, n):
    return None if assign is None else np.where(assign[:n] >= 0, assign[:n], -1)


def _errors(poses, frames):
    """Median rotation (°) and position (m) errors of ``poses`` against the first frames."""
    pairs = [
        (R, t, f) for (R, t), f in zip(poses, frames[: len(poses)], strict=True) if R is not None
    ]
    if not pairs:
        return None, None
    rot = [float(rotation_error_deg(R, f["R"])) for R, _, f in pairs]
    pos = [float(position_error(R, t, f["R"], f["t"])) for R, t, f in pairs]
    return float(np.median(rot)), float(np.median(pos))


def main(argv=None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--loop-frames", type=int, default=4)
    p.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--budget", type=int, default=1024)
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.set_defaults(repeats=3)
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    config = LocalizeConfig(budget=args.budget, dtype=args.dtype, seed=args.seed)
    # The same RANSAC with every kernel in XLA (the JAX functions), timed in the same loop.
    config_xla = dataclasses.replace(config, kernels="xla")
    native = config.use_native()
    K = CAMERA_K
    rows = []
    for n_obj in args.sizes:
        rng = np.random.default_rng(args.seed + n_obj)
        arrays, frames = localization_frames(rng, n_obj, args.frames)
        scene = _Scene(*arrays)
        scene_np = tuple(np.asarray(a, np.float64) for a in arrays[:3])
        dets = [f["detections"] for f in frames]
        # Compile (the first frame) and warm up every padded size the frames use.
        t0 = time.perf_counter()
        localize(dets[0], scene, K, config=config)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        localize(dets[0], scene, K, config=config_xla)
        compile_xla_s = time.perf_counter() - t0
        res = [localize(d, scene, K, config=config) for d in dets]
        res_xla = [localize(d, scene, K, config=config_xla) for d in dets]
        peer_in = [_peer_inputs(d, scene, config) for d in dets]
        fair = lambda peer_in=peer_in, scene_np=scene_np: [
            fair_localize(*x[:4], scene_np, K, x[4], config.top_k, np.dtype(args.dtype))
            for x in peer_in
        ]
        fair_out = fair()  # warm-up (shapely, NumPy)
        jax_s, xla_s, fair_s = np.inf, np.inf, np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = [localize(d, scene, K, config=config) for d in dets]
            jax_s = min(jax_s, time.perf_counter() - t0)
            t0 = time.perf_counter()
            res_xla = [localize(d, scene, K, config=config_xla) for d in dets]
            xla_s = min(xla_s, time.perf_counter() - t0)
            t0 = time.perf_counter()
            fair_out = fair()
            fair_s = min(fair_s, time.perf_counter() - t0)
        jax_ms, fair_ms = jax_s / len(dets) * 1e3, fair_s / len(dets) * 1e3
        xla_ms = xla_s / len(dets) * 1e3
        localize_batch(dets, scene, K, config=config)  # compile
        t0 = time.perf_counter()
        res_b = localize_batch(dets, scene, K, config=config)
        batch_ms = (time.perf_counter() - t0) / len(dets) * 1e3
        assert all(a.ok == b.ok for a, b in zip(res, res_b, strict=True))
        hyp = np.mean([r.n_hypotheses for r in res])
        same_fair = [
            _ids(o[3], len(d)) is not None and np.array_equal(_ids(o[3], len(d)), r.inliers)
            for o, d, r in zip(fair_out, dets, res, strict=True)
        ]

        # The reference design's loop on the first frames.
        duals = np.asarray(ellipsoid_to_dual(Ellipsoid(*scene_np)))
        loop_ms, same, loop_poses = [], [], []
        for x, d, r in list(zip(peer_in, dets, res, strict=True))[: args.loop_frames]:
            E, det_ok, cand, cand_ok, hyps = x
            Enp = (E.center, E.axes, E.angle)
            t0 = time.perf_counter()
            cost, R, t, assign = loop_localize(
                Enp, det_ok, cand, cand_ok, duals, scene_np[0], K, list(zip(*hyps, strict=True))
            )
            loop_ms.append((time.perf_counter() - t0) * 1e3)
            ids = _ids(assign, len(d))
            same.append(ids is not None and np.array_equal(ids, r.inliers))
            loop_poses.append((R, t))
        loop = float(np.mean(loop_ms)) if loop_ms else None
        rot, pos = _errors([(r.R, r.t) for r in res], frames)
        frot, fpos = _errors([(o[1], o[2]) for o in fair_out], frames)
        lrot, lpos = _errors(loop_poses, frames)
        rows.append(
            {
                "objects": n_obj,
                "detections": float(np.mean([len(d) for d in dets])),
                "hypotheses_per_frame": float(hyp),
                "jaxell_ms_per_frame": jax_ms,
                "jaxell_batch_ms_per_frame": batch_ms,
                "fair_peer_ms_per_frame": fair_ms,
                "speedup_vs_fair_peer": fair_ms / jax_ms,
                "jaxell_xla_ms_per_frame": xla_ms,
                "speedup_xla_vs_fair_peer": fair_ms / xla_ms,
                "same_association_xla": float(
                    np.mean(
                        [
                            np.array_equal(a.inliers, b.inliers)
                            for a, b in zip(res, res_xla, strict=True)
                        ]
                    )
                ),
                "compile_xla_s": compile_xla_s,
                "same_association_fair": float(np.mean(same_fair)),
                "loop_ms_per_frame": loop,
                "speedup": loop / jax_ms if loop else None,
                "hypotheses_per_s": hyp / jax_ms * 1e3,
                "same_association": float(np.mean(same)) if same else None,
                "jaxell_median_rot_deg": rot,
                "jaxell_median_pos_m": pos,
                "fair_median_rot_deg": frot,
                "fair_median_pos_m": fpos,
                "loop_median_rot_deg": lrot,
                "loop_median_pos_m": lpos,
                "jaxell_ok": float(np.mean([r.ok for r in res])),
                "compile_s": compile_s,
                "loop_frames": len(loop_ms),
                "load1": os.getloadavg()[0],
            }
        )
    print(
        f"localisation, {args.frames} frames per scene ({args.dtype}, budget {args.budget}, "
        f"top_k {config.top_k}); jaxell kernels: {'native (C++ via XLA FFI)' if native else 'XLA'}"
        f", and XLA-only beside; fair peer on every frame, loop on {args.loop_frames}; "
        f"{machine()['processor']}, {len(os.sched_getaffinity(0))} cores, jax {jax.__version__}, "
        f"poselib {poselib.__version__}, shapely {shapely.__version__}"
    )
    print(
        table(
            rows,
            [
                ("objects", "objects", "d"),
                ("detections", "detections", ".1f"),
                ("hypotheses_per_frame", "hypotheses", ".0f"),
                ("jaxell_ms_per_frame", "jaxell ms/frame", ".1f"),
                ("jaxell_batch_ms_per_frame", "jaxell batched ms/frame", ".1f"),
                ("fair_peer_ms_per_frame", "fair peer ms/frame", ".1f"),
                ("speedup_vs_fair_peer", "× fair peer", ".1f"),
                ("jaxell_xla_ms_per_frame", "jaxell XLA-only ms/frame", ".1f"),
                ("speedup_xla_vs_fair_peer", "XLA-only × fair peer", ".1f"),
                ("same_association_fair", "same assoc. (fair)", ".3f"),
                ("loop_ms_per_frame", "reference-design loop ms/frame", ".0f"),
                ("speedup", "× loop", ".0f"),
                ("same_association", "same assoc. (loop)", ".2f"),
                ("compile_s", "compile s", ".1f"),
                ("compile_xla_s", "XLA-only compile s", ".1f"),
                ("load1", "load avg (1 min)", ".1f"),
            ],
        )
    )
    print("median errors against the true pose:")
    print(
        table(
            rows,
            [
                ("objects", "objects", "d"),
                ("jaxell_median_rot_deg", "jaxell rot °", ".2f"),
                ("jaxell_median_pos_m", "jaxell pos m", ".3f"),
                ("fair_median_rot_deg", "fair peer rot °", ".2f"),
                ("fair_median_pos_m", "fair peer pos m", ".3f"),
                ("loop_median_rot_deg", "loop rot °", ".2f"),
                ("loop_median_pos_m", "loop pos m", ".3f"),
            ],
        )
    )
    out = {
        "scenes": rows, "machine": machine(), "dtype": args.dtype, "budget": args.budget,
        "kernels": "native" if native else "xla",
    }  # fmt: skip
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
