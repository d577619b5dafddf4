"""P3P: jaxell's batched solver against PoseLib (C++) and OpenCV on the same problems.

    python -m benchmarks.p3p [--problems 100000] [--json PATH]

Reported, in one run on the same ``--problems`` problems (``jaxell.testing.p3p_problems``):
jaxell's jitted ``p3p`` in float64 and float32 at batch sizes 1024 (the most minimal sets
``jaxell.pose.localize`` solves per frame, its default budget: the batch that matters to the
RANSAC) and 10⁴–10⁶ (µs per problem, compile time separate; 10⁶ reuses the problems ten
times), the best batch and batch 1024 side by side; the same for ``jaxell.pose.native``'s
``p3p_native`` (the same algorithm in C++ through XLA's FFI, what ``localize`` runs on a CPU,
threaded over XLA's intra-op pool) where it builds; ``poselib.p3p`` and ``cv2.solveP3P``
called per problem from Python, and PoseLib's native cost per RANSAC iteration:
``estimate_absolute_pose`` on 3 points with ``min_iterations = max_iterations`` (P3P plus a
3-point score, all in C++: the native floor). Also the fraction of problems whose true pose
is among the valid solutions (rotation error < 1e-6, relative translation error < 1e-6;
float32 at 1e-3).

``--stages`` adds where the time goes (float64, batch 10⁴): the solver's three stages timed
cumulatively, on every core of the process and pinned to one, with the number of XLA loop
fusions of each program.
"""

from __future__ import annotations

import importlib
import itertools
import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import best_time, load, machine, parser, table, write_json
from jaxell.pose import native, p3p
from jaxell.testing import p3p_problems

#: The most minimal sets one frame's RANSAC solves (``LocalizeConfig.budget``'s default).
RANSAC_BATCH = 1024

# The solver's module, for its stages (``jaxell.pose.p3p`` is also the function's name).
_solver = importlib.import_module("jaxell.pose.p3p")


def recovered(R, t, valid, R_true, t_true, tol):
    R, t, valid = map(np.asarray, (R, t, valid))
    rot = np.linalg.norm((R - R_true[:, None]).reshape(len(R), -1, 9), axis=-1)
    rel = np.linalg.norm(t - t_true[:, None], axis=-1) / np.linalg.norm(t_true, axis=-1)[:, None]
    return float(np.mean((valid & (rot < tol) & (rel < tol)).any(axis=1)))


def _stage_programs(n_cubic: int = 5, n_refine: int = 2) -> dict:
    """Prefixes of the solver (``jaxell.pose.p3p``'s stages), each a jittable function."""
    S = _solver

    def rays(b, p):
        return S._rays(*S._split(b, p), n_cubic)

    def depths(b, p):
        y, x = S._split(b, p)
        r, ok = S._barrier(S._rays(y, x, n_cubic))
        return [S._depths(y, x, ri, oi, n_refine) for ri, oi in zip(r, ok, strict=True)]

    return {
        "1 candidate rays (cubic, lines, quadratics)": rays,
        "1+2 + depths (scale, Gauss-Newton, validity)": depths,
        "1+2+3 + poses (full p3p, stacked output)": p3p,
    }


def stage_costs(y: np.ndarray, X: np.ndarray, repeats: int) -> list[dict]:
    """µs per problem of each solver prefix at batch ``len(y)``, float64, on every core of the
    process's affinity mask and pinned to one."""
    yb, Xb = jnp.asarray(y, jnp.float64), jnp.asarray(X, jnp.float64)
    rows = []
    cores = os.sched_getaffinity(0)
    for name, fn in _stage_programs().items():
        compiled = jax.jit(fn).lower(yb, Xb).compile()
        fusions = len(re.findall(r" fusion\(", compiled.as_text()))
        row = {"stage": name, "fusions": fusions}
        for label, mask in (("us_all_cores", cores), ("us_one_core", {min(cores)})):
            os.sched_setaffinity(0, mask)
            try:
                sec = best_time(lambda c=compiled: c(yb, Xb), repeats)
            finally:
                os.sched_setaffinity(0, cores)
            row[label] = sec / len(y) * 1e6
        rows.append(row)
    return rows


