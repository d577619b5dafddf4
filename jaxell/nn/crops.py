"""Square crops around detection boxes, and label normalisation to and from the crop.

The crop of a box is the square of side ``max(w, h)`` centred on the box (paper, "Network
architecture": forced square by the largest dimension, to avoid distortion), resampled to
``size × size`` pixels with bicubic interpolation; what falls outside the image is a constant.

Coordinates (DESIGN.md): image pixels with the origin at the centre of the top-left pixel.
A square box ``(x0, y0, x0 + s, y0 + s)`` spans the continuous region from ``x0`` to ``x0 + s``;
crop pixel ``u`` (centre) sits at image ``x0 + (u + ½) s / size``. Labels are *crop-normalised*:
``n = (x − x0) / s`` so the crop is [0, 1]² whatever ``size`` is, and semi-axes are fractions of
``s``. ``crop_homography`` is the map from image pixels to crop pixels; every warp (crop,
augmentation) is expressed as one such 3×3 matrix, so that labels follow it exactly through
``jaxell.geometry.transform_ellipse``.
"""

from __future__ import annotations

import cv2
import numpy as np

from jaxell.geometry import Ellipse

__all__ = [
    "square_boxes",
    "crop_homography",
    "normalise_homography",
    "warp",
    "crop_images",
    "to_crop",
    "from_crop",
]


def square_boxes(boxes_xyxy) -> np.ndarray:
    """Squares ``(N, 4)`` xyxy of side ``max(w, h)`` with the same centres as ``boxes (N, 4)``."""
    b = np.asarray(boxes_xyxy, np.float64)
    if b.ndim < 1 or b.shape[-1] != 4:
        raise ValueError(f"boxes must have shape (..., 4), got {b.shape}")
    w, h = b[..., 2] - b[..., 0], b[..., 3] - b[..., 1]
    if not np.all(np.isfinite(b)) or np.any(w <= 0) or np.any(h <= 0):
        raise ValueError("boxes must be finite with x1 > x0 and y1 > y0")
    s = np.maximum(w, h)
    cx, cy = 0.5 * (b[..., 0] + b[..., 2]), 0.5 * (b[..., 1] + b[..., 3])
    return np.stack([cx - s / 2, cy - s / 2, cx + s / 2, cy + s / 2], axis=-1)


def normalise_homography(size: int) -> np.ndarray:
    """``N (3, 3)`` from crop pixels to crop-normalised coordinates: ``n = (u + ½) / size``."""
    return np.array([[1 / size, 0, 0.5 / size], [0, 1 / size, 0.5 / size], [0, 0, 1.0]])


def crop_homography(square_xyxy, size: int) -> np.ndarray:
    """``M (..., 3, 3)`` from image pixels to the pixels of a ``size``-pixel crop of each square."""
    q = np.asarray(square_xyxy, np.float64)
    k = size / (q[..., 2] - q[..., 0])
    M = np.zeros(q.shape[:-1] + (3, 3))
    M[..., 0, 0] = k
    M[..., 1, 1] = k
    M[..., 0, 2] = -q[..., 0] * k - 0.5
    M[..., 1, 2] = -q[..., 1] * k - 0.5
    M[..., 2, 2] = 1.0
    return M


_INTERP = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}


def warp(image, M, size: int, interp: str = "cubic", fill=0) -> np.ndarray:
    """``image`` (H, W[, C]) seen through the homography ``M`` (image → crop pixels), ``size²``."""
    M = np.asarray(M, np.float64)
    flags = _INTERP[interp]
    value = fill if np.ndim(fill) else (fill,) * 4
    if np.allclose(M[2], (0, 0, 1)):
        return cv2.warpAffine(
            image, M[:2], (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT,
            borderValue=value,
        )  # fmt: skip
    return cv2.warpPerspective(
        image, M, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=value
    )


def crop_images(images, boxes_xyxy, size: int, fill=0) -> np.ndarray:
    """Square bicubic crops ``(N, size, size, 3)`` uint8 of ``images[i]`` around ``boxes[i]``.

    ``images`` is one image (H, W, 3) used for every box, or a sequence of N images.
    """
    boxes = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    M = crop_homography(square_boxes(boxes), size)
    one = isinstance(images, np.ndarray) and images.ndim == 3
    out = np.empty((len(boxes), size, size, 3), np.uint8)
    for i in range(len(boxes)):
        out[i] = warp(images if one else images[i], M[i], size, "cubic", fill)
    return out


def to_crop(ellipse: Ellipse, boxes_xyxy) -> Ellipse:
    """Ellipses in image pixels → normalised to the square crop of each box (NumPy, exact).

    A square crop is a similarity, so centre, axes and angle map in closed form.
    """
    q = square_boxes(boxes_xyxy)
    s = q[..., 2] - q[..., 0]
    c = np.asarray(ellipse.center, np.float64)
    return Ellipse(
        (c - q[..., :2]) / s[..., None],
        np.asarray(ellipse.axes, np.float64) / s[..., None],
        np.asarray(ellipse.angle, np.float64),
    )


def from_crop(ellipse: Ellipse, boxes_xyxy) -> Ellipse:
    """Inverse of ``to_crop``: crop-normalised ellipses → image pixels (the paper's scale-back)."""
    q = square_boxes(boxes_xyxy)
    s = q[..., 2] - q[..., 0]
    c = np.asarray(ellipse.center, np.float64)
    return Ellipse(
        c * s[..., None] + q[..., :2],
        np.asarray(ellipse.axes, np.float64) * s[..., None],
        np.asarray(ellipse.angle, np.float64),
    )
