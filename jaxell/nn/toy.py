"""A small synthetic object for tests and for sizing the ``cpu`` preset (until real data lands).

Each frame shows one textured, elongated and asymmetric planar object (a bar with a handle
and stripes) seen through a random homography (scale, rotation, translation and a mild
perspective) over a procedural background. Its label is a fixed ellipse of the object's own
plane mapped by the same homography (exact, ``transform_ellipse``), so, as for a projected
ellipsoid, it is neither the box's inscribed ellipse nor the object's silhouette, and the
network must read the orientation from the appearance.
"""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from jaxell.geometry import Ellipse, transform_ellipse
from jaxell.nn.augment import EllipseData, procedural_texture

__all__ = ["toy_object_data", "TOY_MODEL_ELLIPSE"]

_CANVAS = 128
#: The label ellipse in the object's canvas pixels: centre, semi-axes, angle.
TOY_MODEL_ELLIPSE = ((64.0, 60.0), (58.0, 30.0), 0.12)
#: Corners of a box around the object's drawing, canvas pixels.
_EXTENT = np.array([[-3.0, 40.0], [115.0, 40.0], [115.0, 113.0], [-3.0, 113.0]])


def _object_rgba() -> np.ndarray:
    s = _CANVAS
    rgba = np.zeros((s, s, 4), np.uint8)
    y, x = np.mgrid[0:s, 0:s]
    # Body: a long rounded bar, with a colour gradient along it and stripes across it.
    body = np.zeros((s, s), np.uint8)
    cv2.rectangle(body, (14, 44), (114, 76), 255, -1)
    cv2.circle(body, (14, 60), 16, 255, -1)
    # Handle under the right end, and a notch on the left: no symmetry.
    cv2.rectangle(body, (84, 76), (102, 112), 255, -1)
    cv2.circle(body, (30, 44), 7, 0, -1)
    t = x / s
    rgba[..., 0] = (40 + 190 * t).astype(np.uint8)
    rgba[..., 1] = (200 - 150 * t).astype(np.uint8)
    rgba[..., 2] = np.where((x // 9) % 3 == 0, 230, 60).astype(np.uint8)
    rgba[..., 3] = body
    cv2.circle(rgba, (106, 58), 6, (250, 250, 40, 255), -1)
    return rgba


def toy_object_data(
    rng: np.random.Generator,
    n: int,
    frame: int = 160,
    scale: tuple[float, float] = (0.35, 0.8),
    perspective: float = 0.08,
    box_noise: float = 0.0,
) -> EllipseData:
    """``n`` frames ``(n, frame, frame, 3)`` of the toy object, with boxes, labels and masks.

    **Arguments:**
    - `scale`: range of the object's size as a fraction of the frame.
    - `perspective`: corner jitter of the object's homography, fraction of its size.
    - `box_noise`: each box corner moves by up to this fraction of the box size (detections).
    """
    obj = _object_rgba()
    src = np.array([[0, 0], [_CANVAS, 0], [_CANVAS, _CANVAS], [0, _CANVAS]], np.float64)
    images = np.empty((n, frame, frame, 3), np.uint8)
    masks = np.empty((n, frame, frame), bool)
    Hs = np.empty((n, 3, 3))
    for i in range(n):
        k = rng.uniform(*scale) * frame / _CANVAS
        t = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) * k
        dst = (src - _CANVAS / 2) @ R.T
        dst += rng.uniform(-1, 1, (4, 2)) * perspective * k * _CANVAS
        H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
        # Translate so that the object's extent (not the canvas') lies inside the frame.
        q = np.c_[_EXTENT, np.ones(4)] @ H.T
        q = q[:, :2] / q[:, 2:]
        lo, hi = q.min(0), q.max(0)
        shift = rng.uniform(-lo, frame - hi) if np.all(hi - lo < frame) else (frame - lo - hi) / 2
        H = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1]]) @ H
        Hs[i] = H
        warped = cv2.warpPerspective(obj, H, (frame, frame), flags=cv2.INTER_LINEAR)
        alpha = warped[..., 3:].astype(np.float32) / 255.0
        bg = procedural_texture(rng, frame).astype(np.float32)
        images[i] = np.clip(alpha * warped[..., :3] + (1 - alpha) * bg + 0.5, 0, 255).astype(
            np.uint8
        )
        masks[i] = alpha[..., 0] >= 0.5
    boxes = np.empty((n, 4))
    for i in range(n):
        ys, xs = np.nonzero(masks[i])
        b = np.array([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
        w, h = b[2] - b[0], b[3] - b[1]
        b += rng.uniform(-1, 1, 4) * box_noise * np.array([w, h, w, h])
        boxes[i] = b
    (c, a, ang) = TOY_MODEL_ELLIPSE
    model = Ellipse.create(np.tile(c, (n, 1)), np.tile(a, (n, 1)), np.full(n, ang), jnp.float32)
    lab, valid = transform_ellipse(model, jnp.asarray(Hs, jnp.float32))
    if not bool(np.all(np.asarray(valid))):
        raise RuntimeError("toy object: a label is not an ellipse (perspective too strong)")
    lab = Ellipse(*(np.asarray(v, np.float64) for v in (lab.center, lab.axes, lab.angle)))
    return EllipseData(images, boxes, lab, masks)
