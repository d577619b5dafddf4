"""Test poses of a user's scene scored in the truth's frame (jaxell's synthetic scenes).

The scene model lives in its own frame (SfM's); ``align_cameras`` gives the similarity to the
truth's. Here:

- ``localize_in_truth``: step 5 (``localize_images``) on test frames, each pose moved to the
  truth frame and scored (``truth_pose_rows``: position and rotation errors per frame);
- ``ellipse_ious``: the IoU of each detection's ellipse (predicted or inscribed) with its
  instance's projected ellipsoid, the quality of the pose's input;
- ``truth_pose_intervals``, ``truth_pose_summary`` (differences:
  ``jaxell.metrics.difference_table``): the ``TRUTH_POSE_HEADLINE`` metrics with 95 % bootstrap
  intervals (``jaxell.metrics.with_interval``), and the paired difference of two methods on the
  same frames (in words: ``jaxell.metrics.verdicts`` over ``TRUTH_POSE_HEADLINE``);
  ``truth_pose_table``: the summaries as a Markdown table. (The full-pose protocol's headline,
  valid fraction and median errors per group, is ``jaxell.pipeline.evaluation``'s.)
- ``localization_figure``: a test image with its detections' own ellipses and the ellipsoids at
  the estimated pose.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxell.detections import Detections
from jaxell.geometry import Ellipsoid

__all__ = [
    "truth_pose_rows",
    "localize_in_truth",
    "ellipse_ious",
    "TRUTH_POSE_HEADLINE",
    "truth_pose_intervals",
    "truth_pose_summary",
    "truth_pose_table",
    "localization_figure",
]


def truth_pose_rows(
    frames: Sequence, localizations: Sequence, detections: Sequence[Detections], similarity
) -> list[dict]:
    """One row per ``BopFrame`` of ``frames``, its ``Localization`` (in the scene model's frame)
    and the ``Detections`` it used: ``{"image": file name, "detections": count, "ok"}`` and,
    with a pose, ``position_error_m`` and ``rotation_error_deg`` of the pose moved by
    ``similarity`` ``(s, R, t)`` (``jaxell.geometry.similarity_camera``) against the frame's
    ``cam_*_w2c``, the pose itself (``R``, ``t``: lists, model frame) and its ``inliers``."""
    from jaxell.geometry import similarity_camera
    from jaxell.metrics import rotation_error_deg

    rows = []
    for f, d, loc in zip(frames, detections, localizations, strict=True):
        row = {"image": f.image_path.name, "detections": len(d), "ok": bool(loc.ok)}
        if loc.ok:
            R, C = similarity_camera(loc.R, loc.t, *similarity)
            C_true = -f.R_w2c.T @ f.t_w2c
            row["position_error_m"] = float(np.linalg.norm(C - C_true))
            row["rotation_error_deg"] = float(rotation_error_deg(R, f.R_w2c))
            row["R"], row["t"] = loc.R.tolist(), loc.t.tolist()
            row["inliers"] = int(np.sum(loc.inliers >= 0))
        rows.append(row)
    return rows


def localize_in_truth(
    frames: Sequence,
    detections: Mapping[str, Detections],
    scene,
    K,
    similarity,
    networks: Mapping | None = None,
    rows: list[dict] | None = None,
    config=None,
) -> tuple[list[dict], list[Detections]]:
    """Step 5 on the ``BopFrame``s ``frames`` (``localize_images`` with the intrinsics ``K
    (3, 3)``, ``detections`` keyed by file name, ``networks`` as there, ``config`` default
    ``LocalizeConfig(seed=0)``), scored in the truth frame (``truth_pose_rows``).

    ``rows``: the rows of an earlier run with the same inputs, reused as they are (only the
    detections' ellipses are predicted again). **Returns:** ``(rows, the detections with their
    ellipses)``, one per frame.
    """
    from jaxell.data import read_rgb
    from jaxell.pipeline.deploy import QueryImage, localize_images
    from jaxell.pipeline.ellipses import with_predicted_ellipses
    from jaxell.pose import LocalizeConfig

    if rows:
        if networks is None:
            return rows, [detections[f.image_path.name] for f in frames]
        return rows, [with_predicted_ellipses(read_rgb(f.image_path), detections[f.image_path.name],
                                              scene, networks) for f in frames]  # fmt: skip
    images = [QueryImage(f.image_path.name, f.image_path, K) for f in frames]
    config = LocalizeConfig(seed=0) if config is None else config
    locs, used, _ = localize_images(images, detections, scene, networks, config)
    return truth_pose_rows(frames, locs, used, similarity), used


def ellipse_ious(
    frames: Sequence,
    scene,
    ellipsoids: Ellipsoid,
    detections: Sequence[Detections],
    views: Mapping[str, Sequence],
) -> list[float]:
    """IoU of the ellipse each detection gets for its own instance (predicted by that
    instance's network, or inscribed in the box where ``Detections.ellipses`` is None) with the
    projection of the instance's ellipsoid (``ellipsoids (N,)``: ``scene``'s, in the truth
    frame) by the frame's true camera: the quality of the regressor's input to the pose.

    ``detections[i]`` are frame ``i``'s, in the order of its ``views[file name]``
    (``ObjectView``s, as ``frame_detections`` gives them); a view of an instance not in
    ``scene``, or whose ellipsoid does not project, is left out.
    """
    from jaxell.geometry import Ellipse, ellipse_from_box, ellipse_iou, project_ellipsoid
    from jaxell.pipeline.ellipses import candidate_column

    ious = []
    index = {int(o): n for n, o in enumerate(scene.object_ids)}
    for f, det in zip(frames, detections, strict=True):
        P = f.calibrated(name=f.image_path.name).P
        for d, v in enumerate(views[f.image_path.name]):
            n = index.get(v.object_id)
            if n is None:
                continue
            if det.ellipses is None:
                e = ellipse_from_box(det.boxes[d])
            else:
                e = det.ellipses[d, candidate_column(scene, v.category_id, v.object_id)]
            lab, ok = project_ellipsoid(ellipsoids[n], P)
            if bool(ok):
                e = Ellipse(*(np.asarray(x) for x in (e.center, e.axes, e.angle)))
                ious.append(float(ellipse_iou(e, lab)))
    return ious


#: The headline of the test poses: (metric, name in words, higher is better).
TRUTH_POSE_HEADLINE = (
    ("median_position_error_m", "median position error", False),
    ("median_rotation_error_deg", "median rotation error", False),
    ("within_20cm_20deg", "< 20 cm & 20°", True),
    ("within_10cm_10deg", "< 10 cm & 10°", True),
    ("ellipse_iou_mean", "ellipse IoU", True),
    ("ellipse_iou_gt_0.8", "IoU > 0.8", True),
)


def truth_pose_intervals(rows: Sequence[dict], ious: Sequence[float]) -> dict[str, tuple]:
    """``with_interval`` ``(interval, replicates)`` of each ``TRUTH_POSE_HEADLINE`` metric: over the
    frames' ``rows`` (``truth_pose_rows``; a frame without a pose: infinite errors) and over
    the detections' ellipse ``ious``; a metric without values is left out."""
    from jaxell.metrics import with_interval

    pe = np.array([r.get("position_error_m", np.inf) for r in rows])
    oe = np.array([r.get("rotation_error_deg", np.inf) for r in rows])
    iou = np.asarray(ious, np.float64)
    per = {
        "median_position_error_m": (pe, "median", 0),
        "median_rotation_error_deg": (oe, "median", 0),
        "within_20cm_20deg": (((pe < 0.2) & (oe < 20.0)).astype(np.float64), "mean", 0),
        "within_10cm_10deg": (((pe < 0.1) & (oe < 10.0)).astype(np.float64), "mean", 0),
        # Bootstrap seed 1 over the detections, 0 over the frames: methods are paired.
        "ellipse_iou_mean": (iou, "mean", 1),
        "ellipse_iou_gt_0.8": ((iou > 0.8).astype(np.float64), "mean", 1),
    }
    return {k: with_interval(v, stat, seed=b) for k, (v, stat, b) in per.items() if len(v)}


def truth_pose_summary(rows: Sequence[dict], intervals: Mapping[str, tuple]) -> dict:
    """``{"images", "localised", <each TRUTH_POSE_HEADLINE metric>: strict interval or None}``
    of the frames' ``rows`` and their ``truth_pose_intervals``."""
    from jaxell.metrics import strict

    return {
        "images": len(rows),
        "localised": int(sum(r["ok"] for r in rows)),
        **{
            k: strict(intervals[k][0]) if k in intervals else None
            for k, _, _ in TRUTH_POSE_HEADLINE
        },
    }


def truth_pose_table(summary: Mapping[str, dict]) -> list[str]:
    """The lines of a Markdown table of ``{method: truth_pose_summary}``: per method, the frames
    localised and each ``TRUTH_POSE_HEADLINE`` metric as ``value [lo, hi]`` (``∞`` for a None bound,
    ``–`` for a metric without values)."""
    lines = [
        "| ellipses | localised | median position (m) | median orientation (°) "
        "| < 20 cm & 20° | < 10 cm & 10° | ellipse IoU mean | IoU > 0.8 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    from jaxell.metrics import interval_text

    for m, v in summary.items():
        cells = " | ".join(interval_text(v[k]) for k, _, _ in TRUTH_POSE_HEADLINE)
        lines.append(f"| {m} | {v['localised']}/{v['images']} | {cells} |")
    return lines


def localization_figure(
    frame, scene, K, rows: Sequence[dict], detections: Detections, views: Sequence, path: Path
) -> None:
    """``frame``'s image as a PNG at ``path``: each detection's ellipse from its own
    instance's network (green; none where ``detections.ellipses`` is None; column 0 for an
    instance left out of ``scene``) and the scene's ellipsoids at the pose of the frame's row
    in ``rows`` (red; none without a pose). ``detections`` are in the order of ``views``
    (``ObjectView``s); ``K (3, 3)``: the intrinsics the pose was estimated with."""
    from jaxell.data import read_rgb
    from jaxell.pipeline.ellipses import candidate_column
    from jaxell.viz import localization_overlay, save_png

    own = None
    if detections.ellipses is not None:
        cols = []
        for v in views:
            try:
                cols.append(candidate_column(scene, v.category_id, v.object_id))
            except KeyError:  # an instance left out of the scene model
                cols.append(0)
        own = detections.ellipses[np.arange(len(detections)), np.asarray(cols, int)]
    row = next(r for r in rows if r["image"] == frame.image_path.name)
    R, t = (np.array(row["R"]), np.array(row["t"])) if row["ok"] else (None, None)
    save_png(path, localization_overlay(read_rgb(frame.image_path), scene, K, R, t, own))
