"""Does the choice of ellipsoid matter? One object, three ellipsoids, one regressor each.

    python -m experiments.ellipsoid_influence                 # synthetic LINEMOD-like cat
    python -m experiments.ellipsoid_influence --object driller --scale-pct 30
    python -m experiments.ellipsoid_influence --seeds 3        # intervals over seeds too

The paper's claim (Sec. 5.2): the ellipsoid is only a *convention* shared by the scene model
and the network; any reasonable ellipsoid works, as long as the network is trained to predict
its projections. Here the setting of ``experiments.linemod_position`` (P1E camera positions
from one object, orientation perturbed by U(−2°, 2°) per Euler angle) is run with three
ellipsoids of the same object:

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
(160 images, the data of ``linemod_position``), three ``cpu`` trainings of 150 epochs: 5.8 min
on the 2-core CPU shared with other jobs, rendering included
(docs/results/ellipsoid_influence.md). Writes ``results.json``, ``report.md``,
``position_error.png`` and ``crops.png`` into ``--out``; resumable (finished variants and
training runs are reused).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic
from jaxell.metrics import POSITION_METRICS

DEFAULT_OBJECT = "cat"
DEFAULT_DATA = Path("data/synth_linemod")
DEFAULT_IMAGES = 160
VARIANTS = ("reconstructed", "scaled", "scaled+rotated")
#: Bumped when the cached variant entries change meaning (2: per-frame values per seed).
CACHE_VERSION = 2
#: The differences the report puts in words (metric, name, higher is better).
_COMPARED = (
    ("add_10", "ADD-10 %", True),
    ("proj_5", "proj-5 px", True),
    ("median_position_error_m", "median error", False),
)


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.ellipsoid_influence", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, help="BOP LINEMOD root (default: the synthetic one)")
    p.add_argument(
        "--synthetic-data", type=Path, default=DEFAULT_DATA, help="where the synthetic one goes"
    )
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


def deformed(q, variant: str, pct: float, deg: float):
    """The ellipsoid ``q`` (unbatched) of a variant: see the module docstring."""
    from jaxell.geometry import Ellipsoid, axis_angle

    p = pct / 100
    c, a, R = (np.asarray(x, np.float64) for x in (q.center, q.axes, q.rotation))
    if variant == "reconstructed":
        return Ellipsoid(c, a, R)
    if variant == "scaled":
        return Ellipsoid(c, a * np.array([1 + p, 1 - p, 1.0]), R)
    if variant == "scaled+rotated":
        turn = axis_angle(R.sum(axis=1), np.radians(deg))
        return Ellipsoid(c, a * np.array([1 - p, 1 + p, 1.0]), turn @ R)
    raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def run_variant(variant, q, train_v, test_v, R_noisy, pts, args, out) -> dict:
    """Label, train (``args.seeds`` networks), predict and evaluate one ellipsoid; cached in
    ``out/variants`` (per-frame values of every method and seed)."""
    from jaxell.geometry import ellipse_from_box
    from jaxell.nn.train import training_config
    from jaxell.pipeline import (
        evaluate_positions,
        position_frames_json,
        predict_views,
        project_labels,
        train_object,
    )

    slug = variant.replace("+", "_")
    seeds = [args.seed + k for k in range(args.seeds)]
    cache = out / "variants" / f"{slug}.json"
    if cache.is_file():
        entry = json.loads(cache.read_text())
        if entry.get("version") == CACHE_VERSION and entry.get("seeds") == seeds:
            return entry
    t0 = time.perf_counter()
    labels_tr, ok_tr = project_labels(q, train_v)
    labels_te, ok_te = project_labels(q, test_v)
    if not (ok_tr.all() and ok_te.all()):
        raise SystemExit(f"{variant}: the ellipsoid is not in front of every camera")

    def frames(ell):
        return position_frames_json(evaluate_positions(ell, q, test_v, R_noisy, pts, labels_te))

    # The inscribed ellipse does not depend on the training seed: one run.
    per = {
        "predicted": [],
        "inscribed": [frames(ellipse_from_box(np.stack([v.box for v in test_v])))],
    }
    best_iou = []
    for k, seed in enumerate(seeds):
        cfg = training_config(args.preset, epochs=args.epochs, seed=seed)
        run = out / "runs" / (slug if k == 0 else f"{slug}-seed{seed}")
        net, result, *_ = train_object(train_v, labels_tr, cfg, run, seed=args.seed)
        p = predict_views(test_v, net)
        per["predicted"].append(frames(p))
        best_iou.append(float(result.best_iou))
        if k == 0:
            pred = p  # the first seed's ellipses are kept
    entry = {
        "version": CACHE_VERSION,
        "seeds": seeds,
        "variant": variant,
        "ellipsoid": {
            "center": np.asarray(q.center).tolist(),
            "axes": np.asarray(q.axes).tolist(),
            "rotation": np.asarray(q.rotation).tolist(),
        },
        "best_val_iou": best_iou,
        "frames": per,
        "predicted": {
            k: np.asarray(getattr(pred, k)).tolist() for k in ("center", "axes", "angle")
        },
        "seconds": time.perf_counter() - t0,
    }
    write_json_atomic(cache, entry)
    return entry


def _result(entry: dict, method: str):
    """The ``PositionResult (S·N,)`` of ``method`` in a cached entry, and the seed count."""
    from jaxell.pipeline import position_result_json

    return position_result_json(entry["frames"][method])


def intervals(rows: dict, diameter: float, obj_id: int) -> tuple[dict, dict]:
    """``(metrics, difference)``: ``metrics[variant][method][metric]`` and
    ``difference["<variant>-reconstructed"][metric]`` (predicted ellipses, paired on the same
    frames), each ``{"mean", "lo", "hi"}`` (95 % bootstrap over seeds × frames; None where a
    median is infinite)."""
    from jaxell.metrics import paired_difference, position_frames, strict, with_interval

    got = {}
    for v, e in rows.items():
        for m in e["frames"]:
            r, S = _result(e, m)
            for k, (x, stat) in position_frames(r, diameter).items():
                # One bootstrap seed for every variant and method: the same frames (paired).
                got[v, m, k] = with_interval(x.reshape(S, -1), stat, seed=obj_id)
    metrics = {v: {m: {k: strict(got[v, m, k][0]) for k in POSITION_METRICS} for m in e["frames"]}
               for v, e in rows.items()}  # fmt: skip
    base = VARIANTS[0]
    difference = {
        f"{v}-{base}": {
            k: strict(paired_difference(got[v, "predicted", k], got[base, "predicted", k]))
            for k in POSITION_METRICS
        }
        for v in rows
        if v != base and base in rows
    }
    return metrics, difference


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    _check(args)
    t0 = time.perf_counter()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    from jaxell.pipeline import linemod_dataset, model_sample, noisy_orientations, split_object

    try:
        root, ((obj_id, name),), synthetic = linemod_dataset(
            args.data, [str(args.object)], synthetic_root=args.synthetic_data, default=(),
            images=args.images, seed=args.seed, split=args.split,
        )  # fmt: skip
        obj = split_object(
            root, args.split, obj_id, args.seed, limit=args.images if synthetic else None
        )
    except ValueError as e:
        raise SystemExit(f"--object: {e}") from None
    train_v, test_v, q0 = obj.train, obj.test, obj.ellipsoid
    R_noisy = noisy_orientations(test_v, [args.seed, obj_id], args.noise_deg)
    pts, diameter = model_sample(root, obj_id)

    from tqdm import tqdm

    rows = {}
    for v in tqdm(VARIANTS, desc="ellipsoids", unit="ellipsoid"):
        q = deformed(q0, v, args.scale_pct, args.rotate_deg)
        rows[v] = run_variant(v, q, train_v, test_v, R_noisy, pts, args, out)

    from jaxell.data import read_rgb
    from jaxell.geometry import Ellipsoid
    from jaxell.pipeline import project_labels
    from jaxell.viz import BLUE, GREEN, RED, crop_grid, cumulative_plot, save_png

    curves = {}
    for v, e in rows.items():
        curves[f"{v}: predicted"] = 100 * _result(e, "predicted")[0].position_error
    finite = np.concatenate(list(curves.values()))
    cumulative_plot(
        curves,
        out / "position_error.png",
        "camera position error (cm)",
        xmax=float(np.percentile(finite[np.isfinite(finite)], 95)),
        title=f"{name}: P1E, three ellipsoids, one regressor each",
    )
    # Crops: the three ellipsoids' projections (red, green, blue) on the first test images.
    k = min(12, len(test_v))
    images = [read_rgb(v.image_path) for v in test_v[:k]]
    boxes = np.stack([v.box for v in test_v[:k]])
    drawn = []
    for v, color in zip(VARIANTS, (RED, GREEN, BLUE), strict=True):
        q = Ellipsoid(
            *(np.asarray(rows[v]["ellipsoid"][f]) for f in ("center", "axes", "rotation"))
        )
        drawn.append((project_labels(q, test_v[:k])[0], color))
    save_png(out / "crops.png", crop_grid(images, boxes, drawn, size=112))

    seconds = time.perf_counter() - t0
    metrics, difference = intervals(rows, diameter, obj_id)
    est = lambda v, m: metrics[v]["predicted"][m]["mean"]  # None: an infinite median
    results = {
        "object": name,
        "obj_id": obj_id,
        "train_images": len(train_v),
        "test_images": len(test_v),
        "scale_pct": args.scale_pct,
        "rotate_deg": args.rotate_deg,
        "variants": {v: {**{k: e[k] for k in ("ellipsoid", "best_val_iou")},
                         "metrics": metrics[v],
                         "p1e_failures": {m: sum(x is None for r in runs
                                                 for x in r["position_error_m"])
                                          for m, runs in e["frames"].items()}}
                     for v, e in rows.items()},
        "difference": difference,
        # Of the estimates (None where a median is infinite for some ellipsoid).
        "spread": {m: (float(max(est(v, m) for v in metrics) - min(est(v, m) for v in metrics))
                       if all(est(v, m) is not None for v in metrics) else None)
                   for m in POSITION_METRICS},
        "seeds": args.seeds,
        "preset": args.preset,
        "synthetic": synthetic,
        "seconds": seconds,
    }  # fmt: skip
    write_json_atomic(out / "results.json", results)
    report = _report(results, args)
    write_text_atomic(out / "report.md", report)
    print(report)
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


def _report(r, args) -> str:
    head = "| ellipsoid | axes (m) | val IoU | " + " | ".join(POSITION_METRICS) + " | P1E failed |"
    rule = "|---" * (len(POSITION_METRICS) + 4) + "|"

    from jaxell.metrics import interval_scope, verdict

    num = lambda v: "∞" if v is None else f"{v:.3f}"
    cell = lambda d: f"{num(d['mean'])} [{num(d['lo'])}, {num(d['hi'])}]"

    def table(method):
        lines = [head, rule]
        seeds = r["seeds"] if method == "predicted" else 1
        for v, e in r["variants"].items():
            ax = ", ".join(f"{a:.3f}" for a in e["ellipsoid"]["axes"])
            vals = " | ".join(cell(e["metrics"][method][k]) for k in POSITION_METRICS)
            iou = f"{np.mean(e['best_val_iou']):.3f}" if method == "predicted" else "–"
            fails = f"{e['p1e_failures'][method]}/{seeds * r['test_images']}"
            lines.append(f"| {v} | {ax} | {iou} | {vals} | {fails} |")
        return lines

    spread = " | ".join(num(r["spread"][k]) for k in POSITION_METRICS)
    words = [f"- **{pair.replace('-', ' − ')}**: "
             + "; ".join(verdict(label, d[k], pair.split("-")[0], VARIANTS[0], higher)
                         for k, label, higher in _COMPARED) + "."
             for pair, d in r["difference"].items()]  # fmt: skip
    return "\n".join(
        [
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
            "Each deformed ellipsoid − the reconstructed one, predicted ellipses (paired, the "
            "same frames; a tie when the interval holds 0):",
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
        ]
    )


if __name__ == "__main__":
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache()  # compiled programs reused by the next run (jaxell.cache)
    main()
