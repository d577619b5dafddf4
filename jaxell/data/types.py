"""Containers shared by every reader of ``jaxell.data``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from jaxell.geometry import validation as _checks

__all__ = ["CalibratedImage", "BoxAnnotation"]


@dataclasses.dataclass(frozen=True, eq=False)
class CalibratedImage:
    """One image with its pinhole intrinsics and world→camera pose (DESIGN.md conventions).

    **Fields:**
    - `name`: the image's identifier (its file name relative to the dataset's image folder).
    - `K (3, 3)`: intrinsics, pixels, origin at the centre of the top-left pixel.
    - `R (3, 3)`, `t (3,)`: world→camera, ``x_cam = R X + t``, metres.
    - `width`, `height`: pixels.
    - `path`: the image file, where the reader knows it (``None`` otherwise).

    Arrays are stored as float64 NumPy; the constructor checks shapes, finiteness and that
    ``R`` is a rotation, raising ``ValueError`` naming the image and the field.
    """

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    path: Path | None = None

    def __post_init__(self):
        if not isinstance(self.name, str):
            raise ValueError(f"CalibratedImage.name must be a string, got {self.name!r}")

        def arr(field, shape):
            raw = np.asarray(getattr(self, field))
            if raw.dtype.kind not in "iuf":
                raise ValueError(f"image {self.name!r}: {field} must be numeric, got {raw.dtype}")
            a = raw.astype(np.float64)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(
                    f"image {self.name!r}: {field} must be a finite array of shape {shape}, "
                    f"got shape {a.shape}"
                )
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, field, a)
            return a

        K = arr("K", (3, 3))
        R = arr("R", (3, 3))
        arr("t", (3,))
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise ValueError(
                f"image {self.name!r}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                f"with fx, fy > 0, got {K.tolist()}"
            )
        with np.errstate(over="ignore", invalid="ignore"):  # huge entries fail below anyway
            err = np.abs(R.T @ R - np.eye(3)).max()
            det = np.linalg.det(R)
        if not err <= 1e-6 or not det > 0:
            raise ValueError(
                f"image {self.name!r}: R must be a rotation matrix (|RᵀR - I| = {err:.1e}, "
                f"det = {det:.3f})"
            )
        for field in ("width", "height"):
            v = getattr(self, field)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | np.integer | float)
                or int(v) != v
                or not 0 < int(v) < 2**31
            ):
                raise ValueError(
                    f"image {self.name!r}: {field} must be a positive int (< 2**31), got {v!r}"
                )
            object.__setattr__(self, field, int(v))
        if self.path is not None:
            object.__setattr__(self, "path", Path(self.path))

    @property
    def P(self) -> np.ndarray:
        """Projection matrix ``K [R | t]`` (3, 4)."""
        return self.K @ np.concatenate([self.R, self.t[:, None]], axis=1)

    @property
    def center(self) -> np.ndarray:
        """Camera centre ``−Rᵀ t`` (3,), world frame, metres."""
        return -self.R.T @ self.t


@dataclasses.dataclass(frozen=True)
class BoxAnnotation:
    """A box around object ``object_id`` (of ``category_id``) in image ``image``, xyxy pixels.

    What a person draws in ≥ 3 images to build a scene model (``jaxell.data.scene``), and
    what ``BopDataset.box_annotations`` reads from a dataset's ground truth.
    """

    image: str
    object_id: int
    category_id: int
    bbox: tuple[float, float, float, float]

    def __post_init__(self):
        if not isinstance(self.image, str):
            raise ValueError(f"BoxAnnotation.image must be an image name, got {self.image!r}")
        for name in ("object_id", "category_id"):
            v = getattr(self, name)
            ok = isinstance(v, int | np.integer) or (isinstance(v, float) and v.is_integer())
            if isinstance(v, bool) or not ok:
                raise ValueError(f"BoxAnnotation.{name} must be an integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        b = _checks.boxes_xyxy(f"BoxAnnotation.bbox (object {self.object_id})", self.bbox)
        if b.shape != (4,):
            raise ValueError(f"BoxAnnotation.bbox must be 4 numbers, got shape {b.shape}")
        object.__setattr__(self, "bbox", tuple(float(v) for v in b))
