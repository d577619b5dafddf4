"""Ellipse prediction at test time: crop each detection, run each candidate network, map back.

``predict_ellipses(image, boxes, networks)`` returns one ellipse per (box, network) in image
pixels: the pose solvers try each detection against every object of a compatible category,
so every candidate object's network is run on every box (paper, "Data association").
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxell.geometry import Ellipse
from jaxell.nn.crops import crop_images, from_crop
from jaxell.nn.model import EllipseRegressor, ModelConfig, decode

__all__ = ["Network", "load_network", "predict_ellipses"]


@functools.lru_cache(maxsize=32)
def _forward(config: ModelConfig):
    """The jitted evaluation-mode forward of one network shape (shared by every ``Network``)."""
    abstract = nnx.eval_shape(lambda: EllipseRegressor(config))
    abstract.eval()
    graphdef = nnx.graphdef(abstract)

    def fwd(params, stats, images):
        model = nnx.merge(graphdef, params, stats, copy=True)
        return model(images.astype(jnp.float32) / 255.0)

    return jax.jit(fwd)


class Network:
    """A trained regressor in evaluation mode: ``net(crops (N, S, S, 3) uint8) -> Ellipse``."""

    def __init__(self, config: ModelConfig, params, stats):
        self.config = config
        self.params, self.stats = params, stats
        self._fwd = _forward(config)

    @staticmethod
    def from_trainer(trainer) -> Network:
        return Network(trainer.cfg.model, trainer.state["params"], trainer.state["stats"])

    def outputs(self, crops: np.ndarray) -> np.ndarray:
        """Raw outputs ``(N, k)``; batches are padded to a power of two to bound recompiles."""
        n = len(crops)
        m = 1 << max(0, (n - 1).bit_length())
        if m > n:
            crops = np.concatenate([crops, np.zeros((m - n, *crops.shape[1:]), crops.dtype)])
        return np.asarray(self._fwd(self.params, self.stats, jnp.asarray(crops)))[:n]

    def __call__(self, crops: np.ndarray) -> Ellipse:
        """Crop-normalised ellipses ``(N,)`` for uint8 crops ``(N, S, S, 3)``."""
        out = decode(jnp.asarray(self.outputs(crops)), self.config)
        return Ellipse(*(np.asarray(v) for v in (out.center, out.axes, out.angle)))


def load_network(path: str | Path) -> Network:
    """A network from a checkpoint folder written by ``jaxell.nn.train`` (``best`` or ``last``).

    If a save of that checkpoint was interrupted, the newest complete one it left
    (``path.tmp`` or ``path.old``) is read, without moving anything (training may be running).
    ``FileNotFoundError`` if there is none; ``ValueError`` naming the folder if its
    ``train.json`` or its arrays cannot be read.
    """
    from jaxell.nn.train import TrainConfig, abstract_state, newest_checkpoint, restore_state

    path = Path(path).absolute()
    hit = newest_checkpoint(path)
    if hit is None:
        if path.is_dir():
            raise ValueError(f"no jaxell checkpoint at {str(path)!r} (train.json missing)")
        raise FileNotFoundError(f"{path}: checkpoint folder not found")
    folder, info = hit
    try:
        cfg = TrainConfig.from_json(info["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"{folder / 'train.json'}: not a jaxell training configuration ({e!r})"
        ) from None
    state = restore_state(folder, abstract_state(cfg))
    return Network(cfg.model, state["params"], state["stats"])


def predict_ellipses(image: np.ndarray, boxes, networks: Network | Sequence[Network]) -> Ellipse:
    """Ellipses ``(n_boxes, n_networks)`` in image pixels (float64 NumPy fields).

    **Arguments:**
    - `image`: ``(H, W, 3)`` uint8, in the channel order the networks were trained on.
    - `boxes`: ``(n_boxes, 4)`` detections, xyxy pixels.
    - `networks`: one ``Network`` or a sequence of them (the candidate objects).

    Crops are made once per input size and each network runs once on all boxes.
    """
    nets = [networks] if isinstance(networks, Network) else list(networks)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if not nets:
        raise ValueError("networks must hold at least one network")
    crops: dict[int, np.ndarray] = {}
    parts = []
    for net in nets:
        s = net.config.input_size
        if s not in crops:
            crops[s] = crop_images(image, boxes, s)
        parts.append(
            net(crops[s])
            if len(boxes)
            else Ellipse(*(np.zeros((0,) + t) for t in ((2,), (2,), ())))
        )
    crop_e = Ellipse(
        *(np.stack([getattr(p, f) for p in parts], axis=1) for f in ("center", "axes", "angle"))
    )
    return from_crop(crop_e, boxes[:, None, :])
