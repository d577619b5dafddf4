"""Object detections in one image: what any detector gives, plus optional predicted ellipses.

``Detections(boxes (D, 4) xyxy, categories (D,), scores (D,), ellipses=None | Ellipse (D, H))``.
``ellipses[d, h]`` is the ellipse predicted for detection ``d`` by the network of the ``h``-th
instance (in scene-model order) of the detection's category — one hypothesis per candidate
instance, as in the paper; with ``ellipses=None`` the inscribed ellipses of the boxes are used.

Detector output is read from a JSON list
``[{"file_name": ..., "detections": [{"category_id", "score", "bbox"}]}]`` with ``bbox`` either
``[x, y, w, h]`` (COCO's results format, the default) or ``[x0, y0, x1, y1]``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from jaxell.geometry import Ellipse

__all__ = ["Detections", "load_detections"]


@dataclasses.dataclass(eq=False)
class Detections:
    """Detections of one image (NumPy; see the module docstring)."""

    boxes: np.ndarray
    categories: np.ndarray
    scores: np.ndarray
    ellipses: Ellipse | None = None

    def __post_init__(self):
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        n = len(self.boxes)
        self.categories = np.asarray(self.categories, dtype=np.int64).reshape(-1)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if self.categories.shape != (n,) or self.scores.shape != (n,):
            raise ValueError(
                f"Detections: boxes {self.boxes.shape}, categories {self.categories.shape} and "
                f"scores {self.scores.shape} must have the same length"
            )
        if not np.all(np.isfinite(self.boxes)):
            raise ValueError(f"Detections.boxes has non-finite values: {self.boxes.tolist()}")
        bad = (self.boxes[:, 2] <= self.boxes[:, 0]) | (self.boxes[:, 3] <= self.boxes[:, 1])
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"Detections.boxes must be xyxy with x1 > x0 and y1 > y0; box {i} is "
                f"{self.boxes[i].tolist()}"
            )
        if self.ellipses is not None:
            shape = tuple(self.ellipses.shape)
            if len(shape) != 2 or shape[0] != n:
                raise ValueError(f"Detections.ellipses must have batch shape ({n}, H), got {shape}")

    def __len__(self) -> int:
        return len(self.boxes)


def load_detections(path: str | os.PathLike, bbox_format: str = "xywh") -> dict[str, Detections]:
    """Read a detections JSON (module docstring) into ``{file_name: Detections}``."""
    if bbox_format not in ("xywh", "xyxy"):
        raise ValueError(f"bbox_format must be 'xywh' or 'xyxy', got {bbox_format!r}")
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"detections file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of images, got {type(data).__name__}")
    out = {}
    for i, item in enumerate(data):
        where = f"{path}: entry {i}"
        if not isinstance(item, dict) or "file_name" not in item or "detections" not in item:
            raise ValueError(f"{where} needs 'file_name' and 'detections'")
        boxes, cats, scores = [], [], []
        for j, det in enumerate(item["detections"]):
            try:
                b = [float(v) for v in det["bbox"]]
                cats.append(int(det["category_id"]))
                scores.append(float(det.get("score", 1.0)))
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{where}, detection {j}: bad or missing field ({e!r})") from None
            if len(b) != 4:
                raise ValueError(f"{where}, detection {j}: bbox must have 4 numbers, got {b}")
            if bbox_format == "xywh":
                b = [b[0], b[1], b[0] + b[2], b[1] + b[3]]
            boxes.append(b)
        try:
            out[str(item["file_name"])] = Detections(
                np.asarray(boxes).reshape(-1, 4), np.asarray(cats, int), np.asarray(scores)
            )
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    return out
