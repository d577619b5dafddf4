"""Figures for reports: ellipses drawn on images, crop grids, cumulative error curves.

Images are RGB uint8; colours are RGB tuples. Files are written atomically.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence

import numpy as np

from jaxell.geometry import Ellipse, ellipse_points
from jaxell.io import write_bytes_atomic

__all__ = ["draw_ellipse", "crop_grid", "cumulative_plot", "save_png", "GREEN", "RED", "BLUE"]

GREEN, RED, BLUE = (40, 220, 40), (230, 40, 40), (60, 120, 255)


def draw_ellipse(image: np.ndarray, ellipse: Ellipse, color, thickness: int = 2) -> np.ndarray:
    """``image`` with ``ellipse`` (pixels, batch ``()``) drawn as a closed polyline (sub-pixel)."""
    import cv2

    pts = np.asarray(
        ellipse_points(
            Ellipse(
                *(np.asarray(x, np.float64) for x in (ellipse.center, ellipse.axes, ellipse.angle))
            ),
            96,
        )
    )
    shift = 4
    poly = np.round(pts * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    out = np.ascontiguousarray(image.copy())
    cv2.polylines(out, [poly], True, tuple(int(c) for c in color), thickness, cv2.LINE_AA, shift)
    return out


def crop_grid(
    images: Sequence[np.ndarray],
    boxes: np.ndarray,
    ellipses: Sequence[tuple[Ellipse, tuple]],
    size: int = 160,
    cols: int = 6,
    margin: float = 0.15,
) -> np.ndarray:
    """A grid of square crops around ``boxes (N, 4)`` with each ``(Ellipse (N,), colour)``
    drawn, for looking at predictions."""
    import cv2

    tiles = []
    for i, (im, b) in enumerate(zip(images, boxes, strict=True)):
        cx, cy = 0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])
        half = 0.5 * max(b[2] - b[0], b[3] - b[1]) * (1 + margin)
        s = size / (2 * half)
        M = np.array([[s, 0, size / 2 - s * cx], [0, s, size / 2 - s * cy]])
        tile = cv2.warpAffine(
            np.ascontiguousarray(im[..., :3]), M, (size, size), flags=cv2.INTER_LINEAR
        )
        for e, color in ellipses:
            ei = e[i]
            c = np.asarray(ei.center, np.float64)
            moved = Ellipse(
                np.array([s * c[0] + M[0, 2], s * c[1] + M[1, 2]]),
                np.asarray(ei.axes) * s,
                np.asarray(ei.angle),
            )
            tile = draw_ellipse(tile, moved, color, 2)
        tiles.append(tile)
    rows = -(-len(tiles) // cols)
    grid = np.full((rows * size, cols * size, 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        grid[r * size : (r + 1) * size, c * size : (c + 1) * size] = tile
    return grid


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError(f"could not encode {path}")
    write_bytes_atomic(path, buf.tobytes())


def cumulative_plot(
    curves: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    xlabel: str,
    xmax: float | None = None,
    title: str = "",
) -> None:
    """Fraction of samples with an error below x, one line per entry of ``curves``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=120)
    for name, err in curves.items():
        e = np.sort(np.asarray(err, np.float64))
        e = e[np.isfinite(e)]
        n = len(np.asarray(err))
        if n == 0:
            continue
        ax.step(np.concatenate([[0], e]), np.arange(len(e) + 1) / n, where="post", label=name)
    if xmax is not None:
        ax.set_xlim(0, xmax)
    ax.set_ylim(0, 1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of test images")
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())
