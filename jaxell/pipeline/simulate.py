"""Detections made from the true boxes of the objects: what a detector would report.

``true_detections``: the views' boxes as they are (a perfect detector); ``frame_detections``:
those of BOP frames, for the categories of a scene model. ``simulate_detections``:
each box corner coordinate moved by N(0, jitter²) px, each true detection missed with
probability ``miss``, Poisson(``fp``) false positives added (uniform centre in the image,
side 20–150 px, a random category, score 0.5), boxes clipped to the image. ``perturb_boxes``:
every coordinate moved by ``h · unit`` with ``unit`` in [−1, 1] (the paper's Sec. 5.6 noise,
nested across ``h`` when the same ``unit`` is reused), clipped and kept ≥ 2 px.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from jaxell.data.views import ObjectView, frame_views
from jaxell.detections import Detections

__all__ = ["true_detections", "frame_detections", "simulate_detections", "perturb_boxes"]


def true_detections(views: Sequence[ObjectView]) -> Detections:
    """The views' boxes and categories, score 1: a perfect detector."""
    if not views:
        return Detections(np.zeros((0, 4)), np.zeros(0, int), np.zeros(0))
    return Detections(
        np.stack([v.box for v in views]),
        np.array([v.category_id for v in views]),
        np.ones(len(views)),
    )


def frame_detections(
    frames: Sequence, scene, min_visib: float = 0.0
) -> tuple[dict[str, Detections], dict[str, list[ObjectView]]]:
    """The ``true_detections`` of the ``BopFrame``s ``frames`` (a detector's output): their
    instances at least ``min_visib`` visible whose category is in ``scene`` (``SceneModel``),
    and those views (the instance of each detection, in order), both keyed by the image's file
    name (``image_path.name``)."""
    cats = {int(c) for c in scene.category_ids}
    views = {f.image_path.name: [v for v in frame_views(f, min_visib) if v.category_id in cats]
             for f in frames}  # fmt: skip
    return {n: true_detections(vs) for n, vs in views.items()}, views


def simulate_detections(
    views: Sequence[ObjectView],
    width: int,
    height: int,
    categories,
    rng: np.random.Generator,
    *,
    jitter: float = 2.0,
    miss: float = 0.1,
    fp: float = 0.3,
) -> Detections:
    """A detector's output for one image of ``width × height`` pixels whose visible objects are
    ``views`` (module docstring); false positives take a category among ``categories``."""
    if not (jitter >= 0 and 0 <= miss <= 1 and fp >= 0):
        raise ValueError(f"need jitter >= 0, miss in [0, 1], fp >= 0; got {jitter}, {miss}, {fp}")
    true_boxes = np.array([v.box for v in views], float).reshape(-1, 4)
    true_cats = np.array([v.category_id for v in views], int)
    keep = rng.uniform(size=len(true_boxes)) >= miss
    boxes = true_boxes[keep] + rng.normal(0.0, jitter, (int(keep.sum()), 4))
    cats = true_cats[keep]
    n_fp = int(rng.poisson(fp))
    c = rng.uniform([0, 0], [width, height], (n_fp, 2))
    s = rng.uniform(20, 150, (n_fp, 2))
    boxes = np.concatenate([boxes, np.concatenate([c - s / 2, c + s / 2], axis=1)])
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], -0.5, width - 0.5)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], -0.5, height - 0.5)
    cats = np.concatenate([cats, rng.choice(np.asarray(categories), n_fp)]).astype(int)
    ok = (boxes[:, 2] - boxes[:, 0] > 2) & (boxes[:, 3] - boxes[:, 1] > 2)
    scores = np.concatenate([np.ones(int(keep.sum())), np.full(n_fp, 0.5)])
    return Detections(boxes[ok], cats[ok], scores[ok])


def perturb_boxes(boxes: np.ndarray, unit: np.ndarray, h: float, width: int, height: int):
    """``boxes (N, 4)`` xyxy with every coordinate moved by ``h · unit`` (``unit`` in [−1, 1]),
    clipped to the image and kept at least 2 px wide and high."""
    b = boxes + h * unit
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], -0.5, width - 0.5)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], -0.5, height - 0.5)
    for lo, hi, limit in ((0, 2, width - 0.5), (1, 3, height - 0.5)):
        small = b[:, hi] - b[:, lo] < 2
        mid = np.clip(0.5 * (b[small, lo] + b[small, hi]), 0.5, limit - 1.0)
        b[small, lo], b[small, hi] = mid - 1, mid + 1
    return b
