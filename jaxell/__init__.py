"""jaxell: object-based camera pose estimation from ellipsoids, in JAX.

The names a user calls, re-exported from where they live (imported on first use, so
``import jaxell`` stays cheap):

- scene model and data: ``SceneModel``, ``BoxAnnotation``, ``build_scene_model``, ``annotate``,
  ``CalibratedImage``, ``ObjectView``, ``Ellipse``, ``Ellipsoid`` (``jaxell.data``,
  ``jaxell.geometry``);
- detections: ``Detections``, ``load_detections``, ``save_detections`` (``jaxell.detections``);
- localisation: ``localize``, ``localize_batch``, ``LocalizeConfig``, ``Localization``
  (``jaxell.pose``), and ``localize_frames`` for many frames (``jaxell.pipeline``);
- the regressor: ``TrainConfig``, ``TRAIN_PRESETS``, ``training_config``, ``load_network``,
  ``predict_ellipses`` (``jaxell.nn``), ``train_networks``, ``load_networks``,
  ``predicted_ellipses`` (``jaxell.pipeline``).

``python -m jaxell --help`` lists the command-line steps for one's own scene.
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "BoxAnnotation": "jaxell.data.types",
    "CalibratedImage": "jaxell.data.types",
    "ObjectView": "jaxell.data.views",
    "SceneModel": "jaxell.data.scene",
    "annotate": "jaxell.data.scene",
    "build_scene_model": "jaxell.data.scene",
    "Ellipse": "jaxell.geometry",
    "Ellipsoid": "jaxell.geometry",
    "Detections": "jaxell.detections",
    "load_detections": "jaxell.detections",
    "save_detections": "jaxell.detections",
    "Localization": "jaxell.pose.ransac",
    "LocalizeConfig": "jaxell.pose.ransac",
    "localize": "jaxell.pose.ransac",
    "localize_batch": "jaxell.pose.ransac",
    "TRAIN_PRESETS": "jaxell.nn.train",
    "TrainConfig": "jaxell.nn.train",
    "training_config": "jaxell.nn.train",
    "load_network": "jaxell.nn.predict",
    "predict_ellipses": "jaxell.nn.predict",
    "localize_frames": "jaxell.pipeline.localization",
    "load_networks": "jaxell.pipeline.training",
    "train_networks": "jaxell.pipeline.training",
    "predicted_ellipses": "jaxell.pipeline.ellipses",
}

_SUBPACKAGES = (
    "data", "detections", "geometry", "hlo", "io", "metrics", "nn", "pipeline", "pose",
    "testing", "viz",
)  # fmt: skip

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBPACKAGES:
        value = importlib.import_module(f"jaxell.{name}")
    else:
        raise AttributeError(f"module 'jaxell' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + __all__)
