"""The reference code's dataset files: calibrated images with their object boxes, one JSON list.

The paper's public code (Zins et al.; GitHub mirror ``wangg12/3D-Aware-Ellipses-for-Visual-
Localization``: ``prepare_7-Scenes.py`` writes the cameras, ``annotate_objects.py`` adds the
annotations) keeps a dataset as::

    [{"file_name": "/abs/path/frame-000000.color.png", "width": 640, "height": 480,
      "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "R": [[3x3]], "t": [3],
      "annotations": [{"bbox": [x0, y0, x1, y1], "bbox_mode": 0, "object_id": 3,
                       "category_id": 1, "ellipse": [[3x3]]}]}]

``R, t`` world→camera (``x_cam = R X + t``), metres; ``bbox_mode`` is Detectron2's ``BoxMode``
(0: ``XYXY_ABS``, 1: ``XYWH_ABS``; absent means 0); ``annotations`` is absent from a file
that holds only cameras. The released ``annotate_objects.py`` writes ``ellipse`` as the dual
conic (3×3, any scale) of the projected ellipsoid; later versions of the authors' unreleased
``ellcv`` library write another layout, which is not documented: those are skipped, and the
labels are recomputed by projecting the scene model (`jaxell.data.scene.annotate`). Pixel
coordinates are taken as they are (the file's boxes and ``K`` agree with each other).

`load_reference_dataset` reads such a file as `CalibratedImage`s, `BoxAnnotation`s (for
`build_scene_model`) and the `EllipseLabel`s it holds; `save_reference_dataset` writes one from
jaxell's calibrated images and labels (``annotate``'s output), so that the reference code and
jaxell can read each other's datasets.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxell.data._files import (
    ROTATION_EXACT_TOL,
    AnnotationNoiseWarning,
    as_array,
    as_int,
    as_rotation,
    get,
    key_path,
    read_json,
)
from jaxell.data.scene import EllipseLabel, inside_fraction
from jaxell.data.types import BoxAnnotation, CalibratedImage
from jaxell.geometry import Ellipse, dual_to_ellipse, ellipse_bbox, ellipse_to_dual
from jaxell.io import write_json_atomic

__all__ = ["load_reference_dataset", "save_reference_dataset"]

_BOX_MODES = {0: "XYXY_ABS", 1: "XYWH_ABS"}


def _image_path(file_name: str, base: Path, image_root: Path | None) -> Path:
    """``file_name`` as a path: relative to the JSON file's folder; with ``image_root``, the
    longest tail of ``file_name`` that exists under it (the file was written on another
    machine: ``/home/someone/7-Scenes/chess/seq-01/f.png`` is found as
    ``IMAGE_ROOT/chess/seq-01/f.png``)."""
    p = Path(file_name)
    if image_root is None:
        return p if p.is_absolute() else base / p
    parts = p.parts[1:] if p.is_absolute() else p.parts
    for k in range(len(parts)):
        cand = image_root.joinpath(*parts[k:])
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"{image_root}: no file for {file_name!r} (nor any tail of its path)")


def load_reference_dataset(
    path: str | os.PathLike, image_root: str | os.PathLike | None = None
) -> tuple[list[CalibratedImage], list[BoxAnnotation], list[EllipseLabel]]:
    """Read a reference dataset JSON (module docstring).

    **Arguments:** `path`; `image_root`: where the images are, if the file's ``file_name``s
    are paths of another machine (each is then found as the longest tail of its path under
    `image_root`, and must exist); without it, relative names are relative to the file's
    folder and no image is looked for.

    **Returns:** ``(images, boxes, labels)``: a `CalibratedImage` per entry, named by its
    ``file_name`` as written; a `BoxAnnotation` (xyxy) per annotation; an `EllipseLabel` per
    annotation whose ``ellipse`` is a 3×3 dual conic (others are left to ``annotate``).
    ``ValueError`` naming the file and the entry on bad input.
    """
    path = Path(path)
    root = None if image_root is None else Path(image_root)
    data = read_json(path, "reference dataset")
    if not isinstance(data, list):
        raise ValueError(f"{path}: a reference dataset is a list of images, got "
                         f"{type(data).__name__}")  # fmt: skip
    images: list[CalibratedImage] = []
    boxes: list[BoxAnnotation] = []
    duals, dual_of = [], []
    seen: dict[str, int] = {}
    errors = []
    for i, item in enumerate(data):
        w = f"[{i}]"
        name = get(item, "file_name", path, w, str)
        if name in seen:
            raise ValueError(
                f"{path}: {w}.file_name {name!r} is repeated (first at [{seen[name]}])"
            )
        seen[name] = i
        K = as_array(get(item, "K", path, w), (3, 3), path, f"{w}.K")
        R, err = as_rotation(get(item, "R", path, w), path, f"{w}.R")
        errors.append(err)
        t = as_array(get(item, "t", path, w), (3,), path, f"{w}.t")
        width = as_int(get(item, "width", path, w, int), path, f"{w}.width")
        height = as_int(get(item, "height", path, w, int), path, f"{w}.height")
        try:
            im = CalibratedImage(name, K, R, t, width, height, _image_path(name, path.parent, root))
        except ValueError as e:
            raise ValueError(f"{path}: {w}: {e}") from None
        images.append(im)
        annotations = item.get("annotations", [])
        if not isinstance(annotations, list):
            raise ValueError(f"{path}: {w}.annotations must be a list")
        for j, a in enumerate(annotations):
            aw = key_path(w, "annotations", j)
            mode = (
                as_int(a.get("bbox_mode", 0), path, f"{aw}.bbox_mode") if isinstance(a, dict) else 0
            )
            if mode not in _BOX_MODES:
                raise ValueError(
                    f"{path}: {aw}.bbox_mode {mode} is not supported (known: {_BOX_MODES})"
                )
            b = as_array(get(a, "bbox", path, aw), (4,), path, f"{aw}.bbox")
            if mode == 1:
                b = np.array([b[0], b[1], b[0] + b[2], b[1] + b[3]])
            if not (b[2] > b[0] and b[3] > b[1]):
                raise ValueError(f"{path}: {aw}.bbox must have x1 > x0, y1 > y0: {b.tolist()}")
            oid = as_int(get(a, "object_id", path, aw), path, f"{aw}.object_id")
            cid = as_int(get(a, "category_id", path, aw), path, f"{aw}.category_id")
            boxes.append(BoxAnnotation(name, oid, cid, tuple(float(v) for v in b)))
            e = a.get("ellipse")
            if isinstance(e, list) and len(e) == 3 and all(isinstance(r, list) for r in e):
                duals.append(as_array(e, (3, 3), path, f"{aw}.ellipse"))
                dual_of.append((im, oid, cid, f"{aw}.ellipse"))
    n_fixed = int((np.asarray(errors) > ROTATION_EXACT_TOL).sum())
    if n_fixed:
        warnings.warn(
            f"{path}: {n_fixed} of {len(errors)} rotations R are not orthonormal (|RᵀR - I| up "
            f"to {max(errors):.1e}); each was replaced by the nearest rotation",
            AnnotationNoiseWarning,
            stacklevel=2,
        )
    return images, boxes, _labels(path, duals, dual_of)


def _labels(path, duals, dual_of) -> list[EllipseLabel]:
    if not duals:
        return []
    with jax.enable_x64(True):
        ell, ok = dual_to_ellipse(jnp.asarray(np.stack(duals)))
        box = np.asarray(ellipse_bbox(ell))
        ell = jax.tree.map(np.asarray, ell)
    ok = np.asarray(ok)
    if not ok.all():
        where = dual_of[int(np.argmin(ok))][3]
        raise ValueError(f"{path}: {where} is not the dual conic of an ellipse")
    out = []
    for k, (im, oid, cid, _) in enumerate(dual_of):
        e = jax.tree.map(lambda x, k=k: x[k], ell)
        frac = float(inside_fraction(e, im.width, im.height))
        out.append(EllipseLabel(im.name, oid, cid, e, box[k], frac))
    return out


def save_reference_dataset(
    path: str | os.PathLike,
    images: Sequence[CalibratedImage],
    labels: Iterable[EllipseLabel] = (),
) -> None:
    """Write a reference dataset JSON (module docstring) from jaxell's images and labels.

    ``file_name`` is the image's path where known (else its name); each label becomes an
    annotation with ``bbox`` the ellipse's tight box (xyxy, ``bbox_mode`` 0, not rounded) and
    ``ellipse`` its dual conic normalised to ``C*[2, 2] = −1``. Every label must name one of
    `images`. Written atomically.
    """
    images = list(images)
    by_name = {}
    for im in images:
        if im.name in by_name:
            raise ValueError(f"save_reference_dataset: two images are named {im.name!r}")
        by_name[im.name] = im
    labels = list(labels)
    per_image: dict[str, list] = {im.name: [] for im in images}
    for lab in labels:
        if lab.image not in per_image:
            raise ValueError(
                f"save_reference_dataset: label of object {lab.object_id} names image "
                f"{lab.image!r}, which is not among the images"
            )
    if labels:
        with jax.enable_x64(True):
            ell = Ellipse(
                jnp.asarray(np.stack([np.asarray(lab.ellipse.center) for lab in labels])),
                jnp.asarray(np.stack([np.asarray(lab.ellipse.axes) for lab in labels])),
                jnp.asarray(np.stack([np.asarray(lab.ellipse.angle) for lab in labels])),
            )
            duals = np.asarray(ellipse_to_dual(ell))
        for lab, dual in zip(labels, duals, strict=True):
            per_image[lab.image].append(
                {
                    "bbox": [float(v) for v in np.asarray(lab.bbox)],
                    "bbox_mode": 0,
                    "object_id": int(lab.object_id),
                    "category_id": int(lab.category_id),
                    "ellipse": dual.tolist(),
                }
            )
    out = [
        {
            "file_name": str(im.path) if im.path is not None else im.name,
            "width": im.width,
            "height": im.height,
            "K": im.K.tolist(),
            "R": im.R.tolist(),
            "t": im.t.tolist(),
            "annotations": per_image[im.name],
        }
        for im in images
    ]
    write_json_atomic(path, out)
