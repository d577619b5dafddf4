"""Figures for reports: ellipses drawn on images, crop grids, localisation overlays, curves.

Images are RGB uint8; colours are RGB tuples. Files are written atomically (``save_png``,
``save_figure``); ``pyplot()`` is matplotlib's pyplot on the file-only ``Agg`` backend.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence

import numpy as np

from jaxell.geometry import Ellipse, ellipse_points
from jaxell.io import write_bytes_atomic

__all__ = [
    "draw_ellipse",
    "crop_grid",
    "localization_overlay",
    "cumulative_plot",
    "frame_error_plot",
    "step_curves",
    "scatter_panels",
    "pyplot",
    "save_figure",
    "save_png",
    "GREEN",
    "RED",
    "BLUE",
]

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
    """Write an RGB uint8 image as PNG, atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError(f"could not encode {path}")
    write_bytes_atomic(path, buf.tobytes())


def pyplot():
    """``matplotlib.pyplot`` on the ``Agg`` backend (figures are only written to files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | os.PathLike) -> None:
    """Write a matplotlib figure as PNG, atomically, and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    pyplot().close(fig)
    write_bytes_atomic(path, buf.getvalue())


def localization_overlay(
    image: np.ndarray,
    scene,
    K,
    R=None,
    t=None,
    ellipses: Ellipse | None = None,
    max_width: int | None = 512,
) -> np.ndarray:
    """A localised image: the scene's ellipsoids projected at the estimated pose ``(R, t)``
    (red; none without a pose) and ``ellipses`` (green, e.g. each detection's predicted ellipse,
    any batch shape), shrunk to ``max_width`` pixels when wider."""
    from jaxell.geometry import project_ellipsoid, projection_matrix

    canvas = np.ascontiguousarray(image[..., :3]).copy()
    if ellipses is not None:
        flat = Ellipse(*(np.asarray(x).reshape((-1,) + np.shape(x)[len(ellipses.shape) :])
                         for x in (ellipses.center, ellipses.axes, ellipses.angle)))  # fmt: skip
        for e in range(len(flat.angle)):
            canvas = draw_ellipse(canvas, flat[e], GREEN)
    if R is not None:
        P = np.asarray(projection_matrix(np.asarray(K), np.asarray(R), np.asarray(t)))
        n = len(scene)
        e, ok = project_ellipsoid(scene.ellipsoids, np.broadcast_to(P, (n, 3, 4)))
        for i in np.flatnonzero(np.asarray(ok)):
            canvas = draw_ellipse(canvas, e[i], RED)
    if max_width is not None and canvas.shape[1] > max_width:
        import cv2

        f = max_width / canvas.shape[1]
        canvas = cv2.resize(canvas, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    return canvas


def cumulative_plot(
    curves: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    xlabel: str,
    xmax: float | None = None,
    title: str = "",
) -> None:
    """Fraction of samples with an error below x, one line per entry of ``curves``."""
    fig, ax = pyplot().subplots(figsize=(5.5, 4.0), dpi=120)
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
    save_figure(fig, path)


def frame_error_plot(
    per_method: Mapping[str, Sequence[dict]],
    path: str | os.PathLike,
    title: str = "",
    limits: tuple[float, float] = (0.2, 20.0),
    shaded=None,
) -> None:
    """Per-frame position and orientation errors, one line per method (log scale; a frame
    without a pose, error None, is drawn at the top). ``per_method``: ``{method: [row]}`` with
    ``position_error_m`` and ``rotation_error_deg`` per row; ``limits``: the dashed (m, °)
    lines; ``shaded``: a boolean per frame, shaded grey (e.g. the far test views)."""
    fig, axs = pyplot().subplots(2, 1, figsize=(7.0, 5.0), dpi=100, sharex=True)
    keys = (("position_error_m", "position error (m)", limits[0]),
            ("rotation_error_deg", "orientation error (°)", limits[1]))  # fmt: skip
    for ax, (key, label, limit) in zip(axs, keys, strict=True):
        top = 1.0
        for rows in per_method.values():
            v = np.array([np.nan if r[key] is None else r[key] for r in rows])
            if np.isfinite(v).any():
                top = max(top, float(np.nanmax(v)) * 2)
        for method, rows in per_method.items():
            v = np.array([top if r[key] is None else max(r[key], 1e-4) for r in rows])
            ax.plot(np.arange(len(v)), v, ".-", ms=3, lw=0.6, label=method)
        for k in np.flatnonzero(np.asarray([] if shaded is None else shaded, bool)):
            ax.axvspan(k - 0.5, k + 0.5, color="0.9", lw=0)
        ax.axhline(limit, color="k", lw=0.6, ls="--")
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[1].set_xlabel("test frame (grey: far group; failures at the top)")
    axs[0].set_title(title, fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def step_curves(
    runs: Mapping[str, Mapping],
    columns: Sequence[tuple[str, str]],
    path: str | os.PathLike,
    title: str = "",
) -> None:
    """Per-step curves of training runs on log scales: one row per run (``{label: run}``, a
    run holding per-step lists under the ``columns``' keys and its ``first_step``), one column
    per ``(key, title)``."""
    fig, axs = pyplot().subplots(
        len(runs), len(columns), figsize=(11, 2.2 * len(runs) + 0.4), dpi=80, squeeze=False
    )
    for i, (label, u) in enumerate(runs.items()):
        for j, (key, head) in enumerate(columns):
            y = np.asarray(u.get(key, []), np.float64)
            x = u["first_step"] + np.arange(len(y))
            ax = axs[i, j]
            ax.plot(x, y, lw=0.8)
            ax.set_yscale("log")
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(head, fontsize=9)
            if j == 0:
                ax.set_ylabel(label, fontsize=9)
            if i == len(runs) - 1:
                ax.set_xlabel("step")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def scatter_panels(
    x: np.ndarray,
    panels: Mapping[str, np.ndarray],
    groups: np.ndarray,
    colors: Mapping[str, str],
    path: str | os.PathLike,
    xlabel: str,
    ylabel: str,
) -> None:
    """One scatter panel per ``{title: y}`` against the shared ``x`` (log y), points coloured by
    ``groups`` (a label per point) with ``colors`` (``{label: colour}``, drawn in that order)."""
    fig, axs = pyplot().subplots(
        1, len(panels), figsize=(2.6 * len(panels), 2.6), dpi=80, squeeze=False
    )
    for ax, (head, y) in zip(axs[0], panels.items(), strict=True):
        for k, col in colors.items():
            sel = groups == k
            ax.scatter(x[sel], y[sel], s=2, alpha=0.4, c=col, label=k, rasterized=True)
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_title(head, fontsize=9)
        ax.grid(alpha=0.3)
    axs[0, 0].set_ylabel(ylabel)
    axs[0, 0].legend(fontsize=7, markerscale=4)
    fig.tight_layout()
    save_figure(fig, path)
