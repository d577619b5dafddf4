"""Shared small problems for the nn tests (module-level, so compiled functions are reused)."""

import numpy as np

from jaxell.nn.augment import NO_AUGMENT
from jaxell.nn.model import ModelConfig
from jaxell.nn.toy import toy_object_data
from jaxell.nn.train import TrainConfig

#: The tiny network of the tests: VGG-11 at 1/8 width on 32-pixel crops.
TINY = ModelConfig(depth=11, width=0.125, input_size=32)

#: Overfitting 16 frames, one full batch per epoch.
OVERFIT = TrainConfig(
    model=TINY,
    epochs=120,
    batch_size=16,
    lr=3e-3,
    lr_halve_at=84,
    eval_every=120,
    augment=NO_AUGMENT,
    checkpoint_every=120,
)


def toy(n=16, seed=0, frame=96):
    return toy_object_data(np.random.default_rng(seed), n, frame=frame)
