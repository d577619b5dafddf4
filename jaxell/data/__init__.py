"""Datasets and the scene model: BOP, 7-Scenes and COLMAP readers, the synthetic generator.

Every reader yields `CalibratedImage`s (world→camera pose, metres, pixel-centre origin) and
raises ``FileNotFoundError``/``ValueError`` naming the file and the key or line on bad input.
"""

from jaxell.data.bop import BopDataset, BopFrame, BopObject, models_info
from jaxell.data.colmap import load_cameras, run_sfm
from jaxell.data.scene import (
    BoxAnnotation,
    EllipseLabel,
    SceneModel,
    annotate,
    build_scene_model,
    estimate_up,
    load_box_annotations,
    load_labels,
    save_box_annotations,
    save_labels,
)
from jaxell.data.sevenscenes import SevenScenes
from jaxell.data.types import CalibratedImage

__all__ = [
    "BopDataset",
    "BopFrame",
    "BopObject",
    "BoxAnnotation",
    "CalibratedImage",
    "EllipseLabel",
    "SceneModel",
    "SevenScenes",
    "annotate",
    "build_scene_model",
    "estimate_up",
    "load_box_annotations",
    "load_cameras",
    "load_labels",
    "models_info",
    "run_sfm",
    "save_box_annotations",
    "save_labels",
]
