"""Objects seen in calibrated images: the record the per-object procedure passes around.

An `ObjectView` is one object instance in one image: the image's camera (a
`CalibratedImage`), the instance's id and category, its box (xyxy pixels: what a detector
reports, the crop of the regressor) and, where the dataset has them, its visible fraction
and mask file. The readers' frames become views here:

- `object_views`: every view of one object of a BOP dataset with the object's model frame as
  the world (LINEMOD: ``cam_R_m2c``/``cam_t_m2c`` are then the world→camera poses);
- `frame_views`: every visible instance of one BOP frame, in the frame's world
  (``cam_R_w2c``; instance id = the index in ``scene_gt``, as ``BopDataset.box_annotations``);
- `label_views`: the boxes of ellipse labels (``jaxell.data.scene.annotate``), for data with
  no ground-truth boxes (a user's scene, 7-Scenes): the label's box clipped to the image.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from jaxell.data.types import CalibratedImage

__all__ = ["ObjectView", "object_views", "frame_views", "label_views"]


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectView:
    """One object instance in one image.

    **Fields:**
    - `camera`: the image (`CalibratedImage`: name, ``K``, world→camera ``R``, ``t``, size,
      file).
    - `object_id`: the instance; `category_id`: its category (BOP's ``obj_id``).
    - `box (4,)`: xyxy pixels, float64.
    - `visib_fract`: the visible fraction of the object (1.0 where unknown).
    - `mask_path`: the instance's visible mask (None where the dataset has none).

    ``ValueError`` naming the image if the box is not a finite xyxy box.
    """

    camera: CalibratedImage
    object_id: int
    category_id: int
    box: np.ndarray
    visib_fract: float = 1.0
    mask_path: Path | None = None

    def __post_init__(self):
        box = np.asarray(self.box, np.float64)
        if (
            box.shape != (4,)
            or not np.all(np.isfinite(box))
            or not (box[2] > box[0] and box[3] > box[1])
        ):
            raise ValueError(
                f"view of object {self.object_id} in {self.camera.name!r}: box must be a finite "
                f"xyxy box with x1 > x0 and y1 > y0, got {np.asarray(self.box).tolist()}"
            )
        box = box.copy()
        box.setflags(write=False)
        object.__setattr__(self, "box", box)
        object.__setattr__(self, "object_id", int(self.object_id))
        object.__setattr__(self, "category_id", int(self.category_id))
        object.__setattr__(self, "visib_fract", float(self.visib_fract))
        if self.mask_path is not None:
            object.__setattr__(self, "mask_path", Path(self.mask_path))

    @property
    def name(self) -> str:
        return self.camera.name

    @property
    def image_path(self) -> Path | None:
        return self.camera.path

    @property
    def K(self) -> np.ndarray:
        return self.camera.K

    @property
    def R(self) -> np.ndarray:
        return self.camera.R

    @property
    def t(self) -> np.ndarray:
        return self.camera.t


def object_views(dataset, obj_id: int, min_visib: float = 0.5) -> list[ObjectView]:
    """Every view of ``obj_id`` in ``dataset`` (a ``BopDataset``) with a visible box and at
    least ``min_visib`` of it visible; the world is the object's model frame."""
    if not 0.0 <= min_visib <= 1.0:
        raise ValueError(f"min_visib must be in [0, 1], got {min_visib}")
    out = []
    for f in dataset:
        for o in f.objects:
            if o.obj_id != obj_id or o.bbox_visib is None:
                continue
            vis = 1.0 if o.visib_fract is None else float(o.visib_fract)
            if vis < min_visib:
                continue
            camera = CalibratedImage(f.name, f.K, o.R, o.t, f.width, f.height, f.image_path)
            out.append(ObjectView(camera, obj_id, obj_id, o.bbox_visib, vis, o.mask_visib_path))
    return out


def frame_views(frame, min_visib: float = 0.0, camera: CalibratedImage | None = None):
    """The instances of a ``BopFrame`` with a visible box and at least ``min_visib`` of them
    visible, in the frame's world (``camera``: another camera for the same image, e.g. its
    SfM registration; default ``frame.calibrated()``)."""
    if not 0.0 <= min_visib <= 1.0:
        raise ValueError(f"min_visib must be in [0, 1], got {min_visib}")
    camera = frame.calibrated() if camera is None else camera
    out = []
    for o in frame.objects:
        vis = 0.0 if o.visib_fract is None else float(o.visib_fract)
        if o.bbox_visib is None or vis < min_visib:
            continue
        out.append(ObjectView(camera, o.gt_index, o.obj_id, o.bbox_visib, vis, o.mask_visib_path))
    return out


def label_views(
    labels: Iterable, cameras: Mapping[str, CalibratedImage], min_size: float = 4.0
) -> list[ObjectView]:
    """One view per ellipse label (``jaxell.data.scene.EllipseLabel``) whose image is in
    ``cameras`` (``{name: CalibratedImage}``): the box is the label's box clipped to
    ``[0, W − 1] × [0, H − 1]``, dropped when narrower or lower than ``min_size`` pixels;
    ``visib_fract`` is the fraction of the ellipse inside the image."""
    out = []
    for lab in labels:
        cam = cameras.get(lab.image)
        if cam is None:
            continue
        b = np.clip(lab.bbox, [0, 0, 0, 0], [cam.width - 1, cam.height - 1] * 2)
        if b[2] - b[0] < min_size or b[3] - b[1] < min_size:
            continue
        out.append(ObjectView(cam, lab.object_id, lab.category_id, b, lab.inside_fraction))
    return out
