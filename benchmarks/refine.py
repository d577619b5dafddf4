"""Pose refinement: the two residuals of ``jaxell.pose.refine_pose`` on the same frames.

    python -m benchmarks.refine [--frames 200] [--noise 2] [--json PATH]

Frames: 5 ellipsoids (10–50 cm) in a 2 m × 2 m × 1 m volume, seen from 3–5 m by a 640×480
camera (f = 600 px) whose view holds all five; detections are the exact projections with
Gaussian noise of ``--noise`` px on centres and semi-axes (and the matching angle noise); the
starting pose is the true one turned by exactly 5° and moved by exactly 10 cm. Reported:
median rotation and position errors before and after, success rate of the solver, steps, and
the time per frame of the batched, jitted refinement (compile time separate).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import machine, parser, table, write_json
from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose.refine import RESIDUALS, refine_pose
from jaxell.testing import CAMERA_K as K
from jaxell.testing import refinement_frames


def main(argv=None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--noise", type=float, default=2.0, help="ellipse noise, pixels")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(args.seed)
    ell, q, R, t, R0, t0 = refinement_frames(rng, args.frames, noise_px=args.noise)
    Kb = jnp.broadcast_to(jnp.asarray(K), (args.frames, 3, 3))
    before_rot = np.asarray(rotation_error_deg(R0, R))
    before_pos = np.asarray(position_error(R0, t0, R, t))
    rows = [
        {
            "method": "start (5°, 10 cm)",
            "median_rot_deg": float(np.median(before_rot)),
            "median_pos_m": float(np.median(before_pos)),
        }
    ]
    for residual in RESIDUALS:
        f = jax.jit(lambda *a, residual=residual: refine_pose(*a, residual=residual))
        t_c = time.perf_counter()
        compiled = f.lower(R0, t0, ell, q, Kb).compile()
        compile_s = time.perf_counter() - t_c
        jax.block_until_ready(compiled(R0, t0, ell, q, Kb))
        t_r = time.perf_counter()
        Rr, tr, code, steps = jax.block_until_ready(compiled(R0, t0, ell, q, Kb))
        sec = time.perf_counter() - t_r
        rot = np.asarray(rotation_error_deg(Rr, R))
        pos = np.asarray(position_error(Rr, tr, R, t))
        rows.append(
            {
                "method": f"refine_pose residual={residual}",
                "median_rot_deg": float(np.median(rot)),
                "median_pos_m": float(np.median(pos)),
                "p90_rot_deg": float(np.percentile(rot, 90)),
                "p90_pos_m": float(np.percentile(pos, 90)),
                "success": float(np.mean(np.asarray(code) == 0)),
                "mean_steps": float(np.mean(np.asarray(steps))),
                "ms_per_frame": sec / args.frames * 1e3,
                "compile_s": compile_s,
            }
        )
    print(
        f"pose refinement on {args.frames} frames, 5 objects, {args.noise:g} px ellipse noise; "
        f"{machine()['processor']}, jax {jax.__version__}"
    )
    print(
        table(
            rows,
            [
                ("method", "method", "s"),
                ("median_rot_deg", "median rot °", ".3f"),
                ("median_pos_m", "median pos m", ".4f"),
                ("p90_rot_deg", "p90 rot °", ".3f"),
                ("p90_pos_m", "p90 pos m", ".4f"),
                ("success", "solver success", ".2f"),
                ("mean_steps", "steps", ".1f"),
                ("ms_per_frame", "ms/frame", ".2f"),
                ("compile_s", "compile s", ".1f"),
            ],
        )
    )
    out = {"frames": args.frames, "noise_px": args.noise, "machine": machine(), "rows": rows}
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
