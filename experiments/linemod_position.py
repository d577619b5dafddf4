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
_LABELS = {
    "predicted": "predicted ellipse",
    "inscribed": "inscribed ellipse (baseline)",
    "projected": "projected ellipsoid (oracle)",
}
#: Bumped when the cached per-object entries change meaning.
CACHE_VERSION = 3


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
    p.add_argument("--seed", type=int, default=0, help="split, noise and first training seed")
    p.add_argument(
        "--seeds", type=int, default=1, help="networks per object (training seeds; default 1)"
    )
    p.add_argument(
        "--tta", type=int, default=DEFAULT_TTA, help=f"test-time views (default {DEFAULT_TTA})"
    )
    p.add_argument("--conv-norm", choices=["none", "batch"], help="override the preset's")
    p.add_argument("--form", help="override the preset's loss (jaxell.nn.losses.LOSS_FORMS)")
    p.add_argument("--lr-decay", choices=["halve", "cosine"], help="override the preset's")
    p.add_argument("--noise-deg", type=float, default=2.0, help="orientation noise per Euler angle")
    from jaxell.pipeline.distributed import add_arguments

    add_arguments(p)
    return p


def _config(args, seed: int):
    from jaxell.nn.train import training_config

    over = {k: v for k, v in (("form", args.form), ("lr_decay", args.lr_decay)) if v is not None}
    model = {"conv_norm": args.conv_norm} if args.conv_norm else None
    return training_config(
        args.preset, epochs=args.epochs, batch_size=args.batch_size, seed=seed, model=model,
        **over,
    )  # fmt: skip


def _settings(args) -> dict:
    """What a cached object entry holds for (a changed setting recomputes the object)."""
    seeds = [args.seed + k for k in range(args.seeds)]
    return {"seeds": seeds, "tta": args.tta, "noise_deg": args.noise_deg,
            "config": _config(args, seeds[0]).to_json()}  # fmt: skip


def cached(out: Path, name: str, args) -> dict | None:
    """The finished entry of an object (``out/objects/<name>.json``) for these settings, or
    None."""
    path = out / "objects" / f"{name}.json"
    if path.is_file():
        entry = json.loads(path.read_text())
        if entry.get("version") == CACHE_VERSION and entry.get("settings") == _settings(args):
            return entry
    return None


def run_object(root: Path, split: str, obj_id: int, name: str, args, out: Path):
    """One object end to end, ``args.seeds`` networks: ``(entry, crops figure, the runs to
    write)`` (``save_object`` writes them; the entry holds the per-frame errors of every method
    and seed and the settings they hold for)."""
    from jaxell.data import read_rgb
    from jaxell.geometry import ellipse_from_box
    from jaxell.pipeline import (
        evaluate_positions,
        labelled,
        model_sample,
        noisy_orientations,
        position_frames_json,
        predict_views,
        split_object,
        train_object,
    )
    from jaxell.viz import GREEN, RED, crop_grid

    settings = _settings(args)
    seeds = settings["seeds"]
    t0 = time.perf_counter()
    try:
        obj = split_object(root, split, obj_id, args.seed)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    ellipsoid = obj.ellipsoid
    train_v, labels_tr = labelled(ellipsoid, obj.train)
    test_v, labels_te = labelled(ellipsoid, obj.test)
    images = [read_rgb(v.image_path) for v in test_v]
    boxes = np.stack([v.box for v in test_v])
    R_noisy = noisy_orientations(test_v, [args.seed, obj_id], args.noise_deg)
    pts, diameter = model_sample(root, obj_id)

    frames = position_frames_json

    # "projected": the projected ellipsoid itself (the training label), the floor that the
    # orientation noise alone leaves. Neither baseline depends on the training seed.
    per = {m: [] for m in METHODS}
    for m, ell in (("inscribed", ellipse_from_box(boxes)), ("projected", labels_te)):
        per[m].append(frames(evaluate_positions(ell, ellipsoid, test_v, R_noisy, pts, labels_te)))
    best_iou, pending = [], []
    for k, seed in enumerate(seeds):
        # A sixth of the training images validates (best checkpoint), as the reference does;
        # the first seed's run keeps the folder other experiments reuse (runs/<object>).
        run = out / "runs" / (name if k == 0 else f"{name}-seed{seed}")
        net, result, _, run_pending = train_object(
            train_v, labels_tr, _config(args, seed), run, seed=args.seed, progress=True
        )
        pending.append(run_pending)
        pred = predict_views(test_v, net, images, tta=args.tta)
        r = evaluate_positions(pred, ellipsoid, test_v, R_noisy, pts, labels_te)
        per["predicted"].append(frames(r))
        best_iou.append(float(result.best_iou))
        if k == 0:
            grid = crop_grid(images[:24], boxes[:24], [(labels_te[:24], RED), (pred[:24], GREEN)])
    entry = {
        "version": CACHE_VERSION,
        "settings": settings,
        "obj_id": obj_id,
        "name": name,
        "train_images": len(train_v),
        "test_images": len(test_v),
        "diameter_m": diameter,
        "ellipsoid": {"center": ellipsoid.center.tolist(), "axes": ellipsoid.axes.tolist()},
        "best_val_iou": best_iou,
        # Strict JSON: a frame where P1E found no position is null (an infinite error).
        "frames": per,
        "seconds": time.perf_counter() - t0,
    }
    return entry, grid, pending


