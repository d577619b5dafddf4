"""The command line and report shared by the loss experiments (``embedding_ablation``,
``loss_comparison``): their arguments, one training run under a given loss (a "unit") scored
on the test crops, and table cells.

The data and the scoring are the library's: ``jaxell.pipeline.regressor_data`` (per object, as
in ``experiments.linemod_position``: a seeded 50/50 split, the ellipsoid from the boxes of 3
well-spread training views, labels by projection, a sixth of the training images validating)
and ``jaxell.pipeline.crop_ious`` (the exact IoU of the best checkpoint's ellipse on the
unaugmented test crop with the projected ellipsoid).
"""

from __future__ import annotations

import argparse
import json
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
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def check_arguments(p: argparse.ArgumentParser, args) -> None:
    """Clear errors naming the bad argument."""
    if args.images < 20:
        p.error(f"--images must be >= 20, got {args.images}")
    if args.epochs is not None and args.epochs < 1:
        p.error(f"--epochs must be >= 1, got {args.epochs}")
    if args.data is not None and not (args.data / "models" / "models_info.json").is_file():
        p.error(f"--data {args.data}: no models/models_info.json (not a BOP dataset root)")


def train_config(args, **over):
    """The preset at the experiment's epochs (default ``DEFAULT_CPU_EPOCHS`` with ``cpu``) and
    seed, then ``over`` (``model={...}`` replaces network fields)."""
    from jaxell.nn.train import TRAIN_PRESETS, training_config

    epochs = args.epochs or (DEFAULT_CPU_EPOCHS if args.preset == "cpu" else None)
    epochs = epochs or TRAIN_PRESETS[args.preset].epochs
    return training_config(args.preset, epochs=epochs, seed=args.seed, **over)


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


def run_unit(obj, cfg, run_dir: Path, cache: Path, progress: bool = True) -> dict:
    """Train ``cfg`` on ``obj`` (resumable in ``run_dir``), score the best checkpoint on the
    test crops; cached in ``cache``. Returns the entry (test IoUs, curves, timings)."""
    if cache.is_file():
        return json.loads(cache.read_text())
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
    return (
        f"VGG-{m.depth} ×{m.width:g} on {m.input_size}-pixel crops, {cfg.epochs} epochs of "
        f"batches of {cfg.batch_size}, Adam {cfg.lr:g} halved {halve}, seed {cfg.seed}"
    )


def iou_cell(unit: dict) -> str:
    """ "mean ± standard error over the test crops" of a unit's IoU (crop sampling only: the
    run-to-run spread of training is not in it)."""
    iou = np.asarray(unit["test_iou"], np.float64)
    se = iou.std(ddof=1) / np.sqrt(len(iou)) if len(iou) > 1 else float("nan")
    return f"{iou.mean():.3f} ± {se:.3f}"


def markdown_table(head: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1000 else f"{v:.3g}"
        return str(v)

    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)
