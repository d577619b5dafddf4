"""Object detections in one image: what any detector gives, plus optional predicted ellipses.

``Detections(boxes (D, 4) xyxy, categories (D,), scores (D,), ellipses=None | Ellipse (D, H))``.
``ellipses[d, h]`` is the ellipse predicted for detection ``d`` by the network of the ``h``-th
instance (in scene-model order) of the detection's category — one hypothesis per candidate
instance, as in the paper; with ``ellipses=None`` the inscribed ellipses of the boxes are used.

Detector files (`load_detections`) come in two layouts, both JSON lists:

- per image (the reference code's Detectron2 output, OA-SLAM's YOLOv5 files, jaxell's own):
  ``[{"file_name": ..., "detections": [{"category_id", "score", "bbox"}]}]``;
- flat COCO results (Detectron2's and pycocotools' ``results.json``):
  ``[{"image_id", "category_id", "bbox", "score"}]``, with the image id → file name map of the
  COCO annotation file (its ``images: [{"id", "file_name"}]``) or given as a dict.

The score is read from the first key present of `SCORE_KEYS` (``score``: COCO, Detectron2;
``detection_score``: OA-SLAM; ``confidence``: YOLO exports). A detection with none of them is
refused unless the caller says the file has no scores (``scores_absent=True``: every score is
then 1). ``bbox`` is ``[x, y, w, h]`` (COCO's, the default) or ``[x0, y0, x1, y1]``
(``bbox_format="xyxy"``: the reference code's and OA-SLAM's files). Boxes are kept as given,
including those that touch or cross the image border (a truncated object's box ends there).

``save_detections`` writes the per-image layout (``detections_json``), xyxy by default.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from jaxell.geometry import Ellipse
from jaxell.geometry import validation as _checks

__all__ = [
    "Detections",
    "SCORE_KEYS",
    "detections_json",
    "find_detections",
    "load_detections",
    "save_detections",
]

#: The keys a detection's score is read from, in this order.
SCORE_KEYS = ("score", "detection_score", "confidence")


@dataclasses.dataclass(eq=False)
class Detections:
    """Detections of one image (NumPy; see the module docstring)."""

    boxes: np.ndarray
    categories: np.ndarray
    scores: np.ndarray
    ellipses: Ellipse | None = None

    def __post_init__(self):
        boxes = _checks.finite("Detections.boxes", self.boxes)
        if boxes.size == 0:
            boxes = boxes.reshape(0, 4)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"Detections.boxes must have shape (D, 4), got {boxes.shape}")
        self.boxes = boxes.astype(np.float64)
        n = len(self.boxes)
        self.categories = _checks.integers("Detections.categories", self.categories).reshape(-1)
        scores = _checks.finite("Detections.scores", self.scores).astype(np.float64).reshape(-1)
        if self.categories.shape != (n,) or scores.shape != (n,):
            raise ValueError(
                f"Detections: boxes {self.boxes.shape}, categories {self.categories.shape} and "
                f"scores {scores.shape} must have the same length"
            )
        bad = ~((scores >= 0) & (scores <= 1))
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"Detections.scores must be in [0, 1]; score {i} is {scores[i]!r}")
        self.scores = scores
        bad = (self.boxes[:, 2] <= self.boxes[:, 0]) | (self.boxes[:, 3] <= self.boxes[:, 1])
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"Detections.boxes must be xyxy with x1 > x0 and y1 > y0; box {i} is "
                f"{self.boxes[i].tolist()}"
            )
        if self.ellipses is not None:
            if not isinstance(self.ellipses, Ellipse):
                raise ValueError(
                    f"Detections.ellipses must be an Ellipse or None, got "
                    f"{type(self.ellipses).__name__}"
                )
            shape = tuple(self.ellipses.shape)
            if len(shape) != 2 or shape[0] != n:
                raise ValueError(f"Detections.ellipses must have batch shape ({n}, H), got {shape}")
            # A NaN or a zero axis from a network would make every hypothesis through this
            # detection fail, and the frame with it, for a reason that names none of this.
            _checks.ellipse("Detections.ellipses", self.ellipses)

    def __len__(self) -> int:
        return len(self.boxes)


def _read_json(path: Path):
    from jaxell.data.files import read_json

    return read_json(path, "detections file")


def _image_names(image_names, path: Path) -> dict[int, str]:
    """The image id → file name map, from a dict or a COCO annotation file's ``images``."""
    from jaxell.data.files import as_int, get, read_json

    if isinstance(image_names, Mapping):
        out = {}
        for k, v in image_names.items():
            if isinstance(k, bool) or not isinstance(k, int | str) or not isinstance(v, str):
                raise ValueError(
                    f"image_names must map integer image ids to file names, got {k!r}: {v!r}"
                )
            out[as_int(k, path, f"image_names key {k!r}", key=True)] = v
        return out
    coco = Path(image_names)
    obj = read_json(coco, "COCO annotation file (image_names)")
    out = {}
    for i, im in enumerate(get(obj, "images", coco, "", list)):
        where = f"images[{i}]"
        iid = as_int(get(im, "id", coco, where), coco, f"{where}.id")
        if iid in out:
            raise ValueError(f"{coco}: {where}.id {iid} is repeated")
        out[iid] = get(im, "file_name", coco, where, str)
    return out


