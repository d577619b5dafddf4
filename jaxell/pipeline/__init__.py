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
- ``evaluation``: full 6-DoF localisation on a test set (the paper's Table 1 protocol: room or
  7-Scenes test sets, simulated detections, localisation scored per frame, headline metrics
  with intervals per group).
- ``simulate``: detections from true boxes (jitter, misses, false positives; box noise).
- ``scenes``: scene models from views with ground-truth boxes (the 3 views to annotate).
- ``deploy``: a user's own scene step by step (``sfm_cameras``, ``train_scene``,
  ``training_table``, ``localize_images``).
- ``alignment``: a reconstruction's frame (SfM's) against the truth's (``truth_cameras``,
  ``align_cameras``, ``reconstruction_errors``; their tables).
- ``truth_frame``: a scene's test poses scored in the truth frame (``localize_in_truth``,
  ``ellipse_ious``, ``truth_pose_intervals``, ``truth_pose_summary``,
  ``truth_pose_table``, ``localization_figure``).
- ``losses``: the paper's study of the loss embeddings: gradient norms in training
  (``gradient_stats``), losses against the IoU (``pair_study``, ``cached_pair_study``), the
  paper's ordering of the forms (``PAPER_FORM_ORDER``, ``paper_ordering``, ``FORM_LABELS``).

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
    "settings_key": "positions",
    "NOT_SETTINGS": "positions",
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
    "averaged": "positions",
    "replicate_difference": "positions",
    "summarise_objects": "positions",
    "ELLIPSOID_VARIANTS": "positions",
    "deformed": "positions",
    "ellipsoid_json": "positions",
    "ellipsoid_from_json": "positions",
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
    "validation_iou": "training",
    "validation_text": "training",
    "candidate_column": "ellipses",
    "predicted_ellipses": "ellipses",
    "with_predicted_ellipses": "ellipses",
    "localize_frames": "localization",
    "pose_record": "localization",
    "usable_detections": "localization",
    "PoseTestSet": "evaluation",
    "group_summaries": "evaluation",
    "localize_runs": "evaluation",
    "localize_test_set": "evaluation",
    "pose_difference": "evaluation",
    "pose_summary": "evaluation",
    "pose_table": "evaluation",
    "pose_verdicts": "evaluation",
    "read_test_detections": "evaluation",
    "room_test_set": "evaluation",
    "sevenscenes_test_set": "evaluation",
    "simulate_test_detections": "evaluation",
    "split_description": "evaluation",
    "trajectory_split": "evaluation",
    "frame_detections": "simulate",
    "perturb_boxes": "simulate",
    "simulate_detections": "simulate",
    "true_detections": "simulate",
    "cached_pair_study": "losses",
    "crop_ellipse_pairs": "losses",
    "gradient_stats": "losses",
    "pair_losses": "losses",
    "pair_study": "losses",
    "PAPER_FORM_ORDER": "losses",
    "FORM_LABELS": "losses",
    "paper_ordering": "losses",
    "annotation_views": "scenes",
    "registered_views": "scenes",
    "scene_from_views": "scenes",
    "QueryImage": "deploy",
    "localize_images": "deploy",
    "sfm_cameras": "deploy",
    "train_scene": "deploy",
    "training_table": "deploy",
    "align_cameras": "alignment",
    "alignment_table": "alignment",
    "reconstruction_table": "alignment",
    "reconstruction_errors": "alignment",
    "truth_cameras": "alignment",
    "TRUTH_POSE_HEADLINE": "truth_frame",
    "ellipse_ious": "truth_frame",
    "localization_figure": "truth_frame",
    "localize_in_truth": "truth_frame",
    "truth_pose_intervals": "truth_frame",
    "truth_pose_summary": "truth_frame",
    "truth_pose_table": "truth_frame",
    "truth_pose_rows": "truth_frame",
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
