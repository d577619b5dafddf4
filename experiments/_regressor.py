"""Shared by the loss experiments (``embedding_ablation``, ``loss_comparison``): one object's
regressor data, a training run under a given loss and its evaluation on the test crops.

Per object, as in ``experiments.linemod_position``: the frames are split ~50/50 into train and
test (seeded), the ellipsoid is reconstructed from the boxes of 3 well-spread training views,
every image is labelled by projecting it, a sixth of the training images validates (best
checkpoint). The test score is the exact IoU between the ellipse the best checkpoint predicts
from the (unaugmented) test crop and the projected ellipsoid, in crop coordinates: IoU is
invariant to the crop's similarity transform, so it is the image IoU.
"""

from __future__ import annotations

import argparse
import dataclasses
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
    """The preset with the experiment's epochs (lr halvings scaled) and seed, then ``over``."""
    from jaxell.nn.train import TRAIN_PRESETS

    cfg = TRAIN_PRESETS[args.preset]
    epochs = args.epochs or (DEFAULT_CPU_EPOCHS if args.preset == "cpu" else cfg.epochs)
    halve = cfg.lr_halve_at
    if halve is not None and epochs != cfg.epochs:
        halve = (halve,) if isinstance(halve, int) else halve
        halve = tuple(sorted({max(1, round(h * epochs / cfg.epochs)) for h in halve}))
    eval_every = min(cfg.eval_every, epochs)
    cfg = dataclasses.replace(
        cfg,
        epochs=epochs,
        lr_halve_at=halve,
        eval_every=eval_every,
        checkpoint_every=min(cfg.checkpoint_every, epochs),
        seed=args.seed,
    )
    model = over.pop("model", None)
    if model:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **model))
    return dataclasses.replace(cfg, **over)


def dataset_root(args) -> tuple[Path, list[tuple[int, str]]]:
    """The data root (generated when synthetic) and the ``(obj_id, name)`` to run."""
    from experiments.linemod_position import _resolve_objects

    synthetic = args.data is None
    root = DEFAULT_DATA if synthetic else args.data
    requested = args.objects
    if synthetic:
        from jaxell.data.synth import generate
        from jaxell.data.synth import objects as lib

        names = list(DEFAULT_OBJECTS) if requested is None else requested
        try:
            names = [lib.by_id(int(n)) if str(n).isdigit() else n for n in names]
            generate(
                "linemod",
                root,
                objects=names,
                images=args.images,
                seed=args.seed,
                split=args.split,
                progress=not args.no_progress,
            )
        except (KeyError, ValueError) as e:
            raise SystemExit(f"--objects: {e}") from None
        requested = list(DEFAULT_OBJECTS) if requested is None else requested
    return root, _resolve_objects(root, requested, synthetic)


@dataclasses.dataclass
class ObjectData:
    """One object's regressor data: fit / validation / test ``EllipseData``."""

    name: str
    fit: object
    val: object
    test: object


def object_data(root: Path, split: str, obj_id: int, name: str, seed: int) -> ObjectData:
    from jaxell.workflow import ellipse_data, labelled, split_object

    obj = split_object(root, split, obj_id, seed, min_frames=20)
    parts = []
    for fs in (obj.train, obj.test):
        fs, labels = labelled(obj.ellipsoid, fs)
        parts.append(ellipse_data(fs, labels, masks=False))
    data, test = parts
    # A sixth of the training images validates (best checkpoint), as the reference does.
    rng = np.random.default_rng(seed)
    val_idx = np.sort(rng.permutation(len(data))[: max(4, len(data) // 6)])
    fit_idx = np.setdiff1d(np.arange(len(data)), val_idx)
    return ObjectData(name, data.subset(fit_idx), data.subset(val_idx), test)


def run_unit(obj: ObjectData, cfg, run_dir: Path, cache: Path, progress: bool = True) -> dict:
    """Train ``cfg`` on ``obj`` (resumable in ``run_dir``), score the best checkpoint on the
    test crops; cached in ``cache``. Returns the entry (test IoUs, curves, timings)."""
    if cache.is_file():
        return json.loads(cache.read_text())
    from jaxell.geometry import Ellipse, ellipse_iou
    from jaxell.nn.augment import NO_AUGMENT, make_batch
    from jaxell.nn.model import decode
    from jaxell.nn.train import train

    t0 = time.perf_counter()
    res = train(obj.fit, obj.val, cfg, run_dir, progress=progress)
    trainer = res.trainer
    info = trainer.restore(run_dir / "best")
    crops, labels, _, _ = make_batch(
        obj.test,
        np.arange(len(obj.test)),
        cfg.model.input_size,
        np.random.default_rng(0),
        NO_AUGMENT,
    )
    pred = decode(np.asarray(trainer.predict(crops)), cfg.model)
    lab = Ellipse.create(labels.center, labels.axes, labels.angle, dtype=np.float32)
    pred = Ellipse.create(pred.center, pred.axes, pred.angle, dtype=np.float32)
    iou = np.asarray(ellipse_iou(pred, lab), np.float64)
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
