"""The paper's procedure as library functions, across ``data``, ``nn`` and ``pose``.

What the experiments and ``python -m jaxell`` call (nothing below this layer imports it):

- ``objects``: one object of a BOP dataset prepared as the paper's LINEMOD experiments do
  (split, ellipsoid from 3 spread views' boxes, labels, P1E camera positions).
- ``positions``: camera positions from one object over training seeds, as the position
  experiments run them (``position_object``, ``seed_positions``), with their bootstrap
  intervals, paired differences and report cells (``method_intervals``, ``summarise_objects``).
- ``training``: one regressor per object instance (``train_object``, ``train_networks``,
  ``load_networks``) and its predictions on views.
- ``ellipses``: the predicted ellipses of a frame's detections, one per candidate instance.
- ``localization``: many frames localised in one batched RANSAC (``localize_frames``).
- ``simulate``: detections from true boxes (jitter, misses, false positives; box noise).
- ``scenes``: scene models from views with ground-truth boxes (the 3 views to annotate).
- ``deploy``: a user's own scene step by step (``train_scene``, ``localize_images``).
- ``losses``: the paper's study of the loss embeddings against the IoU (``pair_study``).

Names are imported on first use, so ``import jaxell.pipeline`` stays cheap.
"""

import importlib

_EXPORTS = {
    "ObjectSplit": "objects",
    "evaluate_positions": "objects",
    "finite_or_none": "objects",
    "FRAME_FIELDS": "objects",
    "position_frames_json": "objects",
    "position_result_json": "objects",
    "linemod_dataset": "objects",
    "labelled": "objects",
    "model_sample": "objects",
    "noisy_orientations": "objects",
    "project_labels": "objects",
    "reconstruct_from_boxes": "objects",
    "resolve_objects": "objects",
    "split_frames": "objects",
    "split_object": "objects",
    "spread": "objects",
    "spread_views": "objects",
    "training_seeds": "positions",
    "seed_configs": "positions",
    "seed_runs": "positions",
    "cached_entry": "positions",
    "PositionObject": "positions",
    "position_object": "positions",
    "with_ellipsoid": "positions",
    "SeedNetwork": "positions",
    "train_seeds": "positions",
    "SeedPositions": "positions",
    "BASELINES": "positions",
    "seed_positions": "positions",
    "joined_results": "positions",
    "position_intervals": "positions",
    "method_intervals": "positions",
    "interval_table": "positions",
    "difference_table": "positions",
    "averaged": "positions",
    "replicate_difference": "positions",
    "summarise_objects": "positions",
    "ELLIPSOID_VARIANTS": "positions",
    "deformed": "positions",
    "ellipsoid_json": "positions",
    "ellipsoid_from_json": "positions",
    "interval_cell": "positions",
    "markdown_intervals": "positions",
    "verdict_line": "positions",
    "position_error_figure": "positions",
    "RegressorData": "training",
    "crop_ious": "training",
    "regressor_data": "training",
    "ellipse_data": "training",
    "load_networks": "training",
    "predict_boxes": "training",
    "predict_views": "training",
    "train_networks": "training",
    "train_object": "training",
    "candidate_column": "ellipses",
    "predicted_ellipses": "ellipses",
    "with_predicted_ellipses": "ellipses",
    "localize_frames": "localization",
    "pose_record": "localization",
    "usable_detections": "localization",
    "perturb_boxes": "simulate",
    "simulate_detections": "simulate",
    "true_detections": "simulate",
    "crop_ellipse_pairs": "losses",
    "pair_losses": "losses",
    "pair_study": "losses",
    "annotation_views": "scenes",
    "scene_from_views": "scenes",
    "QueryImage": "deploy",
    "localize_images": "deploy",
    "train_scene": "deploy",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"jaxell.pipeline.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxell.pipeline' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