def main(argv=None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--problems", type=int, default=100_000)
    p.add_argument("--python-problems", type=int, default=3000, help="for the per-call peers")
    p.add_argument("--native-iterations", type=int, default=100_000)
    p.add_argument("--stages", action="store_true", help="also time the solver's stages")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(args.seed)
    y, X, R_true, t_true = p3p_problems(rng, args.problems)

    rows = []
    best, at_ransac = {}, {}
    solvers = [("jaxell p3p", p3p, "")]
    if native.available():
        # The same algorithm in C++ through XLA's FFI, threaded over the intra-op pool.
        solvers.append(("jaxell p3p_native", native.p3p_native, "native "))
    for (label, solve, key), dtype in itertools.product(solvers, (jnp.float64, jnp.float32)):
        name = jnp.dtype(dtype).name
        acc = None
        for batch in (RANSAC_BATCH, 10_000, 100_000, 1_000_000):
            reps = -(-batch // args.problems)
            yb = jnp.asarray(np.tile(y, (reps, 1, 1))[:batch], dtype)
            Xb = jnp.asarray(np.tile(X, (reps, 1, 1))[:batch], dtype)
            t0 = time.perf_counter()
            compiled = jax.jit(solve).lower(yb, Xb).compile()
            compile_s = time.perf_counter() - t0
            sec = best_time(lambda c=compiled, a=yb, b=Xb: c(a, b), args.repeats)
            us = sec / batch * 1e6
            if batch == args.problems:
                tol = 1e-6 if dtype == jnp.float64 else 1e-3
                acc = recovered(*compiled(yb, Xb), R_true, t_true, tol)
            rows.append(
                {
                    "method": f"{label} {name}",
                    "batch": batch,
                    "us_per_problem": us,
                    "compile_s": compile_s,
                    "recovered": acc if batch == args.problems else None,
                }
            )
            best[key + name] = min(best.get(key + name, np.inf), us)
            if batch == RANSAC_BATCH:
                at_ransac[key + name] = us

    import cv2
    import poselib

    n = min(args.python_problems, args.problems)
    t0 = time.perf_counter()
    hits = 0
    for i in range(n):
        sols = poselib.p3p(list(y[i]), list(X[i]))
        hits += any(np.abs(s.R - R_true[i]).max() < 1e-6 for s in sols)
    poselib_py = (time.perf_counter() - t0) / n * 1e6
    rows.append(
        {
            "method": "poselib.p3p (Python, per call)",
            "batch": 1,
            "us_per_problem": poselib_py,
            "recovered": hits / n,
        }
    )
    Kcv = np.eye(3)
    t0 = time.perf_counter()
    hits = 0
    for i in range(n):
        img = (y[i, :, :2] / y[i, :, 2:]).astype(np.float64)
        k, rvecs, tvecs = cv2.solveP3P(
            X[i].astype(np.float64), img, Kcv, None, flags=cv2.SOLVEPNP_P3P
        )
        hits += any(np.abs(cv2.Rodrigues(r)[0] - R_true[i]).max() < 1e-6 for r in rvecs[:k])
    opencv_py = (time.perf_counter() - t0) / n * 1e6
    rows.append(
        {
            "method": "cv2.solveP3P (Python, per call)",
            "batch": 1,
            "us_per_problem": opencv_py,
            "recovered": hits / n,
        }
    )

    # PoseLib's native RANSAC on 3 correspondences: P3P + scoring per iteration, in C++.
    f_px = 600.0
    cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": [f_px, f_px, 320.0, 240.0]}
    it = args.native_iterations
    times = []
    for i in range(5):
        x2d = y[i, :, :2] / y[i, :, 2:] * f_px + [320.0, 240.0]
        opts = {"min_iterations": it, "max_iterations": it, "max_reproj_error": 4.0}
        t0 = time.perf_counter()
        _, info = poselib.estimate_absolute_pose(x2d, X[i], cam, opts, {"max_iterations": 0})
        times.append((time.perf_counter() - t0) / info["iterations"] * 1e6)
    native_us = float(np.min(times))
    rows.append(
        {
            "method": "PoseLib native RANSAC iteration (C++)",
            "batch": it,
            "us_per_problem": native_us,
        }
    )

    for r in rows:
        r["ratio_native_over_this"] = native_us / r["us_per_problem"]
    print(
        f"P3P on {args.problems} problems; {machine()['processor']}, jax {jax.__version__}; "
        f"{load()}"
    )
    print(
        table(
            rows,
            [
                ("method", "method", "s"),
                ("batch", "batch", ",d"),
                ("us_per_problem", "µs/problem", ".3f"),
                ("ratio_native_over_this", "native µs / this", ".2f"),
                ("recovered", "true pose found", ".5f"),
                ("compile_s", "compile s", ".2f"),
            ],
        )
    )
    out = {
        "jaxell_f64_us": best["float64"],
        "jaxell_f32_us": best["float32"],
        "jaxell_f64_us_at_1024": at_ransac["float64"],
        "jaxell_f32_us_at_1024": at_ransac["float32"],
        "ratio_native_over_jaxell_f64_at_1024": native_us / at_ransac["float64"],
        "poselib_native_us": native_us,
        "poselib_python_us": poselib_py,
        "opencv_python_us": opencv_py,
        "ratio_native_over_jaxell_f64": native_us / best["float64"],
        "rows": rows,
        "machine": machine(),
    }
    for dt in ("float64", "float32"):
        if f"native {dt}" in best:
            out[f"jaxell_native_{dt[0]}{dt[5:]}_us"] = best[f"native {dt}"]
            out[f"jaxell_native_{dt[0]}{dt[5:]}_us_at_1024"] = at_ransac[f"native {dt}"]
    ratio = out["ratio_native_over_jaxell_f64"]
    print(
        f"jaxell float64 best: {best['float64']:.3f} µs/problem; PoseLib native "
        f"{native_us:.3f} µs/iteration; ratio native/jaxell = {ratio:.2f}"
    )
    print(
        f"at batch {RANSAC_BATCH} (a frame's RANSAC): jaxell float64 "
        f"{at_ransac['float64']:.3f} µs/problem, float32 {at_ransac['float32']:.3f}; "
        f"ratio native/jaxell float64 = {native_us / at_ransac['float64']:.2f}, float32 "
        f"{native_us / at_ransac['float32']:.2f}"
    )
    if "native float64" in at_ransac:
        print(
            f"jaxell p3p_native at batch {RANSAC_BATCH}: float64 "
            f"{at_ransac['native float64']:.3f} µs/problem, float32 "
            f"{at_ransac['native float32']:.3f}; ratio PoseLib native/this float64 = "
            f"{native_us / at_ransac['native float64']:.2f}, float32 "
            f"{native_us / at_ransac['native float32']:.2f} ({len(os.sched_getaffinity(0))} "
            f"cores: the native kernel uses XLA's intra-op pool, PoseLib one thread)"
        )
    if args.stages:
        stages = stage_costs(y[:10_000], X[:10_000], args.repeats)
        print("where the time goes (float64, batch 10,000; cumulative stages):")
        print(
            table(
                stages,
                [
                    ("stage", "stages", "s"),
                    ("us_all_cores", f"µs/problem, {len(os.sched_getaffinity(0))} cores", ".3f"),
                    ("us_one_core", "µs/problem, 1 core", ".3f"),
                    ("fusions", "XLA loop fusions", "d"),
                ],
            )
        )
        out["stages"] = stages
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
