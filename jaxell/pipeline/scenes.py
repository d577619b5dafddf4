"""Scene models from views of objects: the paper's "boxes in ≥ 3 images" step, automated.

Where a dataset has ground-truth boxes (jaxell's synthetic scenes), ``registered_views``
collects every object's views in the frames a camera set holds (e.g. an SfM registration),
``annotation_views`` picks the 3 views a person would annotate (clearly visible, box clear of
the image border, cameras spread apart) and ``scene_from_views`` reconstructs one ellipsoid per
object from them (``jaxell.data.scene.build_scene_model``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from jaxell.data.types import BoxAnnotation
from jaxell.data.views import ObjectView, frame_views

__all__ = ["registered_views", "annotation_views", "scene_from_views", "ANNOTATE_VISIB"]

#: An annotated view shows at least this fraction of the object.
ANNOTATE_VISIB = 0.9


def registered_views(frames: Sequence, cameras: Mapping) -> dict[int, list[ObjectView]]:
    """``{object_id: [ObjectView]}``: the instances with a visible part (``visib_fract > 0``)
    of the ``BopFrame``s ``frames`` that ``cameras`` (``{file name: CalibratedImage}``, as
    ``sfm_cameras`` names them) holds, each seen through that camera, in frame order."""
    views: dict[int, list[ObjectView]] = {}
    for f in frames:
        if f.image_path.name in cameras:
            for v in frame_views(f, camera=cameras[f.image_path.name]):
                if v.visib_fract > 0:
                    views.setdefault(v.object_id, []).append(v)
    return views


def annotation_views(
    views: Sequence[ObjectView], k: int = 3, min_visib: float = ANNOTATE_VISIB
) -> list[ObjectView]:
    """``k`` views of one object to annotate, or ``[]`` if it has fewer than ``k``.

    Candidates: the views at least ``min_visib`` visible whose box stays 1 px clear of the
    image border (a box cut by the border is not the object's); if fewer than ``k``, the ``k``
    most visible views. Among them, the camera centres are spread by greedy farthest point
    from the most visible view (``jaxell.pipeline.spread``).
    """
    from jaxell.pipeline.objects import spread

    good = [
        v
        for v in views
        if v.visib_fract >= min_visib
        and v.box[0] > 1
        and v.box[1] > 1
        and v.box[2] < v.camera.width - 2
        and v.box[3] < v.camera.height - 2
    ]
    if len(good) < k:
        good = sorted(views, key=lambda v: -v.visib_fract)[: max(k, len(good))]
    if len(good) < k:
        return []
    C = np.stack([v.camera.center for v in good])
    return [good[i] for i in spread(C, k, int(np.argmax([v.visib_fract for v in good])))]


def scene_from_views(
    views: Mapping[int, Sequence[ObjectView]],
    k: int = 3,
    category_id_to_label: Mapping[int, str] | None = None,
    up=None,
    min_spread_deg: float | None = None,
):
    """One ellipsoid per object of ``views`` (``{object_id: [ObjectView]}``) from the boxes of
    its ``annotation_views``; ``min_spread_deg``: ``build_scene_model``'s (None: its default,
    ``DEFAULT_MIN_SPREAD_DEG``).

    **Returns:** ``(SceneModel, box annotations, object ids left out for lack of views)``.
    ``ValueError`` (from ``build_scene_model``) if the chosen views do not determine an
    ellipsoid.
    """
    from jaxell.data.scene import DEFAULT_MIN_FIT_IOU, DEFAULT_MIN_SPREAD_DEG, build_scene_model

    boxes, skipped, cameras = [], [], {}
    for oid in sorted(views):
        chosen = annotation_views(views[oid], k)
        if not chosen:
            skipped.append(int(oid))
        for v in chosen:
            cameras[v.camera.name] = v.camera
            boxes.append(
                BoxAnnotation(v.camera.name, int(oid), v.category_id, tuple(v.box.tolist()))
            )
    if not boxes:
        raise ValueError(f"no object has {k} views to annotate (left out: {skipped})")
    spread = DEFAULT_MIN_SPREAD_DEG if min_spread_deg is None else min_spread_deg
    scene = build_scene_model(cameras, boxes, category_id_to_label, up, DEFAULT_MIN_FIT_IOU, spread)
    return scene, boxes, skipped
