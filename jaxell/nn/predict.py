"""Ellipse prediction at test time: crop each detection, run each candidate network, map back.

``predict_ellipses(image, boxes, networks)`` returns one ellipse per (box, network) in image
pixels: the pose solvers try each detection against every object of a compatible category,
so every candidate object's network is run on every box (paper, "Data association").

Test-time augmentation (``tta=n``): each box is also cropped through ``n − 1`` fixed in-plane
rotations and shifts of the crop (``tta_homographies``, magnitudes inside the training
augmentation's), every prediction is mapped back to the image exactly (a conic maps to a
conic) and the ``n`` ellipses are averaged: the mean centre, the orientation and aspect of the
mean shape matrix Σ, and the geometric mean of their areas. The mean Σ alone is larger than
its parts whenever their orientations differ (√det of a mean of positive-definite matrices is
at least the mean of their √det: Minkowski's determinant inequality), and the area is what
sets the depth of a P1E position (docs/results/linemod_position.md, the levers: the scale
error lower on each of the main job's five objects).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxell.geometry import Ellipse, shape_matrix, transform_ellipse
from jaxell.nn.crops import (
    crop_homography,
    crop_images,
    from_crop,
    normalise_homography,
    square_boxes,
    warp,
)
from jaxell.nn.model import EllipseRegressor, ModelConfig, decode

__all__ = ["Network", "load_network", "predict_ellipses", "predict_each", "tta_homographies"]

#: In-plane rotations (degrees) and shifts (fractions of the crop side) of the test-time
#: views after the identity, in order: inside the training augmentation's ±30° and ±20/256.
_TTA_VIEWS = (
    (8.0, 0.0, 0.0), (-8.0, 0.0, 0.0), (0.0, 0.03, 0.03), (0.0, -0.03, -0.03),
    (0.0, 0.03, -0.03), (0.0, -0.03, 0.03), (16.0, 0.0, 0.0), (-16.0, 0.0, 0.0),
)  # fmt: skip


def tta_homographies(size: int, n: int) -> np.ndarray:
    """``(n, 3, 3)`` crop-pixel → crop-pixel maps of the test-time views: the identity, then
    ``_TTA_VIEWS`` (rotation about the crop centre, then shift), ``1 ≤ n ≤ 9``."""
    if not (isinstance(n, int | np.integer) and 1 <= n <= 1 + len(_TTA_VIEWS)):
        raise ValueError(f"tta must be an integer in [1, {1 + len(_TTA_VIEWS)}], got {n!r}")
    c = (size - 1) / 2
    out = [np.eye(3)]
    for deg, dx, dy in _TTA_VIEWS[: n - 1]:
        t = np.radians(deg)
        ct, st = np.cos(t), np.sin(t)
        R = np.array([[ct, -st, c - ct * c + st * c], [st, ct, c - st * c - ct * c], [0, 0, 1]])
        T = np.array([[1, 0, dx * size], [0, 1, dy * size], [0, 0, 1.0]])
        out.append(T @ R)
    return np.stack(out)


def _fields(e: Ellipse) -> tuple:
    return e.center, e.axes, e.angle


def _mean_ellipse(e: Ellipse, axis: int) -> Ellipse:
    """The mean of ellipses along ``axis`` (NumPy float64): mean centre, the orientation and
    aspect ratio of the mean shape matrix, the geometric mean of the areas (``π a b``)."""
    c = np.asarray(e.center, np.float64).mean(axis)
    S = np.asarray(shape_matrix(e), np.float64).mean(axis)
    w, v = np.linalg.eigh(S)  # ascending
    axes = np.sqrt(np.maximum(w[..., ::-1], 0.0))
    log_ab = np.log(np.asarray(e.axes, np.float64)).sum(-1).mean(axis)
    axes = axes * np.exp(0.5 * (log_ab - np.log(axes).sum(-1)))[..., None]
    major = v[..., :, 1]
    angle = np.arctan2(major[..., 1], major[..., 0])
    angle = (angle + np.pi / 2) % np.pi - np.pi / 2
    return Ellipse(c, axes, angle)


#: Bytes of crops per forward call of ``Network.outputs``: 32 crops of 64 px, 2 of 256 px. The
#: cpu preset's forward of 1782 crops of 64 px (the main job's ~200 test boxes × 9 views) took
#: 3.2 / 2.9 / 4.3 / 4.5 / 4.5 / 5.6 s in chunks of 16 / 32 / 64 / 128 / 256 / 1024 crops on this
#: 2-core CPU: the activations of larger chunks leave the caches.
_CHUNK_BYTES = 32 * 64 * 64 * 3


@functools.lru_cache(maxsize=32)
def _forward(config: ModelConfig):
    """The jitted evaluation-mode forward of one network shape (shared by every ``Network``)."""
    abstract = nnx.eval_shape(lambda: EllipseRegressor(config))
    abstract.eval()
    graphdef = nnx.graphdef(abstract)

    def fwd(params, stats, images, obj):
        model = nnx.merge(graphdef, params, stats, copy=True)
        return model(images.astype(jnp.float32) / 255.0, obj)

    return jax.jit(fwd)


class Network:
    """A trained regressor in evaluation mode: ``net(crops (N, S, S, 3) uint8) -> Ellipse``.

    ``head``: the object this network predicts for, when ``config.objects > 1`` (a shared
    backbone); ``for_object(k)`` gives the same weights with another head.
    """

    def __init__(self, config: ModelConfig, params, stats, head: int = 0):
        if not (isinstance(head, int | np.integer) and 0 <= head < config.objects):
            raise ValueError(f"head must be in [0, {config.objects}), got {head!r}")
        self.config = config
        self.params, self.stats = params, stats
        self.head = int(head)
        self._fwd = _forward(config)

    @staticmethod
    def from_trainer(trainer, head: int = 0) -> Network:
        return Network(trainer.cfg.model, trainer.state["params"], trainer.state["stats"], head)

    def for_object(self, head: int) -> Network:
        """This network's weights, predicting for object head ``head``."""
        return Network(self.config, self.params, self.stats, head)

    def outputs(self, crops: np.ndarray) -> np.ndarray:
        """Raw outputs ``(N, k)``: in chunks of at most ``_CHUNK_BYTES`` of crops (a power of
        two of them), the last padded to a power of two to bound recompiles."""
        n = len(crops)
        per = max(1, int(np.prod(crops.shape[1:])) * crops.dtype.itemsize)
        step = 1 << max(0, (_CHUNK_BYTES // per).bit_length() - 1)
        out = []
        for i in range(0, n, step) or [0]:
            c = crops[i : i + step]
            k = len(c)
            m = 1 << max(0, (k - 1).bit_length())
            if m > k:
                c = np.concatenate([c, np.zeros((m - k, *c.shape[1:]), c.dtype)])
            obj = jnp.full((len(c),), self.head, jnp.int32)
            out.append(np.asarray(self._fwd(self.params, self.stats, jnp.asarray(c), obj))[:k])
        return np.concatenate(out)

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


def predict_ellipses(
    image: np.ndarray, boxes, networks: Network | Sequence[Network], tta: int = 1
) -> Ellipse:
    """Ellipses ``(n_boxes, n_networks)`` in image pixels (float64 NumPy fields).

    **Arguments:**
    - `image`: ``(H, W, 3)`` uint8, in the channel order the networks were trained on.
    - `boxes`: ``(n_boxes, 4)`` detections, xyxy pixels.
    - `networks`: one ``Network`` or a sequence of them (the candidate objects).
    - `tta`: views per box (1: the crop alone; see the module docstring).

    Crops are made once per input size and each network runs once on all boxes.
    """
    nets = [networks] if isinstance(networks, Network) else list(networks)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if not nets:
        raise ValueError("networks must hold at least one network")
    if tta != 1:
        return _predict_tta(image, boxes, nets, tta)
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


def _tta_views(image, boxes, s: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` test-time crops of each of the ``B`` boxes of ``image``, ``(B·n, s, s, 3)``
    uint8, and the maps back from their crop-normalised coordinates to image pixels
    ``(B, n, 3, 3)``."""
    A = tta_homographies(s, n)
    M = crop_homography(square_boxes(boxes), s)  # (B, 3, 3)
    H = A[None] @ M[:, None]  # (B, n, 3, 3) image → crop pixels
    crops = np.stack([warp(image, H[b, k], s) for b in range(len(boxes)) for k in range(n)])
    return crops, np.linalg.inv(normalise_homography(s) @ H)


def _tta_mean(e: Ellipse, back: np.ndarray) -> Ellipse:
    """Crop-normalised predictions ``(B·n,)`` of ``_tta_views``' crops → the mean of each box's
    ``n`` views in image pixels ``(B,)`` (``back (B, n, 3, 3)``)."""
    shape = back.shape[:2]
    e = Ellipse(*(np.asarray(v, np.float64).reshape(shape + v.shape[1:]) for v in _fields(e)))
    img, _ = transform_ellipse(e, back)
    return _mean_ellipse(Ellipse(*(np.asarray(v) for v in _fields(img))), axis=1)


def _predict_tta(image, boxes, nets: list, n: int) -> Ellipse:
    """``predict_ellipses`` with ``n`` views per box (arguments already checked there)."""
    if len(boxes) == 0:
        return Ellipse(*(np.zeros((0, len(nets)) + t) for t in ((2,), (2,), ())))
    parts = []
    views: dict[int, tuple] = {}
    for net in nets:
        s = net.config.input_size
        if s not in views:
            views[s] = _tta_views(image, boxes, s, n)
        crops, back = views[s]
        parts.append(_tta_mean(net(crops), back))
    return Ellipse(
        *(np.stack([getattr(p, f) for p in parts], axis=1) for f in ("center", "axes", "angle"))
    )


def predict_each(images: Sequence[np.ndarray], boxes, network, tta: int = 1) -> Ellipse:
    """One box per image: the ellipses ``(N,)`` in image pixels (float64 NumPy fields) that
    ``network`` predicts from box ``boxes[i]`` (``(N, 4)`` xyxy) of ``images[i]`` (N RGB uint8
    images), ``tta`` views each — ``predict_ellipses(images[i], boxes[i:i + 1], network,
    tta)[:, 0]`` for every ``i``, but with every crop through the network in a few large calls
    (``Network.outputs``' chunks), which changes the last bits of the outputs."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(images) != len(boxes):
        raise ValueError(f"images and boxes must pair up, got {len(images)} and {len(boxes)}")
    s = network.config.input_size
    if tta == 1 or len(boxes) == 0:
        tta_homographies(s, tta)  # checks tta
        e = from_crop(network(crop_images(images, boxes, s)), boxes)
        return Ellipse(*(np.asarray(v, np.float64) for v in _fields(e)))
    views = [_tta_views(im, b[None], s, tta) for im, b in zip(images, boxes, strict=True)]
    crops = np.concatenate([v[0] for v in views])
    return _tta_mean(network(crops), np.concatenate([v[1] for v in views]))
