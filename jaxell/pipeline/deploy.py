"""A user's own scene, step by step (the paper's Sec. 4.1; the commands of ``python -m jaxell``).

1. ``sfm``: calibrate the images (``jaxell.data.colmap.run_sfm``; ``sfm_cameras``: cached, for
   a set of image files).
2. ``scene``: boxes around every object in ≥ 3 images → one ellipsoid each
   (``jaxell.data.scene.build_scene_model``).
3. ``label``: the ellipsoids projected into every calibrated image
   (``jaxell.data.scene.annotate``).
4. ``train``: one regressor per object instance on its labelled crops (``train_scene``: the
   crop box is the label's box, the reference's choice; augmentation makes the network robust
   to a detector's boxes).
5. ``localize``: a detector's boxes in new images → predicted ellipses → RANSAC
   (``localize_images``), written as poses and overlays by the CLI.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxell.data import read_rgb
from jaxell.data.views import label_views
from jaxell.detections import Detections
from jaxell.io import write_json_atomic
from jaxell.pose.ransac import LocalizeConfig

__all__ = ["sfm_cameras", "train_scene", "training_table", "QueryImage", "localize_images"]


def sfm_cameras(images: Sequence[Path], out_dir) -> tuple[dict, dict]:
    """Step 1, cached: the image files ``images`` (distinct file names) linked into
    ``out_dir/images`` and calibrated by ``run_sfm`` into ``out_dir``, once (``out_dir/done.json``
    marks a finished run; a later call only reads its model).

    **Returns:** ``({name: CalibratedImage}`` of the registered images, named by file name,
    ``{"model": folder relative to out_dir, "seconds": SfM wall time})``.
    """
    from jaxell.data.colmap import load_cameras, run_sfm

    out_dir = Path(out_dir)
    done = out_dir / "done.json"
    if done.is_file():
        info = json.loads(done.read_text())
    else:
        folder = out_dir / "images"
        folder.mkdir(parents=True, exist_ok=True)
        for path in images:
            link = folder / Path(path).name
            if not link.exists():
                os.symlink(Path(path).absolute(), link)
        t0 = time.perf_counter()
        model = run_sfm(folder, out_dir)
        info = {"model": str(model.relative_to(out_dir)), "seconds": time.perf_counter() - t0}
        write_json_atomic(done, info)
    cams = load_cameras(out_dir / info["model"], image_dir=out_dir / "images")
    return {c.name: c for c in cams}, info


def train_scene(
    scene,
    labels: Iterable,
    cameras: Iterable,
    config,
    out_dir,
    *,
    objects: Sequence[int] | None = None,
    seed: int = 0,
    samples: int | None = None,
    min_views: int = 8,
    progress: bool = True,
):
    """Step 4: one network per instance of ``scene`` from the ellipse ``labels``
    (``EllipseLabel``s) of the calibrated images ``cameras`` (with their files' ``path``).

    ``objects``: only these object ids (default all); an object with fewer than ``min_views``
    labelled views is left out (its record says ``"trained": false``). Runs go to
    ``out_dir/obj_<id>`` (``train_networks``; resumable; ``seed``, ``samples`` as there).
    **Returns:** ``(networks {object_id: Network}, records {object_id: dict})``. ``ValueError``
    naming an unknown object or a camera without its image file.
    """
    from jaxell.pipeline.training import train_networks

    cams = {}
    for c in cameras:
        if c.path is None:
            raise ValueError(f"camera {c.name!r} has no image file (give the image folder)")
        cams[c.name] = c
    wanted = [int(o) for o in scene.object_ids] if objects is None else [int(o) for o in objects]
    unknown = sorted(set(wanted) - {int(o) for o in scene.object_ids})
    if unknown:
        raise ValueError(f"objects {unknown} are not in the scene model")
    views: dict[int, list] = {o: [] for o in wanted}
    for v in label_views(labels, cams):
        if v.object_id in views:
            views[v.object_id].append(v)
    few = {o: len(vs) for o, vs in views.items() if len(vs) < min_views}
    nets, records = train_networks(
        scene, {o: vs for o, vs in views.items() if o not in few}, config, out_dir,
        seed=seed, samples=samples, progress=progress,
    )  # fmt: skip
    records = {o: {**r, "trained": True} for o, r in records.items()}
    records.update({o: {"object_id": o, "trained": False, "views": n} for o, n in few.items()})
    return nets, {o: records[o] for o in wanted}


def training_table(records: Mapping) -> list[str]:
    """The lines of a Markdown table of ``train_scene``'s ``records`` (``{object_id: dict}``):
    per object, its crops (fit + validation) and best validation mean IoU, or its labelled
    views where it was not trained."""
    from jaxell.pipeline.training import validation_text

    lines = ["| object | crops (fit + validation) | val IoU |", "|---|---|---|"]
    for oid, n in records.items():
        iou = validation_text([n["best_val_iou"]]) if n["trained"] else "not trained"
        crops = f"{n['train_crops']} + {n['val_crops']}" if n["trained"] else n["views"]
        lines.append(f"| {oid} | {crops} | {iou} |")
    return lines


class QueryImage:
    """An image to localise: its ``name`` (the detections' ``file_name``), its file ``path``
    and its intrinsics ``K (3, 3)``."""

    def __init__(self, name: str, path, K):
        self.name, self.path = str(name), Path(path)
        self.K = np.asarray(K, np.float64)
        if self.K.shape != (3, 3) or not np.all(np.isfinite(self.K)):
            raise ValueError(f"image {name!r}: K must be a finite 3x3 matrix, got {self.K.shape}")


def localize_images(
    images: Sequence[QueryImage],
    detections: Mapping[str, Detections],
    scene,
    networks: Mapping | None = None,
    config: LocalizeConfig | None = None,
    *,
    progress: bool = True,
):
    """Step 5: the camera pose of every image from its detections (``detections[name]``; an
    image without an entry has none) and the scene model, with the ellipses predicted by the
    candidate instances' ``networks`` (``{object_id: Network}``; None: inscribed ellipses).

    **Returns:** ``(localizations, detections with their ellipses, timing)``, one per image
    (``localize_frames``). In a multi-process run (``jaxell.pipeline.distributed``) each
    process reads and localises its share of the images and every process gets all results.
    """
    from tqdm import tqdm

    from jaxell.pipeline import distributed as dist
    from jaxell.pipeline.ellipses import with_predicted_ellipses
    from jaxell.pipeline.localization import localize_frames, merge_timings

    # In a multi-process run each process reads and localises its share of the images.
    mine = dist.shard(len(images))
    dets = []
    empty = Detections(np.zeros((0, 4)), np.zeros(0, int), np.zeros(0))
    for i in tqdm(mine, desc="ellipses", unit="image", disable=not progress or not networks):
        d = detections.get(images[i].name, empty)
        if networks:
            d = with_predicted_ellipses(read_rgb(images[i].path), d, scene, networks)
        dets.append(d)
    K = np.stack([images[i].K for i in mine]).reshape(-1, 3, 3)
    locs, timing = localize_frames(dets, scene, K, config, progress=progress, distributed=False)
    ms = timing.pop("ms")
    out = dist.gather(list(zip(locs, dets, ms, strict=True)), len(images))
    timing = merge_timings(dist.allgather(timing))
    timing["ms"] = [m for *_, m in out]
    return [loc for loc, *_ in out], [d for _, d, _ in out], timing
