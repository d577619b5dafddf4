"""Datasets and the scene model: BOP, 7-Scenes, COLMAP and reference-code readers, the
synthetic generator.

Every reader yields `CalibratedImage`s (world→camera pose, metres, pixel-centre origin) and
raises ``FileNotFoundError``/``ValueError`` naming the file and the key or line on bad input.
`ObjectView` (``views``) is one object instance in one calibrated image, what the per-object
procedure passes around; `BoxAnnotation` a box a person draws; `read_image` / `read_rgb` read
image files.

Names are imported on first use (PEP 562), so that ``python -m jaxell.data.scene`` runs its
module once and importing ``jaxell.data`` stays cheap.
"""

import importlib

_EXPORTS = {
    "BopDataset": "bop",
    "BopFrame": "bop",
    "BopObject": "bop",
    "models_info": "bop",
    "load_cameras": "colmap",
    "run_sfm": "colmap",
    "BoxAnnotation": "types",
    "EllipseLabel": "scene",
    "SceneModel": "scene",
    "annotate": "scene",
    "build_scene_model": "scene",
    "reconstruction_fit": "scene",
    "ObjectFit": "scene",
    "estimate_up": "scene",
    "load_box_annotations": "scene",
    "load_labels": "scene",
    "save_box_annotations": "scene",
    "save_labels": "scene",
    "SevenScenes": "sevenscenes",
    "load_reference_dataset": "reference",
    "save_reference_dataset": "reference",
    "undistort_model": "colmap",
    "undistort_image": "colmap",
    "CalibratedImage": "types",
    "read_image": "files",
    "read_rgb": "files",
    "ObjectView": "views",
    "object_views": "views",
    "frame_views": "views",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"jaxell.data.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxell.data' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