def _score(det: dict, where: str, scores_absent: bool) -> float:
    for key in SCORE_KEYS:
        if key in det:
            return det[key]
    if scores_absent:
        return 1.0
    raise ValueError(
        f"{where}: no score: its keys are {sorted(det)}, the known score keys are "
        f"{list(SCORE_KEYS)}; pass scores_absent=True if the file has no scores"
    )


def _box(b, where: str, bbox_format: str) -> list[float]:
    if (
        not isinstance(b, list)
        or len(b) != 4
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in b)
    ):
        raise ValueError(f"{where}: bad or missing field: bbox must be 4 numbers, got {b!r}")
    b = [float(v) for v in b]
    if bbox_format == "xywh":
        b = [b[0], b[1], b[0] + b[2], b[1] + b[3]]
    return b


def _parse(det, where: str, bbox_format: str, scores_absent: bool):
    if not isinstance(det, dict):
        raise ValueError(f"{where}: a detection must be an object, got {type(det).__name__}")
    for key in ("bbox", "category_id"):
        if key not in det:
            raise ValueError(f"{where}: bad or missing field: no key {key!r}")
    cat = det["category_id"]
    if isinstance(cat, bool) or not (
        isinstance(cat, int) or (isinstance(cat, float) and cat.is_integer())
    ):
        raise ValueError(f"{where}: category_id must be an integer, got {cat!r}")
    score = _score(det, where, scores_absent)
    if isinstance(score, bool) or not isinstance(score, int | float) or not 0 <= score <= 1:
        raise ValueError(f"{where}: the score must be a number in [0, 1], got {score!r}")
    return _box(det["bbox"], where, bbox_format), int(cat), float(score)


def load_detections(
    path: str | os.PathLike,
    bbox_format: str = "xywh",
    *,
    image_names: Mapping[int, str] | str | os.PathLike | None = None,
    scores_absent: bool = False,
) -> dict[str, Detections]:
    """Read a detector's JSON file (either layout of the module docstring).

    **Arguments:**
    - `path`: the file.
    - `bbox_format`: ``"xywh"`` (COCO, the default) or ``"xyxy"``.
    - `image_names`: for flat COCO results, the image id → file name map, or the path of the
      COCO annotation file whose ``images`` hold it (required for that layout).
    - `scores_absent`: the file has no scores: every detection gets score 1.

    **Returns:** ``{file_name: Detections}`` (an image without detections maps to empty
    `Detections` in the per-image layout, and is absent from flat results). ``ValueError``
    naming the file, the entry and the field on bad input.
    """
    if bbox_format not in ("xywh", "xyxy"):
        raise ValueError(f"bbox_format must be 'xywh' or 'xyxy', got {bbox_format!r}")
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list (of images or of detections), got "
                         f"{type(data).__name__}")  # fmt: skip
    if data and isinstance(data[0], dict) and "image_id" in data[0] and "detections" not in data[0]:
        return _load_flat(path, data, bbox_format, image_names, scores_absent)
    out: dict[str, Detections] = {}
    first: dict[str, int] = {}
    for i, item in enumerate(data):
        where = f"{path}: entry {i}"
        if not isinstance(item, dict) or "file_name" not in item or "detections" not in item:
            raise ValueError(f"{where} needs 'file_name' and 'detections' (or, for flat COCO "
                             "results, every entry an 'image_id')")  # fmt: skip
        name, dets = item["file_name"], item["detections"]
        if not isinstance(name, str) or not isinstance(dets, list):
            raise ValueError(f"{where}: file_name must be a string and detections a list")
        if name in first:
            raise ValueError(f"{where}: file_name {name!r} is repeated (first at entry "
                             f"{first[name]})")  # fmt: skip
        first[name] = i
        rows = [
            _parse(d, f"{where}, detection {j}", bbox_format, scores_absent)
            for j, d in enumerate(dets)
        ]
        out[name] = _detections(rows, where)
    return out


