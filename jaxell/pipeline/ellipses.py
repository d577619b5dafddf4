"""The ellipses of a frame's detections: one per candidate instance's network (the paper's
"Data association").

A detection of category ``c`` may be any instance of ``c`` in the scene model; the candidate
order is ``SceneModel.candidates`` (the ``h``-th instance of the category in scene order), the
order RANSAC reads ``Detections.ellipses`` in. ``predicted_ellipses`` runs every candidate's
network on the detection's box; ``with_predicted_ellipses`` returns the detections carrying
them. A candidate without a network, and the padding columns, get the box's inscribed ellipse.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from jaxell.detections import Detections
from jaxell.geometry import Ellipse, ellipse_from_box

__all__ = ["predicted_ellipses", "with_predicted_ellipses", "candidate_column"]


def predicted_ellipses(
    image: np.ndarray, detections: Detections, scene, networks: Mapping, tta: int = 1
):
    """``Ellipse (D, M)``, image pixels: detection ``d`` through the network of each candidate
    instance of its category (``networks``: ``{object_id: Network}``; ``scene``: a
    ``SceneModel``; ``image``: ``(H, W, 3)`` uint8 RGB; ``tta``: test-time views per box,
    ``jaxell.nn.predict.predict_ellipses``)."""
    from jaxell.nn.predict import predict_ellipses

    index, valid = scene.candidates(detections.categories)
    D, M = index.shape
    ins = ellipse_from_box(detections.boxes)
    center = np.repeat(np.asarray(ins.center)[:, None], M, 1)
    axes = np.repeat(np.asarray(ins.axes)[:, None], M, 1)
    angle = np.repeat(np.asarray(ins.angle)[:, None], M, 1)
    ids = np.asarray(scene.object_ids)
    for c in np.unique(detections.categories):
        rows = np.flatnonzero(detections.categories == c)
        cand = ids[index[rows[0], valid[rows[0]]]]
        cols = [(h, networks[int(o)]) for h, o in enumerate(cand) if int(o) in networks]
        if not cols or D == 0:
            continue
        e = predict_ellipses(image, detections.boxes[rows], [n for _, n in cols], tta=tta)
        for j, (h, _) in enumerate(cols):
            center[rows, h] = e.center[:, j]
            axes[rows, h] = e.axes[:, j]
            angle[rows, h] = e.angle[:, j]
    return Ellipse(center, axes, angle)


def with_predicted_ellipses(
    image: np.ndarray, detections: Detections, scene, networks: Mapping, tta: int = 1
) -> Detections:
    """``detections`` with ``ellipses = predicted_ellipses(...)`` (unchanged if empty)."""
    if not len(detections):
        return detections
    return Detections(
        detections.boxes,
        detections.categories,
        detections.scores,
        predicted_ellipses(image, detections, scene, networks, tta),
    )


def candidate_column(scene, category_id: int, object_id: int) -> int:
    """The column ``h`` of ``Detections.ellipses`` that holds instance ``object_id`` for a
    detection of ``category_id``; ``KeyError`` if the instance is not of that category."""
    index, valid = scene.candidates([category_id])
    ids = np.asarray(scene.object_ids)[index[0][valid[0]]]
    hit = np.flatnonzero(ids == object_id)
    if not len(hit):
        raise KeyError(f"object {object_id} is not an instance of category {category_id}")
    return int(hit[0])
