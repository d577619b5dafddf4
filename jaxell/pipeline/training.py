"""Training the per-instance ellipse regressors, and their predictions on views.

One network per object instance, as in the paper: ``train_object`` trains one from its
labelled views with the recipe of ``jaxell.nn.train`` (``TrainConfig.select``: ``"val"``, a
seeded sixth validates and picks the best checkpoint, ``validation_split``; ``"last"``, the
``cpu`` preset's, every view trains and the last epoch is the network); ``train_networks``
trains every instance of a scene model (resumable: a finished run is reused, with its record);
``load_networks`` reads them back. ``ellipse_data`` turns views and labels into the regressor's
data (``regressor_data``: one object of a BOP dataset as fit / validation / test data);
``predict_views`` predicts the ellipse of each view's box (``predict_boxes``: of other boxes of
the same images), every crop through the network in a few large calls; ``crop_ious`` scores a
network on unaugmented crops.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxell.data import read_image, read_rgb
from jaxell.data.views import ObjectView
from jaxell.geometry import Ellipse, Ellipsoid, ellipse_iou
from jaxell.io import write_json_atomic, write_text_atomic

__all__ = [
    "ellipse_data",
    "Trained",
    "PendingRun",
    "write_pending",
    "train_object",
    "train_networks",
    "load_networks",
    "predict_views",
    "predict_boxes",
    "validation_iou",
    "validation_text",
    "crop_ious",
    "RegressorData",
    "regressor_data",
    "RECORD",
]

#: The file of a run folder that records a finished network (``train_networks``).
RECORD = "record.json"


def ellipse_data(views: Sequence[ObjectView], labels: Ellipse, masks: bool = True):
    """``jaxell.nn.EllipseData`` of ``views`` with ``labels (N,)``: RGB images read from disk,
    the views' boxes, and (``masks`` and every view has one) the visible masks."""
    from jaxell.nn.augment import EllipseData

    images = [read_rgb(v.image_path) for v in views]
    mk = None
    if masks and all(v.mask_path is not None for v in views):
        mk = [read_image(v.mask_path) > 0 for v in views]
    boxes = np.stack([v.box for v in views])
    return EllipseData(images, boxes, labels, mk)


class Trained(NamedTuple):
    """A trained object regressor: its ``network`` (of the best checkpoint), the
    ``TrainResult``, the ``(fit, val)`` indices of its views, and, for a run trained in memory
    by a process of a multi-process run, the ``PendingRun`` process 0 writes (else None)."""

    network: object
    result: object
    split: tuple
    pending: PendingRun | None = None


@dataclasses.dataclass
class PendingRun:
    """A run trained in memory (``train(out_dir=None)``), to be written to ``run_dir`` as
    ``jaxell.nn.train`` writes one (``best/``, ``last/``, ``metrics.jsonl``) by
    ``write_pending``."""

    run_dir: Path
    config: object
    steps_per_epoch: int
    best_state: dict
    best_info: dict
    last_state: dict
    last_info: dict
    metrics: list


