"""Camera position from one object on LINEMOD (the paper's Tables 2–4): predicted vs inscribed.

    python -m experiments.linemod_position                    # synthetic LINEMOD-like default
    python -m experiments.linemod_position --seeds 3          # intervals over training seeds too
    python -m experiments.linemod_position --data PATH/lm     # a real BOP LINEMOD dataset
    python -m experiments.linemod_position --objects all --preset paper

Per object: the frames are split ~50/50 into train and test (the paper's protocol size by
default: 400 synthetic images, ~200 / ~200); the object's ellipsoid is reconstructed from the
ellipses inscribed in the boxes of 3 well-spread training views; every training image is
labelled by projecting it; one regressor per object is trained (``--preset``; ``--seeds N``
networks, training seeds ``seed … seed+N−1``, on the same split); on the test images the
ellipse is predicted from the box crop (averaged over ``--tta`` test-time views) and the camera
position computed by P1E from the true orientation perturbed by U(−2°, 2°) on each Euler angle.
Baseline: the same with the ellipse inscribed in the box. Every metric is reported with a 95 %
bootstrap interval over training seeds × test frames (``jaxell.metrics.bootstrap``), the mean
over objects too, and the difference predicted − inscribed with its paired interval: a
difference whose interval holds 0 is reported as a tie. Writes ``results.json``, ``report.md``,
``position_error.png`` (cumulative curves) and ``crops_<object>.png`` (test crops, predicted
ellipse in green, the projected ellipsoid in red) to ``--out``. Resumable: finished objects
and training runs are reused.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic

#: Objects of the default run: chosen by measurement to finish in ≤ 15 min on a 2-core CPU
#: (3 objects took 5.1 min), spanning small (ape, duck), compact (cat), elongated with a handle
#: (driller, iron).
DEFAULT_OBJECTS = ("ape", "cat", "driller", "duck", "iron")
DEFAULT_DATA = Path("data/synth_linemod")
#: The paper's protocol size (≈200 training and ≈200 test views per object). Measured on the 5
#: default objects (issue 12): 160 images (80 / 80) gave ADD-10 % 0.463–0.610 for the
#: configurations that reached 0.706–0.765 with 400 (see docs/results.md).
DEFAULT_IMAGES = 400
#: Test-time views per box (``jaxell.nn.predict.predict_ellipses``): +0.03–0.07 ADD-10 % over
#: one view on the default run, for ~1 s per object.
DEFAULT_TTA = 9
#: Ellipses compared: the regressor's, the box's inscribed one (the baseline), and the
#: projected ellipsoid (an oracle: what is left is the orientation noise's effect).
METHODS = ("predicted", "inscribed", "projected")
#: Per method: its curve's label and the title of its table in the report.
_NAMES = {
    "predicted": ("predicted ellipse", "Predicted ellipses (3D-aware regressor)"),
    "inscribed": ("inscribed ellipse (baseline)", "Inscribed ellipses (baseline)"),
    "projected": ("projected ellipsoid (oracle)", "Projected ellipsoid (the label itself: the "
                  "floor left by the orientation noise)"),
}  # fmt: skip
#: Bumped when the cached per-object entries change meaning.
CACHE_VERSION = 3
#: The paper's predicted ellipses on real LINEMOD (VGG-19, 256-px crops, ≈200 training / ≈200
#: test images per object, the same P1E with U(−2°, 2°) noise): ADD-10 % and proj-5 px, as
#: fractions, from its LINEMOD tables ("Camera position estimation"), by object name. Printed
#: beside ours for the objects both have: real images against synthetic ones, so a guide to the
#: level, not a paired comparison.
PAPER = {
    "ape": (0.7051, 1.0), "camera": (0.9124, 1.0), "can": (0.9309, 1.0), "cat": (0.7604, 1.0),
    "driller": (0.8571, 0.9631), "duck": (0.6682, 1.0), "eggbox": (0.8848, 1.0),
    "glue": (0.7051, 1.0), "holepuncher": (0.8664, 1.0), "iron": (0.9171, 0.9816),
    "lamp": (0.9677, 0.9908), "phone": (0.9263, 0.9954),
}  # fmt: skip


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.linemod_position", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path,
                   help="BOP LINEMOD root (default: generate the synthetic one)")  # fmt: skip
    p.add_argument("--synthetic-root", type=Path, default=DEFAULT_DATA,
                   help=f"where the synthetic dataset is generated and cached (default "
                   f"{DEFAULT_DATA})")  # fmt: skip
    p.add_argument("--split", default="test", help="BOP split holding the object scenes")
    p.add_argument("--objects", nargs="+", help="names or obj_ids, or 'all' (default "
                   f"{' '.join(DEFAULT_OBJECTS)})")  # fmt: skip
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="synthetic images per object")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--epochs", type=int, help="override the preset's epochs (lr halvings "
                   "moved in proportion)")  # fmt: skip
    p.add_argument("--batch-size", type=int, help="override the preset's batch size")
    p.add_argument("--out", type=Path, default=Path("results/linemod_position"))
    p.add_argument("--seed", type=int, default=0, help="split, noise and first training seed")
    p.add_argument("--seeds", type=int, default=1,
                   help="networks per object (training seeds; default 1)")  # fmt: skip
    p.add_argument("--tta", type=int, default=DEFAULT_TTA,
                   help=f"test-time views (default {DEFAULT_TTA})")  # fmt: skip
    p.add_argument("--conv-norm", choices=["none", "batch"], help="override the preset's")
    p.add_argument("--form", help="override the preset's loss (jaxell.nn.losses.LOSS_FORMS)")
    p.add_argument("--lr-decay", choices=["halve", "cosine"], help="override the preset's")
    p.add_argument("--select", choices=["val", "last"], help="override the preset's network: "
                   "the best epoch on a held-out sixth of the training views, or the last epoch "
                   "with every view training")  # fmt: skip
    p.add_argument("--noise-deg", type=float, default=2.0, help="orientation noise per Euler angle")
    from jaxell.pipeline.distributed import add_arguments

    add_arguments(p)
    return p


def _config(args, seed: int):
    from jaxell.nn.train import training_config

    over = {k: v for k, v in (("form", args.form), ("lr_decay", args.lr_decay),
                              ("select", args.select)) if v is not None}  # fmt: skip
    model = {"conv_norm": args.conv_norm} if args.conv_norm else None
    return training_config(args.preset, epochs=args.epochs, batch_size=args.batch_size, seed=seed,
                           model=model, **over)  # fmt: skip


def _settings(args) -> dict:
    """What a cached object entry holds for (a changed setting recomputes the object)."""
    from jaxell.pipeline import settings_key, training_seeds

    seeds = training_seeds(args.seed, args.seeds)
    return {"seeds": seeds, "tta": args.tta, "noise_deg": args.noise_deg,
            "config": _config(args, seeds[0]).to_json(),
            "args": settings_key(args, ignore=("objects",))}  # fmt: skip


def run_object(root: Path, split: str, obj_id: int, name: str, args, out: Path):
    """One object end to end, ``args.seeds`` networks: ``(entry, crops figure, the runs to
    write)`` (``save_object`` writes them; the entry holds the per-frame errors of every method
    and seed and the settings they hold for)."""
    from jaxell.data import read_rgb
    from jaxell.pipeline import position_object, seed_positions
    from jaxell.viz import GREEN, RED, crop_grid

    settings, t0 = _settings(args), time.perf_counter()
    try:
        o = position_object(root, split, obj_id, args.seed, args.noise_deg)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    images = [read_rgb(v.image_path) for v in o.test]
    # The cpu preset's network is the last epoch's, every training view fitting (``--select
    # val``: the reference's best epoch on a held-out sixth of them); the first seed's run
    # keeps the folder other experiments reuse (runs/<object>). Neither
    # baseline depends on the training seed.
    configs = [_config(args, seed) for seed in settings["seeds"]]
    got = seed_positions(o, configs, out / "runs", name, tta=args.tta, images=images,
                         baselines=("inscribed", "projected"), progress=True)  # fmt: skip
    grid = crop_grid(images[:24], o.boxes[:24],
                     [(o.test_labels[:24], RED), (got.predicted[0][:24], GREEN)])  # fmt: skip
    q = {"center": o.ellipsoid.center.tolist(), "axes": o.ellipsoid.axes.tolist()}
    entry = {"version": CACHE_VERSION, "settings": settings, "obj_id": obj_id, "name": name,
             "train_images": len(o.train), "test_images": len(o.test), "diameter_m": o.diameter,
             "ellipsoid": q, "best_val_iou": [n.best_iou for n in got.networks],
             # Strict JSON: a frame where P1E found no position is null (an infinite error).
             "frames": got.frames, "seconds": time.perf_counter() - t0}  # fmt: skip
    return entry, grid, [n.pending for n in got.networks]


def save_object(out: Path, entry: dict, grid: np.ndarray, pending) -> dict:
    """Write an object's results (by the process that writes): its runs if trained in memory,
    its crops figure and its entry (last: the entry marks the object finished); the entry."""
    from jaxell.pipeline.training import write_pending
    from jaxell.viz import save_png

    for run in filter(None, pending):
        write_pending(run)
    save_png(out / f"crops_{entry['name']}.png", grid)
    write_json_atomic(out / "objects" / f"{entry['name']}.json", entry)
    return entry


def paper_comparison(got: dict) -> dict | None:
    """The paper's numbers (``PAPER``) for those of the run's objects it reports, their mean and
    its mean over all its objects, and the predicted ellipses' mean here over the same objects
    with its interval (``got``: ``{name: {method: {metric: (interval, replicates)}}}``,
    ``method_intervals`` per object): ``{"objects": {name: {"add_10", "proj_5"}}, "mean": {…},
    "all_objects": {…}, "ours": {metric: interval}}``; None if the paper reports none of them."""
    from jaxell.pipeline import averaged

    both = [n for n in got if n in PAPER]
    if not both:
        return None
    metrics = ("add_10", "proj_5")
    paper = {n: dict(zip(metrics, PAPER[n], strict=True)) for n in both}
    mean = lambda rows: {k: float(np.mean([r[i] for r in rows])) for i, k in enumerate(metrics)}
    ours = {k: averaged([got[n]["predicted"][k] for n in both])[0] for k in metrics}
    return {"objects": paper, "mean": mean([PAPER[n] for n in both]),
            "all_objects": mean(list(PAPER.values())), "ours": ours}  # fmt: skip


#: The differences the report puts in words (metric, name, higher is better).
_COMPARED = (("add_10", "ADD-10 %", True), ("proj_5", "proj-5 px", True),
             ("mean_iou", "mean IoU", True),
             ("median_position_error_m", "median error", False))  # fmt: skip


def _paper_line(paper: dict, synthetic: bool) -> str:
    from jaxell.metrics import interval_text

    names = ", ".join(f"{n} {v['add_10']:.3f}" for n, v in paper["objects"].items())
    ours = {k: interval_text(v) for k, v in paper["ours"].items()}
    data = (
        "synthetic images here, real ones there: a guide to the level, not a paired comparison"
        if synthetic
        else "the same dataset, another split and network"
    )
    return (
        f"The paper on real LINEMOD, the same {len(paper['objects'])} object(s) (its "
        f"camera position tables; VGG-19 at 256 px): ADD-10 % {paper['mean']['add_10']:.3f} "
        f"({names}), proj-5 px {paper['mean']['proj_5']:.3f} (over all its {len(PAPER)} "
        f"objects: {paper['all_objects']['add_10']:.3f} and {paper['all_objects']['proj_5']:.3f});"
        f" the predicted ellipses here: {ours['add_10']} and {ours['proj_5']} ({data})."
    )


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    for flag, v, lo in (("--images", args.images, 10), ("--epochs", args.epochs, 1),
                        ("--batch-size", args.batch_size, 1), ("--seeds", args.seeds, 1),
                        ("--tta", args.tta, 1), ("--noise-deg", args.noise_deg, 0)):  # fmt: skip
        if v is not None and v < lo:
            p.error(f"{flag} must be >= {lo}, got {v}")
    try:
        _config(args, args.seed)
    except ValueError as e:
        p.error(str(e))
    from jaxell import pipeline as pl
    from jaxell.metrics import interval_scope
    from jaxell.pipeline import distributed as dist

    try:
        dist.from_arguments(args)  # before any JAX computation
    except ValueError as e:
        p.error(str(e))
    t0, out = time.perf_counter(), args.out
    if dist.is_writer():
        out.mkdir(parents=True, exist_ok=True)
    try:  # the synthetic dataset is rendered (or completed) by process 0 alone
        root, objects, synthetic = dist.on_writer(lambda: pl.linemod_dataset(
            args.data, args.objects, synthetic_root=args.synthetic_root, default=DEFAULT_OBJECTS,
            images=args.images, seed=args.seed, split=args.split,
        ))  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"--data/--objects: {e}") from None
    # Objects are jobs: process p runs the unfinished ones p, p + P, …; process 0 writes.
    key = {"version": CACHE_VERSION, "settings": _settings(args)}
    entries = dist.map_resumable(
        objects, lambda o: pl.cached_entry(out / "objects" / f"{o[1]}.json", key),
        lambda o: run_object(root, args.split, *o, args, out), lambda r: save_object(out, *r),
        desc="objects", unit="obj",
    )  # fmt: skip
    if not dist.is_writer():
        return {}
    per_obj = {n: e for (_, n), e in zip(objects, entries, strict=True)}
    # One bootstrap seed per object: every method gets the same frames (paired).
    intervals = lambda e: pl.method_intervals(e["frames"], e["diameter_m"], e["obj_id"])
    got = {n: intervals(e) for n, e in per_obj.items()}
    table = pl.summarise_objects(got, "predicted", "inscribed")
    metrics, mean = table["objects"], table["mean"]
    errors = {_NAMES[m][0]: np.concatenate([pl.position_result_json(e["frames"][m])[0]
                                          .position_error for e in per_obj.values()])
              for m in METHODS}  # fmt: skip
    title = f"P1E with ±{args.noise_deg:g}° orientation noise, test images of all objects"
    pl.position_error_figure(errors, out / "position_error.png", title)
    seconds = time.perf_counter() - t0
    views = {n: {"train": e["train_images"], "test": e["test_images"]} for n, e in per_obj.items()}
    results = {**table, "seconds": seconds, "preset": args.preset, "seeds": args.seeds,
               "tta": args.tta, "synthetic": synthetic, "views": views,
               "best_val_iou": {n: e["best_val_iou"] for n, e in per_obj.items()}}  # fmt: skip
    paper = paper_comparison(got)
    if paper is not None:
        results["paper"] = paper
    write_json_atomic(out / "results.json", results)
    beats = {n: table["difference"][n]["add_10"] for n in metrics}
    strictly = [n for n, d in beats.items() if d["lo"] > 0]
    ahead = [n for n, d in beats.items() if d["mean"] > 0]
    views = next(iter(views.values()))
    tables = [(_NAMES[m][1], pl.markdown_intervals({n: v[m] for n, v in metrics.items()},
                                                  "object")) for m in METHODS]  # fmt: skip
    tables.append(("Mean over objects", pl.markdown_intervals(mean, "method")))
    words = [pl.verdict_line(n, d, _COMPARED, "predicted", "inscribed")
             for n, d in table["difference"].items()]  # fmt: skip
    report = [
        "# Camera position from one object (LINEMOD, the paper's Tables 2–4)", "",
        f"Data: {'synthetic LINEMOD-like (jaxell.data.synth)' if synthetic else root}; "
        f"~{views['train']} training / {views['test']} test views per object; "
        f"preset `{args.preset}`, {args.seeds} seed(s), {args.tta} test-time view(s); "
        f"orientation noise U(−{args.noise_deg:g}°, {args.noise_deg:g}°) per Euler angle; "
        f"{seconds / 60:.1f} min. Every cell: value [95 % bootstrap interval over "
        f"{interval_scope(args.seeds)}].", "",
        *(x for title, t in tables for x in (f"## {title}", "", t, "")),
        "## Predicted − inscribed (paired intervals; a tie when the interval holds 0)", "",
        *words, "",
        f"Predicted ahead of inscribed in ADD-10 % on {len(ahead)} of {len(beats)} objects, "
        f"beyond noise on {len(strictly)} ({', '.join(strictly) or 'none'}).", "",
        *([] if paper is None else [_paper_line(paper, synthetic), ""]),
        "![cumulative position error](position_error.png)", "",
        *(f"![{n}](crops_{n}.png)" for n in per_obj), "",
    ]  # fmt: skip
    write_text_atomic(out / "report.md", "\n".join(report))
    print("\n".join(report[6 : -3 - len(per_obj)]))
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