def save_object(out: Path, entry: dict, grid: np.ndarray, pending) -> None:
    """Write an object's results (by the process that writes): its runs if trained in memory,
    its crops figure and its entry (last: the entry marks the object finished)."""
    from jaxell.pipeline.training import write_pending
    from jaxell.viz import save_png

    for run in pending:
        if run is not None:
            write_pending(run)
    save_png(out / f"crops_{entry['name']}.png", grid)
    write_json_atomic(out / "objects" / f"{entry['name']}.json", entry)


def _result(entry: dict, method: str):
    """The ``PositionResult (S·N,)`` of ``method`` in a cached entry, and the seed count."""
    from jaxell.pipeline import position_result_json

    return position_result_json(entry["frames"][method])


def intervals(per_obj: dict) -> dict:
    """Every method's metrics per object and their mean over objects, each ``{"mean", "lo",
    "hi"}`` (95 % bootstrap over seeds × frames), and the paired differences predicted −
    inscribed: ``{"objects": {name: {method: {metric: …}}}, "mean": {method: {metric: …}},
    "difference": {name or "mean": {metric: …}}}``."""
    from jaxell.metrics import bootstrap, interval, position_frames

    stats = {"mean": lambda x: np.mean(x, axis=1), "median": lambda x: np.median(x, axis=1)}
    est, rep = {}, {}
    for name, e in per_obj.items():
        for m in METHODS:
            r, S = _result(e, m)
            for k, (v, stat) in position_frames(r, e["diameter_m"]).items():
                table = v.reshape(S, -1)
                # One bootstrap seed per object: every method gets the same frames (paired).
                rep[name, m, k] = bootstrap(table, stats[stat], seed=e["obj_id"])
                est[name, m, k] = float(stats[stat](table.reshape(1, -1))[0])
    names = list(per_obj)
    objects = {n: {m: {k: interval(rep[n, m, k], est[n, m, k]) for k in POSITION_METRICS}
                   for m in METHODS} for n in names}  # fmt: skip
    mean = {
        m: {
            k: interval(
                np.mean([rep[n, m, k] for n in names], axis=0),
                float(np.mean([est[n, m, k] for n in names])),
            )  # fmt: skip
            for k in POSITION_METRICS
        }
        for m in METHODS
    }
    diff = {}
    for n in [*names, "mean"]:
        group = names if n == "mean" else [n]
        diff[n] = {
            k: interval(
                np.mean([rep[g, "predicted", k] - rep[g, "inscribed", k] for g in group], 0),
                float(np.mean([est[g, "predicted", k] - est[g, "inscribed", k] for g in group])),
            )
            for k in POSITION_METRICS
        }
    return {"objects": objects, "mean": mean, "difference": diff}


def _errors(per_obj: dict, method: str) -> np.ndarray:
    """Every test frame's position error (m) of ``method``, all objects and seeds."""
    return np.concatenate([_result(e, method)[0].position_error for e in per_obj.values()])


def _cell(v: dict) -> str:
    return f"{v['mean']:.3f} [{v['lo']:.3f}, {v['hi']:.3f}]"


