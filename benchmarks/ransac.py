"""The JAX-batched RANSAC benchmark: ``jaxell.pose.localize`` against a loop implementation.

    python -m benchmarks.ransac [--frames 40] [--loop-frames 8] [--json PATH]

Frames come from ``jaxell.testing.localization_frames``: room scenes of 5, 10 and 20 ellipsoids
(repeated categories), cameras 5–8 m away, detections = projected ellipses with 1–3 px noise,
10 % missed, 1–2 false positives per frame; the predicted ellipse of every candidate instance is
the detected one.

Compared on the same frames and the same minimal sets (``select_hypotheses``):

(a) jaxell ``localize``: one jitted call per frame (frame by frame), and ``localize_batch``
    (all frames of a scene in one call); compile time listed separately.
(b) a straightforward loop implementation of the same algorithm, the reference code's design:
    Python loops over hypotheses, ``cv2.solveP3P`` per minimal set, the projection of every
    ellipsoid in NumPy, IoU per same-category pair with shapely polygons (64 vertices), greedy
    matching; run on the first ``--loop-frames`` frames (it takes seconds per frame).

Reported per scene: hypotheses per frame, ms per frame, hypotheses/s, speedup of (a) over (b),
the fraction of frames where both pick the same association (detection → object), and the
median rotation and position errors of both.
"""

from __future__ import annotations

import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import shapely

from benchmarks._common import machine, parser, table, write_json
from jaxell.geometry import Ellipsoid, ellipsoid_to_dual
from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose.ransac import (
    LocalizeConfig,
    _pad_to,
    localize,
    localize_batch,
    prepare_frame,
    select_hypotheses,
)
from jaxell.testing import CAMERA_K, localization_frames


class _Scene:
    """The fields of ``SceneModel`` that localisation reads."""

    def __init__(self, centers, axes, rots, cats):
        self.ellipsoids = Ellipsoid(centers, axes, rots)
        self.category_ids = cats
        self.object_ids = np.arange(len(cats))
        self.category_id_to_label = {}
        self.up = np.array([0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- the loop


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
    """The reference design: loops over hypotheses, cv2.solveP3P, shapely IoU, greedy."""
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


def main(argv=None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--loop-frames", type=int, default=8)
    p.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--budget", type=int, default=1024)
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    config = LocalizeConfig(budget=args.budget, dtype=args.dtype, seed=args.seed)
    K = CAMERA_K
    rows = []
    for n_obj in args.sizes:
        rng = np.random.default_rng(args.seed + n_obj)
        arrays, frames = localization_frames(rng, n_obj, args.frames)
        scene = _Scene(*arrays)
        dets = [f["detections"] for f in frames]
        # Warm up every padded size the frames use, then time frame by frame.
        t0 = time.perf_counter()
        first = localize(dets[0], scene, K, config=config)
        compile_s = time.perf_counter() - t0
        for d in dets:
            localize(d, scene, K, config=config)
        t0 = time.perf_counter()
        res = [localize(d, scene, K, config=config) for d in dets]
        jax_ms = (time.perf_counter() - t0) / len(dets) * 1e3
        localize_batch(dets, scene, K, config=config)  # compile
        t0 = time.perf_counter()
        res_b = localize_batch(dets, scene, K, config=config)
        batch_ms = (time.perf_counter() - t0) / len(dets) * 1e3
        assert all(a.ok == b.ok for a, b in zip(res, res_b, strict=True))
        hyp = np.mean([r.n_hypotheses for r in res])
        rot = [float(rotation_error_deg(r.R, f["R"])) for r, f in zip(res, frames, strict=True)]
        pos = [
            float(position_error(r.R, r.t, f["R"], f["t"]))
            for r, f in zip(res, frames, strict=True)
        ]

        # The loop implementation on the same minimal sets.
        duals = np.asarray(ellipsoid_to_dual(Ellipsoid(*(np.asarray(a) for a in arrays[:3]))))
        loop_ms, same, lrot, lpos = [], [], [], []
        for f, r in list(zip(frames, res, strict=True))[: args.loop_frames]:
            det = f["detections"]
            Dp = _pad_to(len(det), 3)
            E, det_ok, cand, cand_ok = prepare_frame(det, scene, np.float64, Dp)
            budget = min(config.budget, 1 << max(int(r.n_hypotheses) - 1, 1).bit_length())
            d3, c3, o3, ok, _ = select_hypotheses(
                jnp.asarray(det_ok),
                jnp.asarray(cand),
                jnp.asarray(cand_ok),
                jax.random.key(config.seed),
                budget,
            )
            hyps = [
                h
                for h, k in zip(
                    zip(*map(np.asarray, (d3, c3, o3)), strict=True), np.asarray(ok), strict=True
                )
                if k
            ]
            Enp = (np.asarray(E.center), np.asarray(E.axes), np.asarray(E.angle))
            t0 = time.perf_counter()
            cost, R, t, assign = loop_localize(
                Enp, det_ok, cand, cand_ok, duals, arrays[0], K, hyps
            )
            loop_ms.append((time.perf_counter() - t0) * 1e3)
            ids = (
                np.where(assign[: len(det)] >= 0, assign[: len(det)], -1)
                if assign is not None
                else None
            )
            same.append(ids is not None and np.array_equal(ids, r.inliers))
            if R is not None:
                lrot.append(float(rotation_error_deg(R, f["R"])))
                lpos.append(float(position_error(R, t, f["R"], f["t"])))
        loop = float(np.mean(loop_ms))
        rows.append(
            {
                "objects": n_obj,
                "detections": float(np.mean([len(d) for d in dets])),
                "hypotheses_per_frame": float(hyp),
                "jaxell_ms_per_frame": jax_ms,
                "jaxell_batch_ms_per_frame": batch_ms,
                "loop_ms_per_frame": loop,
                "speedup": loop / jax_ms,
                "hypotheses_per_s": hyp / jax_ms * 1e3,
                "same_association": float(np.mean(same)),
                "jaxell_median_rot_deg": float(np.median(rot)),
                "jaxell_median_pos_m": float(np.median(pos)),
                "loop_median_rot_deg": float(np.median(lrot)) if lrot else None,
                "loop_median_pos_m": float(np.median(lpos)) if lpos else None,
                "jaxell_ok": float(np.mean([r.ok for r in res])),
                "compile_s": compile_s,
                "loop_frames": len(loop_ms),
            }
        )
        del first
    print(
        f"localisation, {args.frames} frames per scene ({args.dtype}, budget {args.budget}); "
        f"loop on {args.loop_frames}; {machine()['processor']}, jax {jax.__version__}"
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
                ("loop_ms_per_frame", "loop ms/frame", ".0f"),
                ("speedup", "speedup", ".0f"),
                ("hypotheses_per_s", "hyp/s", ",.0f"),
                ("same_association", "same assoc.", ".2f"),
                ("jaxell_median_rot_deg", "jaxell rot °", ".2f"),
                ("jaxell_median_pos_m", "jaxell pos m", ".3f"),
                ("loop_median_rot_deg", "loop rot °", ".2f"),
                ("loop_median_pos_m", "loop pos m", ".3f"),
                ("compile_s", "compile s", ".1f"),
            ],
        )
    )
    out = {"scenes": rows, "machine": machine(), "dtype": args.dtype, "budget": args.budget}
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
