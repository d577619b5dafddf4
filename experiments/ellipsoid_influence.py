"""Does the choice of ellipsoid matter? One object, three ellipsoids, one regressor each.

    python -m experiments.ellipsoid_influence                 # synthetic LINEMOD-like cat
    python -m experiments.ellipsoid_influence --object driller --scale-pct 30
    python -m experiments.ellipsoid_influence --seeds 3        # intervals over seeds too

The paper's claim (Sec. 5.2): the ellipsoid is only a *convention* shared by the scene model
and the network; any reasonable ellipsoid works, as long as the network is trained to predict
its projections. Here the setting of ``experiments.linemod_position`` (P1E camera positions
from one object, orientation perturbed by U(−2°, 2°) per Euler angle) is run with three
ellipsoids of the same object (``jaxell.pipeline.deformed``):

- ``reconstructed``: from the ellipses inscribed in the boxes of 3 well-spread training views;
- ``scaled``: its semi-axes scaled anisotropically by (1 + p, 1 − p, 1), p = ``--scale-pct``;
- ``scaled+rotated``: semi-axes × (1 − p, 1 + p, 1) and the ellipsoid turned by
  ``--rotate-deg`` about the diagonal of its axes (not a symmetry axis of it).

For each, every training image is labelled by projecting *that* ellipsoid, a regressor is
trained (``--preset``; ``--seeds N`` networks, training seeds ``seed … seed+N−1``, the first
in ``runs/<variant>``, the others in ``runs/<variant>-seed<k>``), and the test positions are
computed by P1E with that ellipsoid. The positions should barely differ between the rows.
The ellipse inscribed in the box is given for each ellipsoid as context (no training). Every
metric is ``{"mean", "lo", "hi"}``: its value and 95 % bootstrap interval over training
seeds × test frames (``jaxell.metrics``; None where a median is infinite); ``difference``
holds each deformed ellipsoid's predicted metrics minus the reconstructed one's, paired on the
same frames, and the report says in words which differences are within noise (the claim is
that all are). Default run, measured: the synthetic ``cat``
(160 images, the data of ``linemod_position``), three ``cpu`` trainings of 180 epochs: 9.7 min
on the 2-core CPU shared with other jobs (load 5–8), the data already rendered
(docs/results/ellipsoid_influence.md). Writes ``results.json``, ``report.md``,
``position_error.png`` and ``crops.png`` into ``--out``; resumable (finished variants and
training runs are reused).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic
from jaxell.metrics import POSITION_METRICS, difference_table

DEFAULT_OBJECT = "cat"
DEFAULT_DATA = Path("data/synth_linemod")
DEFAULT_IMAGES = 160
#: Bumped when the cached variant entries change meaning (2: per-frame values per seed).
CACHE_VERSION = 2
#: The differences the report puts in words (metric, name, higher is better).
_COMPARED = (("add_10", "ADD-10 %", True), ("proj_5", "proj-5 px", True),
             ("median_position_error_m", "median error", False))  # fmt: skip


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.ellipsoid_influence", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, help="BOP LINEMOD root (default: the synthetic one)")
    p.add_argument("--synthetic-data", type=Path, default=DEFAULT_DATA,
                   help="where the synthetic one goes")  # fmt: skip
    p.add_argument("--split", default="test")
    p.add_argument("--object", default=DEFAULT_OBJECT, help="name or obj_id")
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="synthetic images")
    p.add_argument("--scale-pct", type=float, default=20.0, help="anisotropic axis scaling, %%")
    p.add_argument("--rotate-deg", type=float, default=10.0, help="rotation of the third one")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--noise-deg", type=float, default=2.0, help="orientation noise per Euler angle")
    p.add_argument("--out", type=Path, default=Path("results/ellipsoid_influence"))
    p.add_argument("--seed", type=int, default=0, help="split, noise and first training seed")
    p.add_argument("--seeds", type=int, default=1, help="networks per ellipsoid (default 1)")
    return p


def _check(args):
    if not 0 <= args.scale_pct < 100:
        raise SystemExit(f"--scale-pct must be in [0, 100), got {args.scale_pct}")
    if not 0 <= args.rotate_deg <= 90:
        raise SystemExit(f"--rotate-deg must be in [0, 90], got {args.rotate_deg}")
    if args.epochs is not None and args.epochs < 1:
        raise SystemExit(f"--epochs must be >= 1, got {args.epochs}")
    if args.images < 20:
        raise SystemExit(f"--images must be >= 20, got {args.images}")
    if args.seeds < 1:
        raise SystemExit(f"--seeds must be >= 1, got {args.seeds}")


def run_variant(variant, base, q, args, out) -> dict:
    """Label, train (``args.seeds`` networks), predict and evaluate one ellipsoid ``q`` on the
    views of ``base`` (a ``PositionObject``); cached in ``out/variants`` (per-frame values of
    every method and seed)."""
    from jaxell import pipeline as pl

    slug, seeds = variant.replace("+", "_"), pl.training_seeds(args.seed, args.seeds)
    cache = out / "variants" / f"{slug}.json"
    key = {"version": CACHE_VERSION, "seeds": seeds, "args": pl.settings_key(args)}
    if (entry := pl.cached_entry(cache, key)) is not None:
        return entry
    t0 = time.perf_counter()
    try:
        o = pl.with_ellipsoid(base, q)
    except ValueError as e:
        raise SystemExit(f"{variant}: {e}") from None
    configs = pl.seed_configs(args.preset, args.seed, args.seeds, epochs=args.epochs)
    got = pl.seed_positions(o, configs, out / "runs", slug)  # inscribed: one run, no seed
    pred = got.predicted[0]  # the first seed's ellipses are kept
    entry = {**key, "variant": variant,
             "ellipsoid": pl.ellipsoid_json(q), "best_val_iou": [n.best_iou for n in got.networks],
             "frames": got.frames, "predicted": {k: np.asarray(getattr(pred, k)).tolist()
                                                 for k in ("center", "axes", "angle")},
             "seconds": time.perf_counter() - t0}  # fmt: skip
    write_json_atomic(cache, entry)
    return entry


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    _check(args)
    t0 = time.perf_counter()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    from jaxell import pipeline as pl
    from jaxell.data import read_rgb
    from jaxell.viz import BLUE, GREEN, RED, crop_grid, save_png

    try:
        root, ((obj_id, name),), synthetic = pl.linemod_dataset(
            args.data, [str(args.object)], synthetic_root=args.synthetic_data, default=(),
            images=args.images, seed=args.seed, split=args.split,
        )  # fmt: skip
        base = pl.position_object(
            root,
            args.split,
            obj_id,
            args.seed,
            args.noise_deg,
            limit=args.images if synthetic else None,
            every_view=True,
        )
    except ValueError as e:
        raise SystemExit(f"--object: {e}") from None
    rows = {}
    for v in tqdm(pl.ELLIPSOID_VARIANTS, desc="ellipsoids", unit="ellipsoid"):
        q = pl.deformed(base.ellipsoid, v, args.scale_pct, args.rotate_deg)
        rows[v] = run_variant(v, base, q, args, out)
    errors = {f"{v}: predicted": pl.position_result_json(e["frames"]["predicted"])[0]
              .position_error for v, e in rows.items()}  # fmt: skip
    title = f"{name}: P1E, three ellipsoids, one regressor each"
    pl.position_error_figure(errors, out / "position_error.png", title)
    # Crops: the three ellipsoids' projections (red, green, blue) on the first test images.
    test_v = base.test[:12]
    drawn = [(pl.project_labels(pl.ellipsoid_from_json(rows[v]["ellipsoid"]), test_v)[0], color)
             for v, color in zip(rows, (RED, GREEN, BLUE), strict=True)]  # fmt: skip
    images = [read_rgb(v.image_path) for v in test_v]
    save_png(out / "crops.png", crop_grid(images, base.boxes[:12], drawn, size=112))

    seconds = time.perf_counter() - t0
    # One bootstrap seed for every variant and method: the same frames (paired).
    got = {v: pl.method_intervals(e["frames"], base.diameter, obj_id) for v, e in rows.items()}
    metrics = {v: {m: pl.interval_table(g) for m, g in got[v].items()} for v in got}
    ref = pl.ELLIPSOID_VARIANTS[0]
    difference = {f"{v}-{ref}": difference_table(got[v]["predicted"], got[ref]["predicted"])
                  for v in rows if v != ref and ref in rows}  # fmt: skip
    est = lambda v, m: metrics[v]["predicted"][m]["mean"]  # None: an infinite median
    failures = lambda e: {m: sum(x is None for r in runs for x in r["position_error_m"])
                          for m, runs in e["frames"].items()}  # fmt: skip
    results = {
        "object": name, "obj_id": obj_id, "train_images": len(base.train),
        "test_images": len(base.test), "scale_pct": args.scale_pct, "rotate_deg": args.rotate_deg,
        "variants": {v: {"ellipsoid": e["ellipsoid"], "best_val_iou": e["best_val_iou"],
                         "metrics": metrics[v], "p1e_failures": failures(e)}
                     for v, e in rows.items()},
        "difference": difference,
        # Of the estimates (None where a median is infinite for some ellipsoid).
        "spread": {m: (float(max(est(v, m) for v in metrics) - min(est(v, m) for v in metrics))
                       if all(est(v, m) is not None for v in metrics) else None)
                   for m in POSITION_METRICS},
        "seeds": args.seeds, "preset": args.preset, "synthetic": synthetic, "seconds": seconds,
    }  # fmt: skip
    write_json_atomic(out / "results.json", results)
    report = _report(results, args)
    write_text_atomic(out / "report.md", report)
    print(report)
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


def _report(r, args) -> str:
    from jaxell.metrics import interval_scope, interval_text
    from jaxell.pipeline import validation_text, verdict_line

    def table(method):
        lines = ["| ellipsoid | axes (m) | val IoU | " + " | ".join(POSITION_METRICS)
                 + " | P1E failed |", "|---" * (len(POSITION_METRICS) + 4) + "|"]  # fmt: skip
        seeds = r["seeds"] if method == "predicted" else 1
        for v, e in r["variants"].items():
            ax = ", ".join(f"{a:.3f}" for a in e["ellipsoid"]["axes"])
            vals = " | ".join(interval_text(e["metrics"][method][k]) for k in POSITION_METRICS)
            iou = validation_text(e["best_val_iou"]) if method == "predicted" else "–"
            fails = f"{e['p1e_failures'][method]}/{seeds * r['test_images']}"
            lines.append(f"| {v} | {ax} | {iou} | {vals} | {fails} |")
        return lines

    spread = " | ".join("∞" if v is None else f"{v:.3f}" for v in r["spread"].values())
    words = [verdict_line(pair.replace("-", " − "), d, _COMPARED, *pair.split("-"))
             for pair, d in r["difference"].items()]  # fmt: skip
    return "\n".join([
        "# Influence of the ellipsoid (one object, three ellipsoids, one regressor each)",
        "",
        f"Object `{r['object']}` ({'synthetic LINEMOD-like' if r['synthetic'] else 'BOP'}), "
        f"{r['train_images']} training / {r['test_images']} test images; axes scaled by "
        f"±{r['scale_pct']:g} %, third ellipsoid turned by {r['rotate_deg']:g}°; P1E with "
        f"U(−{args.noise_deg:g}°, {args.noise_deg:g}°) orientation noise; preset "
        f"`{r['preset']}`, {r['seeds']} network(s) per ellipsoid; {r['seconds'] / 60:.1f} min. "
        f"Every cell: value [95 % bootstrap interval over {interval_scope(r['seeds'])}].",
        "",
        "## Predicted ellipses (a regressor trained for each ellipsoid)",
        "",
        *table("predicted"),
        f"| spread (max − min) | | | {spread} | |",
        "",
        "Each deformed ellipsoid − the reconstructed one, predicted ellipses (paired, the same "
        "frames; a tie when the interval holds 0):",
        "",
        *words,
        "",
        "A frame where P1E finds no position counts as an infinite error (so a median is "
        "infinite when more than half fail).",
        "",
        "## Inscribed ellipses (the same box for every ellipsoid; no training)",
        "",
        *table("inscribed"),
        "",
        "![cumulative position error](position_error.png)",
        "",
        "Test crops with the projections of the three ellipsoids (red: reconstructed, green: "
        "scaled, blue: scaled+rotated):",
        "",
        "![crops](crops.png)",
        "",
    ])  # fmt: skip


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