def _table(rows: dict, method: str) -> str:
    head = "| object | " + " | ".join(POSITION_METRICS) + " |"
    rule = "|---" * (len(POSITION_METRICS) + 1) + "|"
    lines = [head, rule]
    for name, m in rows.items():
        lines.append(f"| {name} | " + " | ".join(_cell(m[method][k]) for k in POSITION_METRICS)
                     + " |")  # fmt: skip
    return "\n".join(lines)


#: The differences the report puts in words (metric, name, higher is better).
_COMPARED = (
    ("add_10", "ADD-10 %", True),
    ("proj_5", "proj-5 px", True),
    ("mean_iou", "mean IoU", True),
    ("median_position_error_m", "median error", False),
)


def _verdicts(diff: dict) -> list[str]:
    """One line per object (and the mean): predicted against inscribed, in words."""
    from jaxell.metrics import within_noise

    lines = []
    for name, d in diff.items():
        words = []
        for k, label, higher in _COMPARED:
            if within_noise(d[k]):
                verdict = "tie (within noise)"
            else:
                better = (d[k]["mean"] > 0) == higher
                verdict = "predicted better" if better else "inscribed better"
            words.append(f"{label} {d[k]['mean']:+.3f} [{d[k]['lo']:+.3f}, {d[k]['hi']:+.3f}]: "
                         f"{verdict}")  # fmt: skip
        lines.append(f"- **{name}**: " + "; ".join(words) + ".")
    return lines


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    for flag, v, lo in (("--images", args.images, 10), ("--epochs", args.epochs, 1),
                        ("--batch-size", args.batch_size, 1), ("--seeds", args.seeds, 1),
                        ("--tta", args.tta, 1)):  # fmt: skip
        if v is not None and v < lo:
            p.error(f"{flag} must be >= {lo}, got {v}")
    if args.noise_deg < 0:
        p.error(f"--noise-deg must be >= 0, got {args.noise_deg}")
    try:
        _config(args, args.seed)
    except ValueError as e:
        p.error(str(e))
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
    done = dist.broadcast({n: e for _, n in objects if (e := cached(out, n, args)) is not None})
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
    table = intervals(per_obj)
    metrics, mean = table["objects"], table["mean"]
    curves = {m: 100 * _errors(per_obj, m) for m in METHODS}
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
        **table,
        "seconds": seconds,
        "preset": args.preset,
        "seeds": args.seeds,
        "tta": args.tta,
        "synthetic": synthetic,
        "views": {
            n: {"train": e["train_images"], "test": e["test_images"]} for n, e in per_obj.items()
        },  # fmt: skip
        "best_val_iou": {n: e["best_val_iou"] for n, e in per_obj.items()},
    }
    write_json_atomic(out / "results.json", results)
    beats = {n: table["difference"][n]["add_10"] for n in metrics}
    strictly = [n for n, d in beats.items() if d["lo"] > 0]
    ahead = [n for n, d in beats.items() if d["mean"] > 0]
    views = next(iter(results["views"].values()))
    over = "training seeds × test frames" if args.seeds > 1 else "test frames (one training seed)"
    report = [
        "# Camera position from one object (LINEMOD, the paper's Tables 2–4)",
        "",
        f"Data: {'synthetic LINEMOD-like (jaxell.data.synth)' if synthetic else root}; "
        f"~{views['train']} training / {views['test']} test views per object; "
        f"preset `{args.preset}`, {args.seeds} seed(s), {args.tta} test-time view(s); "
        f"orientation noise U(−{args.noise_deg:g}°, {args.noise_deg:g}°) per Euler angle; "
        f"{seconds / 60:.1f} min. Every cell: value [95 % bootstrap interval over {over}].",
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
            f"| {m} | " + " | ".join(_cell(mean[m][k]) for k in POSITION_METRICS) + " |"
            for m in mean
        ),  # fmt: skip
        "",
        "## Predicted − inscribed (paired intervals; a tie when the interval holds 0)",
        "",
        *_verdicts(table["difference"]),
        "",
        f"Predicted ahead of inscribed in ADD-10 % on {len(ahead)} of {len(beats)} objects, "
        f"beyond noise on {len(strictly)} ({', '.join(strictly) or 'none'}).",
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
