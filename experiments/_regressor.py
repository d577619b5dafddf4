"""The command line and report shared by the loss experiments (``embedding_ablation``,
``loss_comparison``): their arguments, one training run under a given loss (a "unit") scored
on the test crops, and table cells.

The data and the scoring are the library's: ``jaxell.pipeline.regressor_data`` (per object, as
in ``experiments.linemod_position``: a seeded 50/50 split, the ellipsoid from the boxes of 3
well-spread training views, labels by projection, a sixth of the training images validating)
and ``jaxell.pipeline.crop_ious`` (the exact IoU of the ``best`` checkpoint's ellipse on the
unaugmented test crop with the projected ellipsoid; the ``cpu`` preset's ``best`` is its last
epoch, ``TrainConfig.select``, the validating sixth still scored).

Seeds and intervals: ``--seeds N`` trains every configuration with the training seeds
``seed … seed+N−1`` on the same split (the first seed's run and unit keep their names, the
others get ``-seed<k>``); ``summarise`` gives each headline (mean IoU, fraction of IoU > 0.8)
with a 95 % bootstrap interval over training seeds × test crops (``jaxell.metrics``), their
mean over objects, and the paired differences the experiment compares (the same crops:
``paired_difference``), which ``verdicts`` puts in words (a tie when the interval holds 0).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic

DEFAULT_DATA = Path("data/synth_linemod")
#: Objects of the default runs: the paper's embedding ablation used a driller; the cat is a
#: compact object whose ellipses are rounder (the angle matters less).
DEFAULT_OBJECTS = ("driller", "cat")
#: Synthetic images per object (half train, half test), as ``experiments.linemod_position``.
DEFAULT_IMAGES = 160
#: Default epochs of the ``cpu`` preset here (the preset's own is 150, the lr halvings are
#: scaled with it): chosen so that a default run finishes in ≤ 10 min on the 2-core CPU
#: (measured: the 10 runs of ``embedding_ablation`` in 8.6 min on the shared machine; the best
#: checkpoint is still near the last epoch, so ``--epochs 150`` is better where time allows).
DEFAULT_CPU_EPOCHS = 60


def add_arguments(p: argparse.ArgumentParser, default_out: str) -> None:
    """The arguments both experiments share."""
    p.add_argument(
        "--data", type=Path, help="BOP LINEMOD root (default: the synthetic one, generated)"
    )
    p.add_argument("--split", default="test", help="BOP split holding the object scenes")
    p.add_argument(
        "--objects", nargs="+", help=f"names or obj_ids (default {' '.join(DEFAULT_OBJECTS)})"
    )
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="synthetic images per object")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument(
        "--epochs",
        type=int,
        help=f"training epochs (default: {DEFAULT_CPU_EPOCHS} with --preset cpu, the preset's "
        "own with paper); the lr halvings are scaled to them",
    )
    p.add_argument("--out", type=Path, default=Path(default_out))
    p.add_argument("--seed", type=int, default=0, help="split and first training seed")
    p.add_argument(
        "--seeds", type=int, default=1, help="training runs per configuration (default 1)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def check_arguments(p: argparse.ArgumentParser, args) -> None:
    """Clear errors naming the bad argument."""
    if args.images < 20:
        p.error(f"--images must be >= 20, got {args.images}")
    if args.epochs is not None and args.epochs < 1:
        p.error(f"--epochs must be >= 1, got {args.epochs}")
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.data is not None and not (args.data / "models" / "models_info.json").is_file():
        p.error(f"--data {args.data}: no models/models_info.json (not a BOP dataset root)")


def train_config(args, seed: int | None = None, **over):
    """The preset at the experiment's epochs (default ``DEFAULT_CPU_EPOCHS`` with ``cpu``) and
    training ``seed`` (default ``args.seed``), then ``over`` (``model={...}`` replaces network
    fields)."""
    from jaxell.nn.train import TRAIN_PRESETS, training_config

    epochs = args.epochs or (DEFAULT_CPU_EPOCHS if args.preset == "cpu" else None)
    epochs = epochs or TRAIN_PRESETS[args.preset].epochs
    seed = args.seed if seed is None else seed
    return training_config(args.preset, epochs=epochs, seed=seed, **over)


def dataset_root(args) -> tuple[Path, list[tuple[int, str]]]:
    """The data root (generated when synthetic) and the ``(obj_id, name)`` to run."""
    from jaxell.pipeline import linemod_dataset

    try:
        root, objects, _ = linemod_dataset(
            args.data, args.objects, synthetic_root=DEFAULT_DATA, default=DEFAULT_OBJECTS,
            images=args.images, seed=args.seed, split=args.split, progress=not args.no_progress,
        )  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"--objects: {e}") from None
    return root, objects


def object_data(root: Path, split: str, obj_id: int, name: str, seed: int):
    """``jaxell.pipeline.regressor_data`` (fit / val / test) of one object."""
    from jaxell.pipeline import regressor_data

    try:
        return regressor_data(root, split, obj_id, name, seed)
    except ValueError as e:
        raise SystemExit(str(e)) from None


def run_unit(obj, cfg, run_dir: Path, cache: Path, progress: bool = True, key=None) -> dict:
    """Train ``cfg`` on ``obj`` (resumable in ``run_dir``), score its ``best`` checkpoint on the
    test crops; cached in ``cache`` with ``cfg`` and ``key`` (the data it depends on) and
    reused only for the same. Returns the entry (test IoUs, curves, timings)."""
    from jaxell.pipeline import cached_entry

    expected = {"config": cfg.to_json(), "key": key}
    if (entry := cached_entry(cache, expected)) is not None:
        return entry
    obj = obj() if callable(obj) else obj
    from jaxell.nn.model import decode
    from jaxell.nn.train import train
    from jaxell.pipeline import crop_ious

    t0 = time.perf_counter()
    res = train(obj.fit, obj.val, cfg, run_dir, progress=progress)
    trainer = res.trainer
    info = trainer.restore(run_dir / "best")
    predict = lambda crops: decode(np.asarray(trainer.predict(crops)), cfg.model)
    iou = crop_ious(predict, obj.test, cfg.model.input_size)
    steps = len(obj.fit) // cfg.batch_size
    entry = {
        **expected,
        "object": obj.name,
        "mean_iou": float(iou.mean()),
        "frac_iou_gt_0.8": float((iou > 0.8).mean()),
        "test_n": len(iou),
        "test_iou": iou.tolist(),
        "fit_n": len(obj.fit),
        "val_n": len(obj.val),
        "best_epoch": int(info["epoch"]),
        "best_val_iou": float(info["best_iou"]),
        "epochs": cfg.epochs,
        "steps_per_epoch": steps,
        # The steps this call trained (all of them unless the run was resumed).
        "first_step": cfg.epochs * steps - len(res.losses),
        "step_loss": res.losses,
        **{f"step_{k}": v for k, v in res.diagnostics.items()},
        "epoch_metrics": res.metrics,
        "train_s": res.metrics[-1]["elapsed_s"] if res.metrics else 0.0,
        "seconds": time.perf_counter() - t0,
    }
    write_json_atomic(cache, entry)
    return entry


def run_seeds(data, over: dict, tag: str, out: Path, args) -> list[dict]:
    """``run_unit`` of one configuration (``train_config`` overrides ``over``) for every
    training seed: ``out/units/<tag>.json`` for the first seed (``<tag>-seed<k>.json`` for the
    others, runs alike). ``data``: a callable giving the object's data, called only when a
    unit must be trained."""
    from jaxell.pipeline import seed_runs, settings_key, training_seeds

    units = []
    seeds = training_seeds(args.seed, args.seeds)
    for name, seed in zip(seed_runs(tag, seeds), seeds, strict=True):
        cache = out / "units" / f"{name}.json"
        cfg = train_config(args, seed, **over)
        key = {"data": settings_key(args, ignore=("objects", "forms", "pairs", "seeds")),
               "tag": tag}  # fmt: skip
        units.append(run_unit(data, cfg, out / "runs" / name, cache, not args.no_progress, key))
    return units


#: The headline metrics of a unit's test crops, from their IoUs.
HEADLINE = {"mean_iou": lambda iou: iou, "frac_iou_gt_0.8": lambda iou: iou > 0.8}
_HEADLINE_LABELS = {"mean_iou": "mean IoU", "frac_iou_gt_0.8": "IoU > 0.8"}


def summarise(units: dict, obj_ids: dict, compared: list[tuple[str, str]]) -> dict:
    """Intervals of the headline metrics, from ``units[name][method]``: the units of one
    object and method, one per training seed (same test crops).

    **Returns:** ``{"objects": {name: {method: {metric: {"mean", "lo", "hi"}}}}, "mean":
    {method: {metric: …}}, "difference": {name or "mean": {"a-b": {metric: …}}}}``: 95 %
    bootstrap over training seeds × test crops (one bootstrap seed per object, its
    ``obj_ids[name]``, so methods are paired); the mean over objects averages the objects'
    replicates; ``difference`` holds ``a − b`` for each ``(a, b)`` of ``compared``.
    """
    from jaxell.metrics import paired_difference, with_interval
    from jaxell.pipeline import averaged

    got = {}
    for n, per in units.items():
        for m, us in per.items():
            iou = np.array([u["test_iou"] for u in us], np.float64)
            for k, f in HEADLINE.items():
                got[n, m, k] = with_interval(f(iou).astype(np.float64), seed=obj_ids[n])
    names = list(units)
    methods = list(units[names[0]])
    objects = {n: {m: {k: got[n, m, k][0] for k in HEADLINE} for m in methods} for n in names}

    for m in methods:  # the mean over objects: the objects' replicates averaged
        for k in HEADLINE:
            got["mean", m, k] = averaged([got[n, m, k] for n in names])
    mean = {m: {k: got["mean", m, k][0] for k in HEADLINE} for m in methods}
    diff = {
        n: {f"{a}-{b}": {k: paired_difference(got[n, a, k], got[n, b, k]) for k in HEADLINE}
            for a, b in compared}
        for n in [*names, "mean"]
    }  # fmt: skip
    return {"objects": objects, "mean": mean, "difference": diff}


def verdicts(difference: dict, labels: dict) -> list[str]:
    """One line per object (and the mean) and compared pair, in words."""
    from jaxell.metrics import verdicts

    compared = [(k, label, True) for k, label in _HEADLINE_LABELS.items()]
    lines = []
    for n, pairs in difference.items():
        for pair, d in pairs.items():
            a, b = pair.split("-", 1)
            la, lb = labels.get(a, a), labels.get(b, b)
            lines.append(f"- **{n}**, {la} − {lb}: {verdicts(d, compared, la, lb)}.")
    return lines


def describe(cfg) -> str:
    """The training run's network and schedule, for a report."""
    m = cfg.model
    halve = cfg.lr_halve_at
    halve = (
        "never"
        if halve is None
        else "after epochs "
        + ", ".join(str(h) for h in ((halve,) if isinstance(halve, int) else halve))
    )
    schedule = "on a cosine decay to 0" if cfg.lr_decay == "cosine" else f"halved {halve}"
    norm = " with batch-norm" if m.conv_norm == "batch" else ""
    return (
        f"VGG-{m.depth} ×{m.width:g}{norm} on {m.input_size}-pixel crops, {cfg.epochs} epochs of "
        f"batches of {cfg.batch_size}, Adam {cfg.lr:g} {schedule}, seed {cfg.seed}"
    )


def markdown_table(head: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1000 else f"{v:.3g}"
        return str(v)

    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)
