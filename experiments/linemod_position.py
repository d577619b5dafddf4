"""Camera position from one object on LINEMOD (the paper's Tables 2–4): predicted vs inscribed.

    python -m experiments.linemod_position                    # synthetic LINEMOD-like default
    python -m experiments.linemod_position --data PATH/lm     # a real BOP LINEMOD dataset
    python -m experiments.linemod_position --objects all --preset paper

Per object: the frames are split ~50/50 into train and test; the object's ellipsoid is
reconstructed from the ellipses inscribed in the boxes of 3 well-spread training views; every
training image is labelled by projecting it; a regressor is trained (``--preset``); on the test
images the ellipse is predicted from the box crop and the camera position computed by P1E from
the true orientation perturbed by U(−2°, 2°) on each Euler angle. Baseline: the same with the
ellipse inscribed in the box. Writes ``results.json``, ``report.md``, ``position_error.png``
(cumulative curves) and ``crops_<object>.png`` (test crops, predicted ellipse in green, the
projected ellipsoid in red) to ``--out``. Resumable: finished objects and training runs are
reused.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic
from jaxell.metrics import POSITION_METRICS

#: Objects of the default run: chosen by measurement to finish in ≤ 15 min on a 2-core CPU
#: (3 objects took 5.1 min), spanning small (ape, duck), compact (cat), elongated with a handle
#: (driller, iron).
DEFAULT_OBJECTS = ("ape", "cat", "driller", "duck", "iron")
DEFAULT_DATA = Path("data/synth_linemod")
DEFAULT_IMAGES = 160
#: Ellipses compared: the regressor's, the box's inscribed one (the baseline), and the
#: projected ellipsoid (an oracle: what is left is the orientation noise's effect).
METHODS = ("predicted", "inscribed", "projected")
_LABELS = {
    "predicted": "predicted ellipse",
    "inscribed": "inscribed ellipse (baseline)",
    "projected": "projected ellipsoid (oracle)",
}
#: Bumped when the cached per-object entries change meaning.
CACHE_VERSION = 2


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.linemod_position", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--data", type=Path, help="BOP LINEMOD root (default: generate the synthetic one)"
    )
    p.add_argument(
        "--synthetic-root",
        type=Path,
        default=DEFAULT_DATA,
        help=f"where the synthetic dataset is generated and cached (default {DEFAULT_DATA})",
    )
    p.add_argument("--split", default="test", help="BOP split holding the object scenes")
    p.add_argument(
        "--objects",
        nargs="+",
        help=f"names or obj_ids, or 'all' (default {' '.join(DEFAULT_OBJECTS)})",
    )
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="synthetic images per object")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument(
        "--epochs", type=int, help="override the preset's epochs (lr halvings moved in proportion)"
    )
    p.add_argument("--batch-size", type=int, help="override the preset's batch size")
    p.add_argument("--out", type=Path, default=Path("results/linemod_position"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-deg", type=float, default=2.0, help="orientation noise per Euler angle")
    from jaxell.pipeline.distributed import add_arguments

    add_arguments(p)
    return p


def cached(out: Path, name: str) -> dict | None:
    """The finished entry of an object (``out/objects/<name>.json``), or None."""
    path = out / "objects" / f"{name}.json"
    if path.is_file():
        entry = json.loads(path.read_text())
        if entry.get("version") == CACHE_VERSION:
            return entry
    return None


def run_object(root: Path, split: str, obj_id: int, name: str, args, out: Path):
    """One object end to end: ``(entry, crops figure, the run to write or None)``."""
    from jaxell.data import read_rgb
    from jaxell.geometry import ellipse_from_box
    from jaxell.nn.train import training_config
    from jaxell.pipeline import (
        finite_or_none,
        labelled,
        model_sample,
        noisy_orientations,
        position_tables,
        predict_views,
        split_object,
        train_object,
    )
    from jaxell.viz import GREEN, RED, crop_grid

    t0 = time.perf_counter()
    try:
        obj = split_object(root, split, obj_id, args.seed)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    ellipsoid = obj.ellipsoid
    train_v, labels_tr = labelled(ellipsoid, obj.train)
    test_v, labels_te = labelled(ellipsoid, obj.test)
    cfg = training_config(
        args.preset, epochs=args.epochs, batch_size=args.batch_size, seed=args.seed
    )
    # A sixth of the training images validates (best checkpoint), as the reference does.
    net, result, _, pending = train_object(
        train_v, labels_tr, cfg, out / "runs" / name, seed=args.seed, progress=True
    )
    images = [read_rgb(v.image_path) for v in test_v]
    boxes = np.stack([v.box for v in test_v])
    pred = predict_views(test_v, net, images)
    R_noisy = noisy_orientations(test_v, [args.seed, obj_id], args.noise_deg)
    pts, diameter = model_sample(root, obj_id)
    # "projected": the projected ellipsoid itself (the training label), the floor that the
    # orientation noise alone leaves.
    ells = {"predicted": pred, "inscribed": ellipse_from_box(boxes), "projected": labels_te}
    res, per = position_tables(ells, ellipsoid, test_v, R_noisy, pts, diameter, labels_te)
    grid = crop_grid(images[:24], boxes[:24], [(labels_te[:24], RED), (pred[:24], GREEN)])
    entry = {
        "version": CACHE_VERSION,
        "obj_id": obj_id,
        "name": name,
        "train_images": len(train_v),
        "test_images": len(test_v),
        "diameter_m": diameter,
        "ellipsoid": {"center": ellipsoid.center.tolist(), "axes": ellipsoid.axes.tolist()},
        "best_val_iou": float(result.best_iou),
        "metrics": res,
        # Strict JSON: a frame where P1E found no position is null (an infinite error).
        "position_errors_m": {m: finite_or_none(r.position_error) for m, r in per.items()},
        "seconds": time.perf_counter() - t0,
    }
    return entry, grid, pending


def save_object(out: Path, entry: dict, grid: np.ndarray, pending) -> None:
    """Write an object's results (by the process that writes): its run if trained in memory,
    its crops figure and its entry (last: the entry marks the object finished)."""
    from jaxell.pipeline.training import write_pending
    from jaxell.viz import save_png

    if pending is not None:
        write_pending(pending)
    save_png(out / f"crops_{entry['name']}.png", grid)
    write_json_atomic(out / "objects" / f"{entry['name']}.json", entry)


def _errors(per_obj: dict, method: str) -> list:
    return [v for e in per_obj.values() for v in e["position_errors_m"][method]]


def _table(rows: dict, method: str) -> str:
    head = "| object | " + " | ".join(POSITION_METRICS) + " |"
    rule = "|---" * (len(POSITION_METRICS) + 1) + "|"
    lines = [head, rule]
    for name, m in rows.items():
        vals = [f"{m[method][k]:.3f}" for k in POSITION_METRICS]
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    for flag, v, lo in (("--images", args.images, 10), ("--epochs", args.epochs, 1),
                        ("--batch-size", args.batch_size, 1)):  # fmt: skip
        if v is not None and v < lo:
            p.error(f"{flag} must be >= {lo}, got {v}")
    if args.noise_deg < 0:
        p.error(f"--noise-deg must be >= 0, got {args.noise_deg}")
    from tqdm import tqdm

    from jaxell.pipeline import distributed as dist
    from jaxell.pipeline import linemod_dataset
    from jaxell.viz import cumulative_plot

    try:
        dist.from_arguments(args)  # before any JAX computation
    except ValueError as e:
        p.error(str(e))
    t0 = time.perf_counter()
    out = args.out
    if dist.is_writer():
        out.mkdir(parents=True, exist_ok=True)
        try:  # the synthetic dataset is rendered (or completed) by process 0 alone
            setup = linemod_dataset(
                args.data, args.objects, synthetic_root=args.synthetic_root,
                default=DEFAULT_OBJECTS, images=args.images, seed=args.seed, split=args.split,
            )  # fmt: skip
        except ValueError as e:
            setup = str(e)
    setup = dist.broadcast(setup if dist.is_writer() else None)
    if isinstance(setup, str):
        raise SystemExit(f"--data/--objects: {setup}")
    root, objects, synthetic = setup
    # Objects are jobs: process p runs the unfinished ones p, p + P, …; process 0 writes.
    done = dist.broadcast({n: e for _, n in objects if (e := cached(out, n)) is not None})
    todo = [(i, n) for i, n in objects if n not in done]
    mine = []
    for k in tqdm(dist.shard(len(todo)), desc="objects", unit="obj"):
        result = run_object(root, args.split, *todo[k], args, out)
        if dist.process_count() == 1:
            save_object(out, *result)  # as it finishes: a later run resumes after it
        mine.append(result)
    finished = dist.gather(mine, len(todo))
    if dist.process_count() > 1 and dist.is_writer():
        for result in finished:
            save_object(out, *result)
    dist.barrier("linemod_position.objects")
    if not dist.is_writer():
        return {}
    per_obj = {n: done[n] if n in done else finished[[m for _, m in todo].index(n)][0]
               for _, n in objects}  # fmt: skip
    metrics = {n: e["metrics"] for n, e in per_obj.items()}
    mean = {
        m: {k: float(np.mean([metrics[n][m][k] for n in metrics])) for k in POSITION_METRICS}
        for m in METHODS
    }
    curves = {
        m: 100 * np.array([np.inf if v is None else v for v in _errors(per_obj, m)])
        for m in METHODS
    }
    finite = np.concatenate(list(curves.values()))
    cumulative_plot(
        {_LABELS[m]: c for m, c in curves.items()},
        out / "position_error.png",
        "camera position error (cm)",
        xmax=float(np.percentile(finite[np.isfinite(finite)], 95)),
        title=f"P1E with ±{args.noise_deg:g}° orientation noise, test images of all objects",
    )
    seconds = time.perf_counter() - t0
    results = {
        "objects": metrics,
        "mean": mean,
        "seconds": seconds,
        "preset": args.preset,
        "synthetic": synthetic,
    }
    write_json_atomic(out / "results.json", results)
    beats = all(
        metrics[n]["predicted"]["add_10"] >= metrics[n]["inscribed"]["add_10"] for n in metrics
    )
    report = [
        "# Camera position from one object (LINEMOD, the paper's Tables 2–4)",
        "",
        f"Data: {'synthetic LINEMOD-like (jaxell.data.synth)' if synthetic else root}; "
        f"preset `{args.preset}`; "
        f"orientation noise U(−{args.noise_deg:g}°, {args.noise_deg:g}°) per Euler angle; "
        f"{seconds / 60:.1f} min.",
        "",
        "## Predicted ellipses (3D-aware regressor)",
        "",
        _table(metrics, "predicted"),
        "",
        "## Inscribed ellipses (baseline)",
        "",
        _table(metrics, "inscribed"),
        "",
        "## Projected ellipsoid (the label itself: the floor left by the orientation noise)",
        "",
        _table(metrics, "projected"),
        "",
        "## Mean over objects",
        "",
        "| method | " + " | ".join(POSITION_METRICS) + " |",
        "|---" * (len(POSITION_METRICS) + 1) + "|",
        *(
            f"| {m} | " + " | ".join(f"{mean[m][k]:.3f}" for k in POSITION_METRICS) + " |"
            for m in mean
        ),
        "",
        f"Predicted beats inscribed in ADD-10 % on every object: {'yes' if beats else 'no'}.",
        "",
        "![cumulative position error](position_error.png)",
        "",
        *(f"![{n}](crops_{n}.png)" for n in per_obj),
        "",
    ]
    write_text_atomic(out / "report.md", "\n".join(report))
    print("\n".join(report[6 : -3 - len(per_obj)]))
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


if __name__ == "__main__":
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache()  # compiled programs reused by the next run (jaxell.cache)
    main()
