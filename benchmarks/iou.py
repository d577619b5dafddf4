"""Ellipse overlap: throughput and accuracy of jaxell's exact IoU, its surrogates and shapely.

    python -m benchmarks.iou [--pairs 100000] [--json PATH]

All methods run on the same pairs (an equal mix of ``jaxell.testing.PAIR_KINDS``: random,
disjoint, nested, nearly equal, tiny vs large, 50:1 eccentric, tangent). The reference IoU is
shapely on 2000-vertex polygons; shapely's own throughput is measured on 64- and 2000-vertex
polygons (building the polygons included, as a caller would). Surrogates are distances, not
IoUs: their accuracy is the Spearman rank correlation with the reference IoU over the
overlapping pairs.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from benchmarks._common import best_time, machine, parser, table, timed_compile, write_json
from jaxell.geometry import Ellipse, bhattacharyya, ellipse_iou, gaussian_wasserstein
from jaxell.testing import PAIR_KINDS, ellipse_pairs, polygon_iou


def make_pairs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    per = -(-n // len(PAIR_KINDS))
    parts = [ellipse_pairs(rng, per, k) for k in PAIR_KINDS]
    e1 = tuple(np.concatenate([p[0][i] for p in parts])[:n] for i in range(3))
    e2 = tuple(np.concatenate([p[1][i] for p in parts])[:n] for i in range(3))
    return e1, e2


def main(argv=None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=100_000, help="pairs for the jaxell timings")
    p.add_argument("--oracle-pairs", type=int, default=7_000, help="pairs checked against shapely")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    e1, e2 = make_pairs(args.pairs, args.seed)
    k = args.oracle_pairs
    # Subsample evenly across kinds for the oracle.
    idx = np.linspace(0, args.pairs - 1, k).astype(int)
    sub1 = tuple(x[idx] for x in e1)
    sub2 = tuple(x[idx] for x in e2)
    t0 = time.perf_counter()
    ref = polygon_iou(sub1, sub2, vertices=2000)
    oracle_s = time.perf_counter() - t0
    overlapping = ref > 0

    rows = []
    methods = [
        ("jaxell ellipse_iou", ellipse_iou.kernel, "iou"),
        ("jaxell gaussian_wasserstein", gaussian_wasserstein.kernel, "distance"),
        ("jaxell bhattacharyya", bhattacharyya.kernel, "distance"),
    ]
    for name, fn, kind in methods:
        for dtype in (jnp.float64, jnp.float32):
            E1, E2 = Ellipse.create(*e1, dtype=dtype), Ellipse.create(*e2, dtype=dtype)
            compiled, compile_s = timed_compile(fn, E1, E2)
            sec = best_time(lambda compiled=compiled, E1=E1, E2=E2: compiled(E1, E2), args.repeats)
            S1, S2 = Ellipse.create(*sub1, dtype=dtype), Ellipse.create(*sub2, dtype=dtype)
            val = np.asarray(jax.jit(fn)(S1, S2), np.float64)
            row = {
                "method": name,
                "dtype": jnp.dtype(dtype).name,
                "pairs_per_s": args.pairs / sec,
                "ns_per_pair": sec / args.pairs * 1e9,
                "compile_s": compile_s,
            }
            if kind == "iou":
                err = np.abs(val - ref)
                row.update(max_abs_err=float(err.max()), mean_abs_err=float(err.mean()))
            else:
                rho = scipy.stats.spearmanr(-val[overlapping], ref[overlapping]).statistic
                row.update(spearman=float(rho))
            rows.append(row)

    for vertices in (64, 2000):
        n = min(k, 20_000 // max(1, vertices // 64))
        a = tuple(x[:n] for x in sub1)
        b = tuple(x[:n] for x in sub2)
        t0 = time.perf_counter()
        val = polygon_iou(a, b, vertices=vertices)
        sec = time.perf_counter() - t0
        err = np.abs(val - ref[:n])
        rows.append(
            {
                "method": f"shapely {vertices}-gon",
                "dtype": "float64",
                "pairs_per_s": n / sec,
                "ns_per_pair": sec / n * 1e9,
                "max_abs_err": float(err.max()),
                "mean_abs_err": float(err.mean()),
            }
        )

    shapely_fast = next(r for r in rows if r["method"] == "shapely 64-gon")["pairs_per_s"]
    for r in rows:
        r["speedup_vs_shapely64"] = r["pairs_per_s"] / shapely_fast

    print(
        f"ellipse overlap on {args.pairs} pairs (accuracy on {k} pairs against shapely "
        f"2000-gons, {oracle_s:.1f} s); {machine()['processor']}, jax {jax.__version__}"
    )
    print(
        table(
            rows,
            [
                ("method", "method", "s"),
                ("dtype", "dtype", "s"),
                ("pairs_per_s", "pairs/s", ",.0f"),
                ("ns_per_pair", "ns/pair", ".0f"),
                ("speedup_vs_shapely64", "× shapely 64-gon", ".1f"),
                ("max_abs_err", "max |ΔIoU|", ".1e"),
                ("mean_abs_err", "mean |ΔIoU|", ".1e"),
                ("spearman", "Spearman ρ vs IoU", ".3f"),
                ("compile_s", "compile s", ".2f"),
            ],
        )
    )
    out = {"pairs": args.pairs, "oracle_pairs": k, "machine": machine(), "methods": rows}
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