def _load_flat(path, data, bbox_format, image_names, scores_absent) -> dict[str, Detections]:
    from jaxell.data.files import as_int

    if image_names is None:
        raise ValueError(
            f"{path}: flat COCO results name images by image_id: pass image_names (the COCO "
            "annotation file, or a dict image id -> file name)"
        )
    names = _image_names(image_names, path)
    rows: dict[int, list] = {}
    for i, det in enumerate(data):
        where = f"{path}: entry {i}"
        if not isinstance(det, dict) or "image_id" not in det:
            raise ValueError(f"{where}: flat COCO results need an 'image_id' in every entry")
        iid = as_int(det["image_id"], path, f"entry {i}.image_id")
        if iid not in names:
            raise ValueError(f"{where}: image_id {iid} is not in image_names")
        rows.setdefault(iid, []).append(_parse(det, where, bbox_format, scores_absent))
    return {names[iid]: _detections(r, f"{path}: image_id {iid}") for iid, r in rows.items()}


def _detections(rows, where: str) -> Detections:
    boxes = np.asarray([r[0] for r in rows], np.float64).reshape(-1, 4)
    try:
        return Detections(boxes, np.asarray([r[1] for r in rows], np.int64),
                          np.asarray([r[2] for r in rows], np.float64))  # fmt: skip
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def find_detections(table: Mapping[str, Detections], name: str) -> Detections | None:
    """The entry of ``table`` for image ``name``: the exact key, else the one key whose path
    ends with ``name``'s components (detector files often hold absolute paths of another
    machine: ``/home/…/chess/seq-01/frame-000000.color.png`` for ``seq-01/frame-000000…``),
    else the one key that ``name``'s path ends with (a file that holds shorter paths, or bare
    file names). A key whose folders contradict ``name``'s does not match, so that
    ``seq-02/frame-000000.color.png`` never takes ``…/seq-01/frame-000000.color.png``'s boxes.
    ``None`` if no key matches; ``ValueError`` if several match equally.
    """
    if name in table:
        return table[name]
    parts = Path(name).parts
    ends = lambda a, b: len(a) >= len(b) and a[len(a) - len(b) :] == b  # b is a's suffix
    for hits in (
        [k for k in table if ends(Path(k).parts, parts)],
        [k for k in table if ends(parts, Path(k).parts)],
    ):
        if len(hits) == 1:
            return table[hits[0]]
        if len(hits) > 1:
            raise ValueError(
                f"image {name!r} matches {len(hits)} entries of the detections: {hits[:3]}"
            )
    return None


def detections_json(table, bbox_format: str = "xyxy") -> list:
    """``{file_name: Detections}`` (or a sequence of ``(file_name, Detections)``) as the JSON
    list that ``load_detections`` reads, boxes in ``bbox_format``."""
    if bbox_format not in ("xywh", "xyxy"):
        raise ValueError(f"bbox_format must be 'xywh' or 'xyxy', got {bbox_format!r}")
    items = table.items() if isinstance(table, dict) else table
    out = []
    for name, d in items:
        boxes = np.asarray(d.boxes, np.float64)
        if bbox_format == "xywh":
            boxes = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
        out.append(
            {
                "file_name": str(name),
                "detections": [
                    {"category_id": int(c), "score": float(s), "bbox": [float(v) for v in b]}
                    for b, c, s in zip(boxes, d.categories, d.scores, strict=True)
                ],
            }
        )
    return out


def save_detections(path: str | os.PathLike, table, bbox_format: str = "xyxy") -> Path:
    """Write ``detections_json(table, bbox_format)`` atomically."""
    from jaxell.io import write_json_atomic

    return write_json_atomic(path, detections_json(table, bbox_format))
