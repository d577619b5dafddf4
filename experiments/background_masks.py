"""Background masking during training: ``none`` / ``ellipse`` / ``mask``, on seen and unseen
backgrounds (the paper's Sec. 5.3 study of over-fitting to the training background).

    python -m experiments.background_masks                  # synthetic LINEMOD-like cat
    python -m experiments.background_masks --object driller --test-images 60
    python -m experiments.background_masks --seeds 3       # intervals over seeds too

One object's regressor is trained three times on the same training images, with the three
strategies of ``jaxell.nn`` (``TrainConfig.masking``): ``none`` (the crop as it is),
``ellipse`` (outside the label ellipse replaced by a random procedural background) and
``mask`` (outside the object's visible mask replaced). Each network is tested on

- ``same``: the held-out test images of the training scene (same table, wall, clutter, lights);
- ``unseen``: images of the same object in another synthetic scene — ``jaxell.data.synth``
  varies the background per scene: a new seed draws another table material (wood, felt,
  tiles or cloth, in other colours), wall colour, clutter objects and lights. The world frame
  is the object's model frame in both scenes, so the ellipsoid reconstructed in the training
  scene labels the unseen images exactly.

Reported per strategy and background: the mean IoU of the predicted ellipse with the projected
ellipsoid and the fraction with IoU > 0.8, with the inscribed ellipse as a baseline, each as
``{"mean", "lo", "hi"}``: the value and its 95 % bootstrap interval over training seeds
(``--seeds N``: networks of seeds ``seed … seed+N−1``, default 1; the first in
``runs/<strategy>``, the others in ``runs/<strategy>-seed<k>``) × test images
(``jaxell.metrics``). ``difference`` holds, per background, the paired (same images)
differences ``<strategy>-none`` (does masking help?) and ``<strategy>-inscribed``; the report
says in words which are within noise. Default
run, measured: ``cat``, 160 training-scene images (the data of ``linemod_position``), 80
unseen-background images, three ``cpu`` trainings of 180 epochs: 10.0 min on the 2-core CPU
shared with other jobs (load 5–8), with the training scene already rendered
(docs/results/background_masks.md).
Writes ``results.json``, ``report.md`` and ``crops_<background>.png`` into ``--out``;
resumable (finished strategies and training runs are reused).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic

DEFAULT_OBJECT = "cat"
DEFAULT_DATA = Path("data/synth_linemod")
DEFAULT_IMAGES = 160
DEFAULT_TEST_IMAGES = 80
STRATEGIES = ("none", "ellipse", "mask")
BACKGROUNDS = ("same", "unseen")
#: Bumped when the cached strategy entries change meaning (2: per-image IoUs per seed).
CACHE_VERSION = 2
METRICS = {"mean_iou": "mean IoU", "iou_gt_0.8": "IoU > 0.8"}


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.background_masks", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="training scene (generated)")
    p.add_argument("--unseen-data", type=Path, help="unseen-background scene (generated)")
    p.add_argument("--object", default=DEFAULT_OBJECT, help="a synthetic LINEMOD name")
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="training-scene images")
    p.add_argument("--test-images", type=int, default=DEFAULT_TEST_IMAGES, help="unseen images")
    p.add_argument("--strategies", nargs="+", default=list(STRATEGIES), choices=STRATEGIES)
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--out", type=Path, default=Path("results/background_masks"))
    p.add_argument("--seed", type=int, default=0, help="split, scenes and first training seed")
    p.add_argument("--seeds", type=int, default=1, help="networks per strategy (default 1)")
    return p


def _check(args):
    from jaxell.data.synth import LINEMOD_NAMES

    if args.object not in LINEMOD_NAMES:
        raise SystemExit(f"--object: unknown object {args.object!r}; known: {list(LINEMOD_NAMES)}")
    if args.images < 20:
        raise SystemExit(f"--images must be >= 20, got {args.images}")
    if args.test_images < 4:
        raise SystemExit(f"--test-images must be >= 4, got {args.test_images}")
    if args.epochs is not None and args.epochs < 1:
        raise SystemExit(f"--epochs must be >= 1, got {args.epochs}")
    if args.seeds < 1:
        raise SystemExit(f"--seeds must be >= 1, got {args.seeds}")


def _views(root: Path, obj_id: int, n: int):
    from jaxell.data import BopDataset, object_views

    return object_views(BopDataset(root, "test", scenes=[obj_id]), obj_id)[:n]


def _ious(pred, labels) -> list[float]:
    from jaxell.geometry import ellipse_iou

    return np.asarray(ellipse_iou(pred, labels), np.float64).tolist()


def _stats(ious: list[list[float]], seed: int) -> tuple[dict, dict]:
    """Per metric, ``with_interval`` of the IoUs ``(seeds, images)``; and the JSON row
    (intervals and the image count)."""
    from jaxell.metrics import with_interval

    iou = np.asarray(ious, np.float64)
    got = {k: with_interval(iou if k == "mean_iou" else (iou > 0.8).astype(np.float64), seed=seed)
           for k in METRICS}  # fmt: skip
    return got, {**{k: v[0] for k, v in got.items()}, "n": iou.shape[1]}


def run_strategy(masking, train_v, labels_tr, tests, args, out) -> dict:
    """Train with one masking strategy (``args.seeds`` networks) and test on every background;
    cached (per-image IoUs of every seed, the first seed's ellipses)."""
    from jaxell import pipeline as pl

    seeds = pl.training_seeds(args.seed, args.seeds)
    cache = out / "strategies" / f"{masking}.json"
    key = {"version": CACHE_VERSION, "seeds": seeds,
           "args": pl.settings_key(args, ignore=("strategies",))}  # fmt: skip
    if (entry := pl.cached_entry(cache, key)) is not None:
        return entry
    t0 = time.perf_counter()
    configs = pl.seed_configs(args.preset, args.seed, args.seeds, epochs=args.epochs,
                              masking=masking)  # fmt: skip
    nets = pl.train_seeds(train_v, labels_tr, configs, out / "runs", masking, seed=args.seed)
    entry = {**key, "masking": masking,
             "best_val_iou": [n.best_iou for n in nets],
             "backgrounds": {bg: {"iou": []} for bg in tests}}  # fmt: skip
    for k, net in enumerate(nets):
        for bg, (frames, labels) in tests.items():
            pred = pl.predict_views(frames, net.network)
            entry["backgrounds"][bg]["iou"].append(_ious(pred, labels))
            if k == 0:  # for the figures
                entry["backgrounds"][bg]["predicted"] = {
                    f: np.asarray(getattr(pred, f)).tolist() for f in ("center", "axes", "angle")
                }
    entry["seconds"] = time.perf_counter() - t0
    write_json_atomic(cache, entry)
    return entry


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    _check(args)
    t0 = time.perf_counter()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    from jaxell.data.synth import generate, library
    from jaxell.geometry import Ellipse, ellipse_from_box
    from jaxell.pipeline import labelled, reconstruct_from_boxes, split_frames, spread_views

    name = args.object
    obj_id = library([name])[name].obj_id
    unseen_root = args.unseen_data or Path(f"{args.data}_bg{args.seed + 1}")
    generate("linemod", args.data, objects=[name], images=args.images, seed=args.seed)
    # Another scene seed: the same object in front of another table, wall, clutter and lights.
    generate("linemod", unseen_root, objects=[name], images=args.test_images, seed=args.seed + 1)
    frames = _views(args.data, obj_id, args.images)
    unseen = _views(unseen_root, obj_id, args.test_images)
    if len(frames) < 10 or len(unseen) < 4:
        raise SystemExit(f"{name}: too few usable frames ({len(frames)} / {len(unseen)})")
    tr, te = split_frames(len(frames), args.seed)
    train_v, test_v = [frames[i] for i in tr], [frames[i] for i in te]
    q = reconstruct_from_boxes([train_v[i] for i in spread_views(train_v, 3)])
    tests = {bg: labelled(q, vs) for bg, vs in (("same", test_v), ("unseen", unseen))}
    train_v, labels_tr = labelled(q, train_v)

    from tqdm import tqdm

    rows = {}
    for m in tqdm(args.strategies, desc="strategies", unit="run"):
        rows[m] = run_strategy(m, train_v, labels_tr, tests, args, out)
    from jaxell.metrics import difference_table

    # One bootstrap seed per background: every strategy and the baseline get the same images.
    got, table, difference = {}, {}, {}
    for b, (bg, (fs, lab)) in enumerate(tests.items()):
        got["inscribed", bg], table["inscribed", bg] = _stats(
            [_ious(ellipse_from_box(np.stack([f.box for f in fs])), lab)], b
        )
        for m, e in rows.items():
            got[m, bg], table[m, bg] = _stats(e["backgrounds"][bg]["iou"], b)
        pairs = [(m, "none") for m in rows if m != "none" and "none" in rows]
        pairs += [(m, "inscribed") for m in rows]
        difference[bg] = {f"{a}-{c}": difference_table(got[a, bg], got[c, bg]) for a, c in pairs}
    inscribed = {bg: table["inscribed", bg] for bg in tests}

    from jaxell.data import read_rgb
    from jaxell.viz import GREEN, RED, crop_grid, save_png

    for bg, (fs, lab) in tests.items():
        k = min(12, len(fs))
        images = [read_rgb(f.image_path) for f in fs[:k]]
        boxes = np.stack([f.box for f in fs[:k]])
        drawn = [(lab[:k], RED)]
        for m, color in zip(args.strategies, (GREEN, (60, 120, 255), (240, 200, 0)), strict=False):
            p = rows[m]["backgrounds"][bg]["predicted"]
            drawn.append((Ellipse(*(np.asarray(p[f])[:k] for f in ("center", "axes", "angle"))),
                          color))  # fmt: skip
        save_png(out / f"crops_{bg}.png", crop_grid(images, boxes, drawn, size=112))

    seconds = time.perf_counter() - t0
    results = {
        "object": name,
        "obj_id": obj_id,
        "train_images": len(train_v),
        "test_images": {bg: len(v[0]) for bg, v in tests.items()},
        "unseen_data": str(unseen_root),
        "strategies": {
            m: {"best_val_iou": e["best_val_iou"], **{bg: table[m, bg] for bg in tests}}
            for m, e in rows.items()
        },
        "inscribed": inscribed,
        "difference": difference,
        "seeds": args.seeds,
        "preset": args.preset,
        "seconds": seconds,
    }  # fmt: skip
    write_json_atomic(out / "results.json", results)
    report = _report(results, args)
    write_text_atomic(out / "report.md", report)
    print(report)
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


def _report(r, args) -> str:
    from jaxell import pipeline as pl
    from jaxell.metrics import interval_scope, verdicts
    from jaxell.metrics import interval_text as cell

    compared = [(k, label, True) for k, label in METRICS.items()]

    lines = [
        "# Background masking during training, on seen and unseen backgrounds",
        "",
        f"Object `{r['object']}` (synthetic LINEMOD-like); {r['train_images']} training images; "
        f"test: {r['test_images']['same']} held-out images of the training scene (same) and "
        f"{r['test_images']['unseen']} images of another scene (unseen background: seed "
        f"{args.seed + 1}); preset `{r['preset']}`, {r['seeds']} network(s) per strategy; "
        f"{r['seconds'] / 60:.1f} min. Every cell: value [95 % bootstrap interval over "
        f"{interval_scope(r['seeds'], 'test images')}].",
        "",
        "| strategy | val IoU | same: mean IoU | same: IoU > 0.8 | unseen: mean IoU "
        "| unseen: IoU > 0.8 |",
        "|---|---|---|---|---|---|",
    ]
    cells = lambda e: " | ".join(cell(e[bg][k]) for bg in BACKGROUNDS for k in METRICS)
    for m, e in r["strategies"].items():
        lines.append(f"| {m} | {pl.validation_text(e['best_val_iou'])} | {cells(e)} |")
    lines += [
        f"| inscribed (no network) | – | {cells(r['inscribed'])} |",
        "",
        "Paired differences (the same test images; a tie when the interval holds 0):",
        "",
        *(
            f"- **{bg}**, {pair.replace('-', ' − ')}: {verdicts(d, compared, *pair.split('-'))}."
            for bg, pairs in r["difference"].items()
            for pair, d in pairs.items()
        ),
        "",
        "Crops (red: projected ellipsoid; green: `none`, blue: `ellipse`, yellow: `mask`):",
        "",
        "![same background](crops_same.png)",
        "",
        "![unseen background](crops_unseen.png)",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
