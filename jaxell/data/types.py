"""Containers shared by every reader of ``jaxell.data``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

__all__ = ["CalibratedImage"]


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
        def arr(field, shape):
            a = np.asarray(getattr(self, field), dtype=np.float64)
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
            if isinstance(v, bool) or int(v) != v or int(v) <= 0:
                raise ValueError(f"image {self.name!r}: {field} must be a positive int, got {v!r}")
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
