"""The ellipsoidal scene model: one ellipsoid per object, built from boxes in ≥ 3 views.

The paper's procedure (Sec. 4.1): annotate boxes around the objects in a few calibrated images,
take the inscribed ellipses, reconstruct one ellipsoid per object (``build_scene_model``), then
project the ellipsoids into every training image to get the ellipse labels (``annotate``).

File formats (JSON):

- scene model, the reference code's format plus an optional ``"up"``::

    {"category_id_to_label": {"1": "chair"}, "up": [0, 0, 1],
     "objects": [{"category_id": 1, "object_id": 0,
                  "ellipsoid": {"axes": [a, b, c], "R": [[3x3]], "center": [x, y, z]}}]}

  ``R``'s columns are the ellipsoid's axes in the world frame; metres.
- box annotations: ``[{"image", "object_id", "category_id", "bbox": [x0, y0, x1, y1]}]``
  (pixels, xyxy), or ``{"category_id_to_label": {...}, "boxes": [...]}``.
- labels (what ``annotate`` writes): ``{"min_inside": f, "labels": [{"image", "object_id",
  "category_id", "ellipse": {"center", "axes", "angle"}, "bbox", "inside_fraction"}]}``.

CLI (the same steps as ``python -m jaxell scene`` and ``python -m jaxell label``)::

    python -m jaxell.data.scene build --cameras (colmap model dir | bop scene dir) \\
        --boxes boxes.json --out scene.json
    python -m jaxell.data.scene annotate --scene scene.json --cameras DIR --out labels.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxell.data._files import as_array, as_int, as_number, get, key_path, read_json
from jaxell.data.types import BoxAnnotation, CalibratedImage
from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    ellipse_bbox,
    ellipse_from_box,
    project_ellipsoid,
    reconstruct_ellipsoid,
)
from jaxell.geometry import validation as _checks
from jaxell.io import write_json_atomic

__all__ = [
    "SceneModel",
    "BoxAnnotation",
    "EllipseLabel",
    "build_scene_model",
    "reconstruction_fit",
    "ObjectFit",
    "DEFAULT_MIN_FIT_IOU",
    "DEFAULT_MIN_SPREAD_DEG",
    "annotate",
    "estimate_up",
    "load_box_annotations",
    "save_box_annotations",
    "load_labels",
    "save_labels",
    "DEFAULT_MIN_INSIDE",
]

#: ``annotate`` drops an object whose projected ellipse has less than this fraction of its area
#: inside the image: a label that is mostly outside the crop teaches the network little and the
#: paper's detector would not report it.
DEFAULT_MIN_INSIDE = 0.5

# Tolerance on |RᵀR − I| for rotations read from files written with limited precision.
_ROTATION_TOL = 1e-3


def _label(value, path: Path, key) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{path}: category_id_to_label.{key} must be a name (a string), "
                         f"got {value!r}")  # fmt: skip
    return value


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ vt


@dataclasses.dataclass(eq=False)
class SceneModel:
    """The scene as a cloud of ellipsoids, one per object.

    **Fields:**
    - `ellipsoids`: `Ellipsoid` with batch shape `(N,)`, metres, world frame (float64 NumPy).
    - `category_ids (N,)`, `object_ids (N,)`: ints; object ids are unique.
    - `category_id_to_label`: category id → name.
    - `up (3,)`: unit "up" direction of the world (used by P2E), or ``None`` if unknown.
    """

    ellipsoids: Ellipsoid
    category_ids: np.ndarray
    object_ids: np.ndarray
    category_id_to_label: dict[int, str]
    up: np.ndarray | None = None

    def __post_init__(self):
        if not isinstance(self.ellipsoids, Ellipsoid):
            raise ValueError(
                f"SceneModel.ellipsoids must be an Ellipsoid, got {type(self.ellipsoids).__name__}"
            )
        center = _checks.finite("SceneModel.ellipsoids.center", self.ellipsoids.center)
        axes = _checks.positive("SceneModel.ellipsoids.axes", self.ellipsoids.axes)
        rot = _checks.finite("SceneModel.ellipsoids.rotation", self.ellipsoids.rotation)
        center, axes, rot = (np.asarray(x, np.float64) for x in (center, axes, rot))
        if center.ndim != 2 or center.shape[1:] != (3,):
            raise ValueError(f"ellipsoids must have batch shape (N,), got center {center.shape}")
        n = center.shape[0]
        if axes.shape != (n, 3) or rot.shape != (n, 3, 3):
            raise ValueError(
                f"ellipsoid fields disagree: center {center.shape}, axes {axes.shape}, "
                f"rotation {rot.shape}"
            )
        if n:
            _checks.rotation("SceneModel.ellipsoids.rotation", rot)
        self.ellipsoids = Ellipsoid(center, axes, rot)
        self.category_ids = _checks.integers("SceneModel.category_ids", self.category_ids)
        self.object_ids = _checks.integers("SceneModel.object_ids", self.object_ids)
        self.category_ids = self.category_ids.reshape(-1)
        self.object_ids = self.object_ids.reshape(-1)
        if self.category_ids.shape != (n,) or self.object_ids.shape != (n,):
            raise ValueError(
                f"category_ids {self.category_ids.shape} and object_ids "
                f"{self.object_ids.shape} must have shape ({n},)"
            )
        ids, counts = np.unique(self.object_ids, return_counts=True)
        if (counts > 1).any():
            raise ValueError(f"object ids must be unique, repeated: {ids[counts > 1].tolist()}")
        labels = {}
        for k, v in dict(self.category_id_to_label).items():
            ok_key = isinstance(k, int | np.integer) and not isinstance(k, bool)
            if not ok_key or not isinstance(v, str):
                raise ValueError(
                    f"category_id_to_label must map integer ids to names, got {k!r}: {v!r}"
                )
            labels[int(k)] = v
        missing = sorted(set(self.category_ids.tolist()) - set(labels))
        if missing:
            raise ValueError(f"category ids {missing} have no entry in category_id_to_label")
        self.category_id_to_label = labels
        if self.up is not None:
            up = np.asarray(_checks.finite("up", self.up), dtype=np.float64).reshape(-1)
            norm = np.linalg.norm(up) if up.shape == (3,) else 0.0
            if not norm > 0 or not np.isfinite(norm):
                raise ValueError(f"up must be a non-zero finite 3-vector, got {self.up!r}")
            self.up = up / norm

    def __len__(self) -> int:
        return int(self.object_ids.shape[0])

    def index_of(self, object_id: int) -> int:
        """Position of ``object_id`` in the arrays; ``KeyError`` if absent."""
        hit = np.flatnonzero(self.object_ids == object_id)
        if hit.size == 0:
            raise KeyError(f"object id {object_id} not in the scene model")
        return int(hit[0])

    def candidates(self, categories) -> tuple[np.ndarray, np.ndarray]:
        """The candidate objects of detections of ``categories (D,)``: ``index (D, M)`` int32
        positions in the arrays and ``valid (D, M)``.

        Row ``d`` lists the objects of category ``categories[d]`` in scene order (the ``h``-th
        candidate is the ``h``-th instance of the category), padded with index 0 and
        ``valid = False``; ``M`` is the scene's largest instance count of one category, so
        every frame of a scene has the same width. This is the order of ``Detections.ellipses``
        (one ellipse per candidate instance's network) and of the RANSAC's hypotheses.
        """
        categories = np.asarray(categories, np.int64).reshape(-1)
        per_cat = {
            int(c): np.flatnonzero(self.category_ids == c) for c in np.unique(self.category_ids)
        }
        M = max((len(v) for v in per_cat.values()), default=0)
        index = np.zeros((len(categories), M), np.int32)
        valid = np.zeros((len(categories), M), bool)
        for d, c in enumerate(categories):
            objs = per_cat.get(int(c), np.zeros(0, int))
            index[d, : len(objs)] = objs
            valid[d, : len(objs)] = True
        return index, valid

    # ------------------------------------------------------------------ JSON

    def to_json(self) -> dict:
        """The reference JSON (see the module docstring) as a Python object."""
        objects = []
        for i in range(len(self)):
            objects.append(
                {
                    "category_id": int(self.category_ids[i]),
                    "object_id": int(self.object_ids[i]),
                    "ellipsoid": {
                        "axes": self.ellipsoids.axes[i].tolist(),
                        "R": self.ellipsoids.rotation[i].tolist(),
                        "center": self.ellipsoids.center[i].tolist(),
                    },
                }
            )
        out = {"category_id_to_label": {str(k): v for k, v in self.category_id_to_label.items()}}
        if self.up is not None:
            out["up"] = self.up.tolist()
        out["objects"] = objects
        return out

    @classmethod
    def from_json(cls, obj, path: str | os.PathLike = "<scene model>") -> SceneModel:
        """Parse the reference JSON; ``ValueError`` naming ``path`` and the offending key.

        A rotation with det −1 describes the same ellipsoid with its third axis flipped; it is
        accepted and made proper. Rotations are re-orthonormalised (tolerance 1e-3).
        """
        path = Path(path)
        labels_raw = get(obj, "category_id_to_label", path, "", dict)
        labels = {
            as_int(k, path, key_path("category_id_to_label", str(k)), key=True): _label(v, path, k)
            for k, v in labels_raw.items()
        }
        objects = get(obj, "objects", path, "", list)
        centers, axes, rots, cats, oids = [], [], [], [], []
        for i, o in enumerate(objects):
            where = key_path("objects", i)
            cats.append(as_int(get(o, "category_id", path, where), path, f"{where}.category_id"))
            oids.append(as_int(get(o, "object_id", path, where), path, f"{where}.object_id"))
            e = get(o, "ellipsoid", path, where, dict)
            ew = f"{where}.ellipsoid"
            c = as_array(get(e, "center", path, ew), (3,), path, f"{ew}.center")
            a = as_array(get(e, "axes", path, ew), (3,), path, f"{ew}.axes")
            R = as_array(get(e, "R", path, ew), (3, 3), path, f"{ew}.R")
            if not np.all(a > 0):
                raise ValueError(f"{path}: {ew}.axes must be positive, got {a.tolist()}")
            err = np.abs(R.T @ R - np.eye(3)).max()
            if err > _ROTATION_TOL:
                raise ValueError(f"{path}: {ew}.R is not a rotation (|RᵀR - I| = {err:.2e})")
            if np.linalg.det(R) < 0:
                R = R * np.array([1.0, 1.0, -1.0])
            centers.append(c)
            axes.append(a)
            rots.append(_nearest_rotation(R))
            if cats[-1] not in labels:
                raise ValueError(
                    f"{path}: {where}.category_id {cats[-1]} is not in category_id_to_label"
                )
        up = None
        if isinstance(obj, dict) and obj.get("up") is not None:
            up = as_array(obj["up"], (3,), path, "up")
            if not np.linalg.norm(up) > 0:
                raise ValueError(f"{path}: up must be a non-zero vector")
        oid_arr = np.asarray(oids, dtype=np.int64)
        ids, counts = np.unique(oid_arr, return_counts=True)
        if (counts > 1).any():
            raise ValueError(f"{path}: repeated object_id {ids[counts > 1].tolist()}")
        try:
            return cls(
                Ellipsoid(
                    np.asarray(centers, np.float64).reshape(-1, 3),
                    np.asarray(axes, np.float64).reshape(-1, 3),
                    np.asarray(rots, np.float64).reshape(-1, 3, 3),
                ),
                np.asarray(cats, np.int64),
                oid_arr,
                labels,
                up,
            )
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> SceneModel:
        """Read a scene model JSON (reference format + optional ``"up"``)."""
        return cls.from_json(read_json(path, "scene model"), path)

    def save(self, path: str | os.PathLike) -> None:
        """Write the reference JSON atomically."""
        write_json_atomic(path, self.to_json())


# ---------------------------------------------------------------------- box annotations


def load_box_annotations(path: str | os.PathLike):
    """Read a box annotation JSON (see the module docstring).

    **Returns:** ``(boxes: list[BoxAnnotation], category_id_to_label: dict | None)``.
    """
    path = Path(path)
    obj = read_json(path, "box annotations")
    labels = None
    if isinstance(obj, dict):
        raw = obj.get("category_id_to_label")
        if raw is not None:
            if not isinstance(raw, dict):
                raise ValueError(f"{path}: category_id_to_label must be an object")
            labels = {
                as_int(k, path, f"category_id_to_label.{k}", key=True): _label(v, path, k)
                for k, v in raw.items()
            }
        items = get(obj, "boxes", path, "", list)
        prefix = "boxes"
    elif isinstance(obj, list):
        items, prefix = obj, ""
    else:
        raise ValueError(f"{path}: box annotations must be a list or an object with 'boxes'")
    boxes = []
    seen: dict[tuple[str, int], str] = {}
    for i, b in enumerate(items):
        where = key_path(prefix, i) if prefix else f"[{i}]"
        image = get(b, "image", path, where, str)
        oid = as_int(get(b, "object_id", path, where), path, f"{where}.object_id")
        cid = as_int(get(b, "category_id", path, where), path, f"{where}.category_id")
        box = as_array(get(b, "bbox", path, where), (4,), path, f"{where}.bbox")
        if not (box[2] > box[0] and box[3] > box[1]):
            raise ValueError(f"{path}: {where}.bbox must be xyxy with x1 > x0, y1 > y0: {box}")
        if (image, oid) in seen:
            raise ValueError(
                f"{path}: {where} is a second box of object {oid} in image {image!r} "
                f"(first at {seen[image, oid]})"
            )
        seen[image, oid] = where
        boxes.append(BoxAnnotation(image, oid, cid, tuple(float(v) for v in box)))
    return boxes, labels


def save_box_annotations(path, boxes: Iterable[BoxAnnotation], category_id_to_label=None):
    items = [dataclasses.asdict(b) | {"bbox": list(b.bbox)} for b in boxes]
    if category_id_to_label is None:
        write_json_atomic(path, items)
    else:
        labels = {str(k): v for k, v in category_id_to_label.items()}
        write_json_atomic(path, {"category_id_to_label": labels, "boxes": items})


# ---------------------------------------------------------------------- building


def _as_box(b) -> BoxAnnotation:
    if isinstance(b, BoxAnnotation):
        return b
    if not isinstance(b, Mapping):
        raise ValueError(f"a box annotation must be a BoxAnnotation or a dict, got {b!r}")
    try:
        return BoxAnnotation(b["image"], b["object_id"], b["category_id"], b["bbox"])
    except KeyError as e:
        raise ValueError(f"box annotation {b!r} has no key {e}") from None


def _by_name(calibrated_images) -> dict[str, CalibratedImage]:
    if isinstance(calibrated_images, Mapping):
        return dict(calibrated_images)
    out = {}
    for im in calibrated_images:
        if im.name in out:
            raise ValueError(f"two calibrated images are named {im.name!r}")
        out[im.name] = im
    return out


def estimate_up(calibrated_images: Iterable[CalibratedImage]) -> np.ndarray:
    """World "up" (3,) as the mean of the cameras' up axes (−y of the camera, in the world).

    Good when the images were taken roughly upright (hand-held or robot capture); the error
    is the mean roll/pitch bias of the cameras, which averages out over varied views.
    """
    ups = [-np.asarray(im.R)[1] for im in calibrated_images]
    if not ups:
        raise ValueError("estimate_up needs at least one calibrated image")
    m = np.mean(ups, axis=0)
    return m / np.linalg.norm(m)


#: `build_scene_model` refuses an ellipsoid whose projections overlap its own boxes by less than
#: this mean box IoU: the boxes do not describe one object seen from several views (the same box
#: in five views gave IoU 0.00–0.03; 0.5 px box noise gives 0.93 or more).
DEFAULT_MIN_FIT_IOU = 0.5
#: ... or whose views' rays through their boxes are less spread than this (degrees):
#: cameras on one ray determine no depth (three such cameras gave a 1.37 m axis to a 0.30 m
#: object, with projections that fit every box).
DEFAULT_MIN_SPREAD_DEG = 5.0


@dataclasses.dataclass(frozen=True)
class ObjectFit:
    """How well one reconstructed ellipsoid explains the boxes it was made from.

    **Fields:** `object_id`; `images` (the views, as annotated); `box_iou (V,)`: IoU of each
    annotated box with the tight box of the ellipsoid's projection into that view (0 where it
    does not project to an ellipse); `spread_deg`: the largest angle between two views' rays
    through their boxes' centres (in the world frame): near 0 when the views lie on one line of
    sight, which leaves the depth undetermined.
    """

    object_id: int
    images: tuple[str, ...]
    box_iou: np.ndarray
    spread_deg: float

    @property
    def mean_iou(self) -> float:
        return float(np.mean(self.box_iou))

    def supported(self, min_iou: float, min_spread_deg: float) -> bool:
        return self.mean_iou >= min_iou and self.spread_deg >= min_spread_deg


def _box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = np.prod(np.clip(np.minimum(a[..., 2:], b[..., 2:]) - np.maximum(a[..., :2], b[..., :2]),
                            0, None), axis=-1)  # fmt: skip
    area = lambda x: np.prod(x[..., 2:] - x[..., :2], axis=-1)
    return inter / (area(a) + area(b) - inter)


def reconstruction_fit(
    scene_model: SceneModel,
    calibrated_images: Sequence[CalibratedImage] | Mapping[str, CalibratedImage],
    box_annotations: Iterable[BoxAnnotation | dict],
) -> dict[int, ObjectFit]:
    """The fit of every ellipsoid of ``scene_model`` to its boxes (`ObjectFit`, by object id).

    Objects without boxes are left out. Computed in float64.
    """
    images = _by_name(calibrated_images)
    per_object: dict[int, list[BoxAnnotation]] = {}
    for b in map(_as_box, box_annotations):
        per_object.setdefault(b.object_id, []).append(b)
    out = {}
    for oid, views in per_object.items():
        i = scene_model.index_of(oid)
        P = np.stack([images[b.image].P for b in views])
        n = len(views)
        with jax.enable_x64(True):
            q = jax.tree.map(
                lambda x, i=i, n=n: jnp.broadcast_to(
                    jnp.asarray(np.asarray(x)[i]), (n,) + x.shape[1:]
                ),
                scene_model.ellipsoids,
            )
            e, ok = _project_traced(q, jnp.asarray(P))
            box = np.asarray(_bbox_traced(e))
        ok = np.asarray(ok)
        ann = np.array([b.bbox for b in views])
        iou = np.where(ok, _box_iou(np.where(ok[:, None], box, ann), ann), 0.0)
        # Each view's ray through its box's centre, in the world: independent of the fit.
        mid = np.stack([[0.5 * (b.bbox[0] + b.bbox[2]), 0.5 * (b.bbox[1] + b.bbox[3]), 1.0]
                        for b in views])  # fmt: skip
        rays = np.stack(
            [
                images[b.image].R.T @ np.linalg.solve(images[b.image].K, m)
                for b, m in zip(views, mid, strict=True)
            ]
        )
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        cos = np.clip(rays @ rays.T, -1.0, 1.0)
        spread = float(np.degrees(np.arccos(cos.min())))
        out[oid] = ObjectFit(oid, tuple(b.image for b in views), iou, spread)
    return out


def build_scene_model(
    calibrated_images: Sequence[CalibratedImage] | Mapping[str, CalibratedImage],
    box_annotations: Iterable[BoxAnnotation | dict],
    category_id_to_label: Mapping[int, str] | None = None,
    up: np.ndarray | None = None,
    min_iou: float | None = DEFAULT_MIN_FIT_IOU,
    min_spread_deg: float | None = DEFAULT_MIN_SPREAD_DEG,
) -> SceneModel:
    """One ellipsoid per annotated object, from the ellipses inscribed in its boxes.

    **Arguments:**
    - `calibrated_images`: the cameras; boxes refer to them by ``name``.
    - `box_annotations`: `BoxAnnotation`s (or dicts with the same keys), xyxy pixels.
    - `category_id_to_label`: names for the categories (default: the id as a string).
    - `up`: the world's up direction, stored in the model.
    - `min_iou`, `min_spread_deg`: an ellipsoid is refused unless its projections overlap its
      boxes by at least `min_iou` (mean box IoU, `reconstruction_fit`) and its views are
      spread by at least `min_spread_deg` (`DEFAULT_MIN_FIT_IOU`, `DEFAULT_MIN_SPREAD_DEG`;
      ``None`` skips the test).

    Every object needs boxes in ≥ 3 images (a ``ValueError`` names each object with fewer,
    each whose views do not determine an ellipsoid, and each that its boxes do not support,
    with its fit). Objects are sorted by ``object_id``. Computed in float64 whatever the JAX
    configuration.
    """
    for name, v, hi in (("min_iou", min_iou, 1.0), ("min_spread_deg", min_spread_deg, 180.0)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or
                              not 0 <= v <= hi):  # fmt: skip
            raise ValueError(f"{name} must be in [0, {hi:g}] or None, got {v!r}")
    box_annotations = [_as_box(b) for b in box_annotations]
    images = _by_name(calibrated_images)
    per_object: dict[int, list[BoxAnnotation]] = {}
    category: dict[int, int] = {}
    for b in map(_as_box, box_annotations):
        if b.image not in images:
            raise ValueError(
                f"box annotation for object {b.object_id} refers to image {b.image!r}, "
                "which is not among the calibrated images"
            )
        if category.setdefault(b.object_id, b.category_id) != b.category_id:
            raise ValueError(
                f"object {b.object_id} is annotated with two categories: "
                f"{category[b.object_id]} and {b.category_id}"
            )
        views = per_object.setdefault(b.object_id, [])
        if any(v.image == b.image for v in views):
            raise ValueError(f"object {b.object_id} has two boxes in image {b.image!r}")
        views.append(b)
    if not per_object:
        raise ValueError("build_scene_model: no box annotations")
    few = {o: len(v) for o, v in per_object.items() if len(v) < 3}
    if few:
        listing = ", ".join(f"object {o} ({n} view{'s' * (n != 1)})" for o, n in few.items())
        raise ValueError(f"build_scene_model needs boxes in >= 3 views per object: {listing}")

    oids = sorted(per_object)
    # Pad to bucketed shapes (objects to a power of two ≥ 4, views to a multiple of 4) so that
    # scenes of similar size share one compiled reconstruction.
    V = -(-max(len(per_object[o]) for o in oids) // 4) * 4
    N = max(4, 1 << (len(oids) - 1).bit_length())
    boxes = np.tile(np.array([0.0, 0.0, 1.0, 1.0]), (N, V, 1))
    P = np.tile(np.eye(3, 4), (N, V, 1, 1))
    mask = np.zeros((N, V), dtype=bool)
    for i, o in enumerate(oids):
        views = per_object[o]
        for j in range(V):
            # Padding slots repeat the first view (masked out) so every ellipse is valid.
            b = views[j] if j < len(views) else views[0]
            boxes[i, j] = b.bbox
            P[i, j] = images[b.image].P
            mask[i, j] = j < len(views)
    for i in range(len(oids), N):
        boxes[i], P[i], mask[i, :3] = boxes[0], P[0], mask[0, :3]
    with jax.enable_x64(True):
        ellipses = ellipse_from_box(jnp.asarray(boxes))
        q, valid = _reconstruct_traced(ellipses, jnp.asarray(P), jnp.asarray(mask))
        q = jax.tree.map(lambda x: np.asarray(x)[: len(oids)], q)
        valid = np.asarray(valid)[: len(oids)]
    if not valid.all():
        bad = [oids[i] for i in np.flatnonzero(~valid)]
        raise ValueError(
            f"build_scene_model: the views of object(s) {bad} do not determine an ellipsoid "
            "(too few distinct viewpoints, or boxes inconsistent with the cameras)"
        )
    cats = np.asarray([category[o] for o in oids])
    labels = dict(category_id_to_label or {})
    for c in cats:
        labels.setdefault(int(c), str(int(c)))
    model = SceneModel(q, cats, np.asarray(oids), labels, up)
    fit = reconstruction_fit(model, images, box_annotations)
    iou_min = 0.0 if min_iou is None else min_iou
    spread_min = 0.0 if min_spread_deg is None else min_spread_deg
    bad = [f for f in fit.values() if not f.supported(iou_min, spread_min)]
    if bad:
        listing = "; ".join(
            f"object {f.object_id}: mean box IoU {f.mean_iou:.2f} (views: "
            + ", ".join(f"{v:.2f}" for v in f.box_iou)
            + f"), views spread {f.spread_deg:.1f}°"
            for f in sorted(bad, key=lambda f: f.object_id)
        )
        raise ValueError(
            f"build_scene_model: the boxes do not support the ellipsoid of {len(bad)} object(s) "
            f"(needed: mean box IoU >= {iou_min:g}, views spread >= {spread_min:g}°): {listing}"
        )
    return model


# jit-traced call: reconstruct_ellipsoid reports failures in ``valid`` instead of raising on the
# first object, so that the error above can name all of them.
_reconstruct_traced = jax.jit(reconstruct_ellipsoid)


# ---------------------------------------------------------------------- annotation


@dataclasses.dataclass(frozen=True, eq=False)
class EllipseLabel:
    """The projection of one scene-model ellipsoid into one image.

    **Fields:** `image` (name), `object_id`, `category_id`, `ellipse` (an unbatched `Ellipse`,
    pixels, float64 NumPy), `bbox (4,)` the ellipse's tight xyxy box (not clipped to the image),
    `inside_fraction` the fraction of the ellipse's area inside the image.
    """

    image: str
    object_id: int
    category_id: int
    ellipse: Ellipse
    bbox: np.ndarray
    inside_fraction: float


def _unit_disc_samples(n: int = 1024) -> np.ndarray:
    """``n`` points (n, 2) spread uniformly over the unit disc (sunflower pattern)."""
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


def inside_fraction(ellipse: Ellipse, width: int, height: int, n: int = 1024) -> np.ndarray:
    """Fraction of each ellipse's area inside the image ``[-0.5, W-0.5] × [-0.5, H-0.5]``.

    Estimated on ``n`` points spread over the ellipse (error ≲ 1/√n on the boundary strip).
    """
    u = _unit_disc_samples(n)
    c = np.asarray(ellipse.center, np.float64)
    a = np.asarray(ellipse.axes, np.float64)
    th = np.asarray(ellipse.angle, np.float64)
    cos, sin = np.cos(th)[..., None], np.sin(th)[..., None]
    x = a[..., None, 0] * u[:, 0]
    y = a[..., None, 1] * u[:, 1]
    px = c[..., None, 0] + cos * x - sin * y
    py = c[..., None, 1] + sin * x + cos * y
    inside = (px >= -0.5) & (px <= width - 0.5) & (py >= -0.5) & (py <= height - 0.5)
    return inside.mean(axis=-1)


def annotate(
    scene_model: SceneModel,
    calibrated_images: Iterable[CalibratedImage],
    min_inside: float = DEFAULT_MIN_INSIDE,
) -> list[EllipseLabel]:
    """The training labels: every ellipsoid projected into every image, ``C* = P Q* Pᵀ``.

    An object is dropped from an image when its ellipsoid is not entirely in front of the
    camera (``project_ellipsoid``'s ``valid``) or when less than ``min_inside`` of the
    ellipse's area lies inside the image (default `DEFAULT_MIN_INSIDE` = 0.5).

    **Returns:** labels ordered by image (as given), then by the scene model's object order.
    """
    images = list(calibrated_images)
    if not images or len(scene_model) == 0:
        return []
    if not 0.0 <= min_inside <= 1.0:
        raise ValueError(f"min_inside must be in [0, 1], got {min_inside}")
    P = np.stack([im.P for im in images])[:, None]  # (M, 1, 3, 4)
    with jax.enable_x64(True):
        q = jax.tree.map(lambda x: jnp.asarray(x)[None], scene_model.ellipsoids)
        ell, valid = _project_traced(q, jnp.asarray(P))
        box = np.asarray(_bbox_traced(ell))
        ell = jax.tree.map(np.asarray, ell)
        valid = np.asarray(valid)
    labels = []
    for m, im in enumerate(images):
        frac = inside_fraction(ell[m], im.width, im.height)
        for n in range(len(scene_model)):
            if not valid[m, n] or frac[n] < min_inside:
                continue
            labels.append(
                EllipseLabel(
                    im.name,
                    int(scene_model.object_ids[n]),
                    int(scene_model.category_ids[n]),
                    ell[m, n],
                    box[m, n],
                    float(frac[n]),
                )
            )
    return labels


_project_traced = jax.jit(project_ellipsoid)
_bbox_traced = jax.jit(ellipse_bbox)


def save_labels(path, labels: Iterable[EllipseLabel], min_inside: float | None = None) -> None:
    """Write labels as JSON (see the module docstring), atomically."""
    items = [
        {
            "image": lab.image,
            "object_id": lab.object_id,
            "category_id": lab.category_id,
            "ellipse": {
                "center": np.asarray(lab.ellipse.center).tolist(),
                "axes": np.asarray(lab.ellipse.axes).tolist(),
                "angle": float(lab.ellipse.angle),
            },
            "bbox": np.asarray(lab.bbox).tolist(),
            "inside_fraction": lab.inside_fraction,
        }
        for lab in labels
    ]
    write_json_atomic(path, {"min_inside": min_inside, "labels": items})


def load_labels(path) -> list[EllipseLabel]:
    """Read labels written by `save_labels`."""
    path = Path(path)
    obj = read_json(path, "labels")
    out = []
    seen: dict[tuple[str, int], int] = {}
    for i, lab in enumerate(get(obj, "labels", path, "", list)):
        w = key_path("labels", i)
        e = get(lab, "ellipse", path, w, dict)
        ew = f"{w}.ellipse"
        axes = as_array(get(e, "axes", path, ew), (2,), path, f"{ew}.axes")
        if not np.all(axes > 0):
            raise ValueError(f"{path}: {ew}.axes must be positive, got {axes.tolist()}")
        ellipse = Ellipse(
            as_array(get(e, "center", path, ew), (2,), path, f"{ew}.center"),
            axes,
            as_array(get(e, "angle", path, ew), (), path, f"{ew}.angle"),
        )
        out.append(
            EllipseLabel(
                get(lab, "image", path, w, str),
                as_int(get(lab, "object_id", path, w), path, f"{w}.object_id"),
                as_int(get(lab, "category_id", path, w), path, f"{w}.category_id"),
                ellipse,
                as_array(get(lab, "bbox", path, w), (4,), path, f"{w}.bbox"),
                as_number(get(lab, "inside_fraction", path, w), path, f"{w}.inside_fraction", 0, 1),
            )
        )
        key = (out[-1].image, out[-1].object_id)
        if key in seen:
            raise ValueError(
                f"{path}: {w} repeats the label of object {key[1]} in image {key[0]!r} "
                f"(first at labels[{seen[key]}])"
            )
        seen[key] = i
    return out


# ---------------------------------------------------------------------- CLI


def load_calibrated_images(
    path: str | os.PathLike,
    world_obj: int | None = None,
    image_dir: str | os.PathLike | None = None,
):
    """Calibrated images from a COLMAP model folder or a BOP scene folder (auto-detected).

    ``image_dir``: where a COLMAP model's images are (their ``path``); BOP scenes know theirs.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: cameras folder not found")
    colmap_files = ("cameras.bin", "cameras.txt")
    if any((path / f).is_file() for f in colmap_files):
        from jaxell.data.colmap import load_cameras

        return load_cameras(path, image_dir=image_dir)
    if (path / "scene_camera.json").is_file():
        from jaxell.data.bop import calibrated_images

        return calibrated_images(path, world_obj=world_obj)
    raise ValueError(
        f"{path}: neither a COLMAP model (cameras.bin/.txt) nor a BOP scene (scene_camera.json)"
    )


def parse_up(text: str, images) -> np.ndarray | None:
    """The world's up direction as typed on a command line: ``"auto"`` (``estimate_up`` of
    ``images``), ``"none"`` or ``"x,y,z"``; ``ValueError`` naming ``--up`` otherwise."""
    if text == "none":
        return None
    if text == "auto":
        return estimate_up(images)
    try:
        v = np.asarray([float(s) for s in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,):
        raise ValueError(f"--up must be 'auto', 'none' or x,y,z; got {text!r}")
    return v


def _fraction(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return v


def _angle(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 180.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 180] degrees, got {text}")
    return v


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m jaxell.data.scene", description=__doc__.split("\n")[0]
    )
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="reconstruct the scene model from boxes in >= 3 views")
    b.add_argument("--cameras", required=True, help="COLMAP model folder or BOP scene folder")
    b.add_argument("--boxes", required=True, help="box annotations JSON")
    b.add_argument("--out", required=True, help="scene model JSON to write")
    b.add_argument("--up", default="auto", help="'auto' (from the cameras), 'none' or x,y,z")
    b.add_argument("--world-obj", type=int, help="BOP: the obj_id whose frame is the world")
    b.add_argument("--min-iou", type=_fraction, default=DEFAULT_MIN_FIT_IOU,
                   help="refuse an ellipsoid whose projections overlap its boxes less (mean box "
                   f"IoU, default {DEFAULT_MIN_FIT_IOU})")  # fmt: skip
    b.add_argument("--min-spread", type=_angle, default=DEFAULT_MIN_SPREAD_DEG,
                   help="refuse an ellipsoid whose views are less spread (degrees, default "
                   f"{DEFAULT_MIN_SPREAD_DEG:g})")  # fmt: skip
    a = sub.add_parser("annotate", help="project the scene model into every image")
    a.add_argument("--scene", required=True, help="scene model JSON")
    a.add_argument("--cameras", required=True, help="COLMAP model folder or BOP scene folder")
    a.add_argument("--out", required=True, help="labels JSON to write")
    a.add_argument("--min-inside", type=_fraction, default=DEFAULT_MIN_INSIDE)
    a.add_argument("--world-obj", type=int, help="BOP: the obj_id whose frame is the world")
    args = p.parse_args(argv)

    try:
        images = load_calibrated_images(args.cameras, args.world_obj)
        if args.command == "build":
            boxes, labels = load_box_annotations(args.boxes)
            up = parse_up(args.up, images)
            model = build_scene_model(images, boxes, labels, up, args.min_iou, args.min_spread)
            for f in reconstruction_fit(model, images, boxes).values():
                print(
                    f"object {f.object_id}: {len(f.images)} views, box IoU mean "
                    f"{f.mean_iou:.3f} (worst {f.box_iou.min():.3f}), views spread "
                    f"{f.spread_deg:.1f}°"
                )
            model.save(args.out)
            print(f"wrote {args.out}: {len(model)} objects from {len(boxes)} boxes")
        else:
            model = SceneModel.load(args.scene)
            labels = annotate(model, images, args.min_inside)
            save_labels(args.out, labels, args.min_inside)
            print(f"wrote {args.out}: {len(labels)} labels in {len(images)} images")
    except (FileNotFoundError, ValueError) as e:
        p.exit(2, f"{p.prog} {args.command}: error: {e}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
