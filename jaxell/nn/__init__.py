"""The 3D-aware ellipse regressor: network, losses, crops and augmentation, training, prediction.

Entry points for the experiments:

- ``EllipseData``: one object's frames, boxes, ellipse labels (image pixels), optional masks.
- ``jaxell.nn.train.train(train_data, val_data, TRAIN_PRESETS["cpu"], out_dir)`` (or
  ``python -m jaxell.nn.train``; not re-exported here, where ``train`` is the module): one
  network per object, checkpoints in ``out_dir/best`` and ``last``; the recipe every entry
  point runs it with: ``training_config`` (a preset at other epochs, its learning-rate halvings
  moved in proportion) and ``validation_split`` (a seeded sixth validates, where
  ``TrainConfig.select == "val"``; the ``cpu`` preset's ``"last"`` trains on every view).
- ``load_network(out_dir / "best")`` and ``predict_ellipses(image, boxes, networks)``: one
  ellipse per (box, network), image pixels.
"""

import importlib

# Lazy: ``python -m jaxell.nn.train`` must not find its module imported by the package first,
# and ``import jaxell.nn`` stays cheap.
_WHERE = {
    "AugmentConfig": "augment",
    "Backgrounds": "augment",
    "EllipseData": "augment",
    "NO_AUGMENT": "augment",
    "make_batch": "augment",
    "multibin_loss": "losses",
    "sampling_loss": "losses",
    "EllipseRegressor": "model",
    "ModelConfig": "model",
    "PRESETS": "model",
    "decode": "model",
    "Network": "predict",
    "load_network": "predict",
    "predict_ellipses": "predict",
    "TRAIN_PRESETS": "train",
    "TrainConfig": "train",
    "TrainResult": "train",
    "training_config": "train",
    "validation_split": "train",
}


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f"jaxell.nn.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'jaxell.nn' has no attribute {name!r}")


__all__ = [
    "AugmentConfig",
    "Backgrounds",
    "EllipseData",
    "EllipseRegressor",
    "ModelConfig",
    "NO_AUGMENT",
    "Network",
    "PRESETS",
    "TRAIN_PRESETS",
    "TrainConfig",
    "TrainResult",
    "decode",
    "load_network",
    "make_batch",
    "multibin_loss",
    "predict_ellipses",
    "sampling_loss",
    "training_config",
    "validation_split",
]