def write_pending(run: PendingRun) -> None:
    """Write a ``PendingRun`` (on the process that writes, process 0)."""
    import jax

    from jaxell.nn.train import Trainer

    trainer = Trainer(run.config, run.steps_per_epoch)
    out = Path(run.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, state, info in (("best", run.best_state, run.best_info),
                              ("last", run.last_state, run.last_info)):  # fmt: skip
        trainer.state = jax.device_put(state, trainer.replicated)
        trainer.save(out / name, info)
    text = "".join(json.dumps(m) + "\n" for m in run.metrics)
    write_text_atomic(out / "metrics.jsonl", text)


def validation_iou(v) -> float | None:
    """A ``TrainResult.best_iou`` as the records hold it (``best_val_iou``): None without a
    validation set (``TrainConfig.select == "last"``)."""
    return None if v is None or v < 0 else float(v)


def validation_text(ious) -> str:
    """The mean of the validation IoUs of some networks (``best_val_iou`` values, None for a
    network not validated: ``TrainConfig.select == "last"``) for a report: ``"0.912"``, or
    ``"–"`` when none was validated."""
    values = [v for v in np.ravel(np.asarray(ious, object)) if v is not None]
    return f"{np.mean(values):.3f}" if values else "–"


def train_object(
    views: Sequence[ObjectView],
    labels: Ellipse,
    config,
    run_dir,
    *,
    seed,
    samples: int | None = None,
    progress: bool = False,
) -> Trained:
    """One object's regressor trained on ``views`` with ``labels (N,)``, as the paper does.

    **Arguments:** `config`: a ``jaxell.nn.train.TrainConfig``; `run_dir`: the run's folder
    (resumed if it holds one); `seed`: of the validation split (``validation_split``; with
    ``config.select == "last"`` every view trains and none validates);
    `samples`: resample the fitting views to this many (with replacement when fewer, seeded
    by ``seed``) so that every object has the same steps per epoch and shares one
    compilation; `progress`: a progress bar per step.

    In a multi-process run (``jaxell.pipeline.distributed``) the run is trained in memory and
    returned as ``Trained.pending`` for process 0 to write (``write_pending``).
    ``ValueError`` if the fitting views do not fill one batch.
    """
    from jaxell.nn.predict import Network, load_network
    from jaxell.nn.train import train, validation_split
    from jaxell.pipeline.distributed import process_count

    data = ellipse_data(views, labels, masks=config.masking == "mask")
    if config.select == "last":  # the last epoch's weights: every view trains
        fit, val = np.arange(len(data)), np.arange(0)
    else:
        fit, val = validation_split(len(data), seed)
    if samples is not None:
        fit = np.random.default_rng(seed).choice(fit, samples, replace=len(fit) < samples)
    if len(fit) < config.batch_size:
        raise ValueError(
            f"{len(fit)} training crops (of {len(data)} views, {len(val)} validating) are fewer "
            f"than the batch size {config.batch_size}: use more images"
        )
    val_data = data.subset(val) if len(val) else None
    if process_count() == 1:
        result = train(data.subset(fit), val_data, config, run_dir, progress=progress)
        return Trained(load_network(Path(run_dir) / "best"), result, (fit, val))
    import jax

    result = train(data.subset(fit), val_data, config, None, progress=progress)
    state, last = result.best_state, jax.device_get(result.trainer.state)
    pending = PendingRun(
        Path(run_dir), config, len(fit) // config.batch_size, state, result.best_info, last,
        {"epoch": config.epochs - 1, "best_iou": result.best_iou, **result.metrics[-1]},
        result.metrics,
    )  # fmt: skip
    network = Network(config.model, state["params"], state["stats"])
    return Trained(network, result, (fit, val), pending)


def _labelled(ellipsoid: Ellipsoid, views: Sequence[ObjectView]):
    from jaxell.pipeline.objects import labelled

    return labelled(ellipsoid, views)


def train_networks(
    scene,
    views: Mapping[int, Sequence[ObjectView]],
    config,
    out_dir,
    *,
    seed: int = 0,
    samples: int | None = None,
    progress: bool = True,
) -> tuple[dict, dict]:
    """One network per instance of ``scene`` (a ``SceneModel``) that has views.

    **Arguments:** `views`: ``{object_id: [ObjectView]}``, each labelled by projecting the
    object's ellipsoid (views where it is not in front of the camera are dropped); `config`:
    the ``TrainConfig``; `out_dir`: runs go to ``out_dir/obj_<id>`` with ``record.json`` once
    finished (a finished run with the same config is reused, not retrained); `seed`: the
    validation split of object ``o`` is seeded by ``[seed, o]``; `samples`: see
    ``train_object``.

    **Returns:** ``(networks {object_id: Network}, records {object_id: dict})``; a record holds
    ``object_id``, ``category_id``, ``train_crops``, ``val_crops``, ``epochs``,
    ``best_val_iou`` and ``train_seconds``.
    """
    import jax
    from tqdm import tqdm

    from jaxell.nn.predict import Network, load_network
    from jaxell.pipeline import distributed as dist

    out_dir = Path(out_dir)
    q = scene.ellipsoids
    objs = [(i, int(o)) for i, o in enumerate(scene.object_ids) if int(o) in views]

    def finished(oid):
        path = out_dir / f"obj_{oid}" / RECORD
        if path.is_file():
            rec = json.loads(path.read_text())
            if rec.get("config") == config.to_json() and rec.get("samples") == samples:
                return rec["record"]
        return None

    def job(i, oid):
        t0 = time.perf_counter()
        ell = Ellipsoid(q.center[i], q.axes[i], q.rotation[i])
        kept, labels = _labelled(ell, views[oid])
        try:
            t = train_object(kept, labels, config, out_dir / f"obj_{oid}", seed=[seed, oid],
                             samples=samples)  # fmt: skip
        except ValueError as e:
            raise ValueError(f"object {oid}: {e}") from None
        record = {
            "object_id": oid,
            "category_id": int(scene.category_ids[i]),
            "train_crops": len(t.split[0]),
            "val_crops": len(t.split[1]),
            "epochs": config.epochs,
            "best_val_iou": validation_iou(t.result.best_iou),
            "train_seconds": time.perf_counter() - t0,
        }
        if t.pending is None:  # written as it finishes: a later run resumes after it
            write_record(oid, record)
        return record, t.network, t.pending

    def write_record(oid, record):
        entry = {"config": config.to_json(), "samples": samples, "record": record}
        write_json_atomic(out_dir / f"obj_{oid}" / RECORD, entry)

    # Process 0's view of out_dir decides what is left; the rest is shared round-robin.
    done = dist.broadcast({oid: r for _, oid in objs if (r := finished(oid)) is not None})
    todo = [(i, oid) for i, oid in objs if oid not in done]
    mine = [job(*todo[k]) for k in tqdm(dist.shard(len(todo)), desc="networks", unit="net",
                                        disable=not progress)]  # fmt: skip
    if dist.process_count() == 1:
        trained = mine
    else:
        # Networks travel as host arrays; process 0 writes the runs and the records.
        pack = lambda n: (n.config, *(jax.device_get(x) for x in (n.params, n.stats)))
        trained = dist.gather([(r, pack(n), p) for r, n, p in mine], len(todo))
        if dist.is_writer():
            for (_, oid), (record, _, pending) in zip(todo, trained, strict=True):
                write_pending(pending)
                write_record(oid, record)
        trained = [(r, Network(*n), p) for r, n, p in trained]
    nets = {oid: n for (_, oid), (_, n, _) in zip(todo, trained, strict=True)}
    records = {oid: r for (_, oid), (r, _, _) in zip(todo, trained, strict=True)}
    if done:
        if dist.process_count() == 1:
            loaded = {oid: load_network(out_dir / f"obj_{oid}" / "best") for oid in done}
        else:  # read by process 0, sent to the others
            loaded = dist.broadcast(
                {oid: pack(load_network(out_dir / f"obj_{oid}" / "best")) for oid in done}
                if dist.is_writer() else None
            )  # fmt: skip
            loaded = {oid: Network(*n) for oid, n in loaded.items()}
        nets.update(loaded)
        records.update(done)
    dist.barrier("jaxell.train_networks")
    order = [oid for _, oid in objs]
    return {o: nets[o] for o in order}, {o: records[o] for o in order}


def load_networks(folder, scene=None) -> dict:
    """``{object_id: Network}`` of the runs ``folder/obj_<id>/best`` (``train_networks``' layout),
    only the objects of ``scene`` when given. ``FileNotFoundError`` if the folder has none. In a
    multi-process run process 0 reads them and sends them to the others."""
    import jax

    from jaxell.nn.predict import Network, load_network
    from jaxell.pipeline import distributed as dist

    def read():
        folder_ = Path(folder)
        if not folder_.is_dir():
            raise FileNotFoundError(f"{folder_}: networks folder not found")
        wanted = None if scene is None else {int(o) for o in scene.object_ids}
        nets = {}
        for run in sorted(folder_.glob("obj_*")):
            oid = run.name[4:]
            if not oid.isdigit() or not (run / "best" / "train.json").is_file():
                continue
            if wanted is None or int(oid) in wanted:
                nets[int(oid)] = load_network(run / "best")
        if not nets:
            raise FileNotFoundError(f"{folder_}: no trained network (obj_<id>/best) found")
        return nets

    if dist.process_count() == 1:
        return read()
    packed = None
    if dist.is_writer():
        try:
            packed = {
                o: (n.config, *jax.device_get((n.params, n.stats))) for o, n in read().items()
            }
        except FileNotFoundError as e:
            packed = str(e)
    packed = dist.broadcast(packed)
    if isinstance(packed, str):
        raise FileNotFoundError(packed)
    return {o: Network(*n) for o, n in packed.items()}


def predict_views(views: Sequence[ObjectView], network, images=None, tta: int = 1) -> Ellipse:
    """The ellipse ``network`` predicts from each view's box crop, image pixels ``(N,)``.
    ``images``: the views' RGB images if already in memory (else read from disk); ``tta``:
    test-time views per box (``jaxell.nn.predict.predict_each``: every crop through the
    network in a few large calls)."""
    from jaxell.nn.predict import predict_each

    if images is None:
        images = [read_rgb(v.image_path) for v in views]
    return predict_each(images, np.stack([v.box for v in views]).reshape(-1, 4), network, tta)


def predict_boxes(network, images, boxes) -> Ellipse:
    """Ellipses ``(N,)`` in image pixels that ``network`` predicts from one box per image
    (``images``: N RGB uint8 images, ``boxes (N, 4)`` xyxy): ``predict_views`` for boxes other
    than the views' own."""
    from jaxell.nn.predict import predict_each

    return predict_each(images, boxes, network)


def crop_ious(predict, data, input_size: int) -> np.ndarray:
    """IoU ``(N,)`` of the ellipses a network predicts on the unaugmented ``input_size`` crops
    of ``data`` (``EllipseData``) with their labels, in crop coordinates (IoU is invariant to
    the crop's similarity, so it is the image IoU). ``predict``: uint8 crops ``(N, S, S, 3)`` →
    crop-normalised ``Ellipse (N,)`` (e.g. a ``Network``, or a trainer's outputs decoded)."""
    from jaxell.nn.augment import NO_AUGMENT, make_batch

    crops, labels, _, _ = make_batch(
        data, np.arange(len(data)), input_size, np.random.default_rng(0), NO_AUGMENT
    )
    pred = predict(crops)
    lab = Ellipse.create(labels.center, labels.axes, labels.angle, dtype=np.float32)
    pred = Ellipse.create(pred.center, pred.axes, pred.angle, dtype=np.float32)
    return np.asarray(ellipse_iou(pred, lab), np.float64)


@dataclasses.dataclass
class RegressorData:
    """One object's regressor data: ``fit``, ``val`` and ``test`` ``EllipseData``."""

    name: str
    fit: object
    val: object
    test: object


def regressor_data(
    root, split: str, obj_id: int, name: str, seed, masks: bool = False, min_frames: int = 20
) -> RegressorData:
    """One object of the BOP dataset ``root/split`` as the loss experiments train it: the
    preparation of ``jaxell.pipeline.split_object`` (seeded 50/50 split, ellipsoid from 3
    spread training views' boxes), every view labelled by projection, and the training views
    split by ``jaxell.nn.train.validation_split``."""
    from jaxell.nn.train import validation_split
    from jaxell.pipeline.objects import labelled, split_object

    obj = split_object(root, split, obj_id, seed, min_frames=min_frames)
    parts = []
    for vs in (obj.train, obj.test):
        vs, labels = labelled(obj.ellipsoid, vs)
        parts.append(ellipse_data(vs, labels, masks=masks))
    data, test = parts
    fit, val = validation_split(len(data), seed)
    return RegressorData(name, data.subset(fit), data.subset(val), test)
