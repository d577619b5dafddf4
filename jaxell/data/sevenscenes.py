"""Microsoft 7-Scenes: RGB-D sequences of indoor scenes with camera poses.

Layout (as distributed, one folder per scene)::

    ROOT/chess/TrainSplit.txt, TestSplit.txt    lines "sequence1", "sequence4", ...
    ROOT/chess/seq-01/frame-000000.color.png    640×480 RGB
    ROOT/chess/seq-01/frame-000000.depth.png    uint16, mm (65535: invalid)
    ROOT/chess/seq-01/frame-000000.pose.txt     4×4 camera-to-world, metres

The dataset ships no intrinsics; the usual values (fx = fy = 585, cx = 320, cy = 240) are the
default and can be replaced. Poses become world→camera: ``R = R_c2wᵀ``, ``t = −R_c2wᵀ t_c2w``.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxell.data._files import read_image, require_dir, require_file
from jaxell.data.types import CalibratedImage

__all__ = ["SevenScenes", "SevenScenesFrame", "DEFAULT_K", "read_pose", "read_split"]

DEFAULT_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True, eq=False)
class SevenScenesFrame:
    """One frame: `sequence` (int), `index`, `image_path`, `depth_path`, world→camera `R (3, 3)`,
    `t (3,)` metres, `K (3, 3)`, `width`, `height`.
    """

    sequence: int
    index: int
    image_path: Path
    depth_path: Path
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    width: int
    height: int

    @property
    def name(self) -> str:
        return f"seq-{self.sequence:02d}/{self.image_path.name}"

    def image(self) -> np.ndarray:
        return read_image(self.image_path)

    def depth(self) -> np.ndarray:
        """Depth ``(H, W)`` metres, 0 where invalid."""
        raw = read_image(self.depth_path).astype(np.float64)
        return np.where(raw == 65535, 0.0, raw / 1000.0)

    def calibrated(self) -> CalibratedImage:
        return CalibratedImage(
            self.name, self.K, self.R, self.t, self.width, self.height, self.image_path
        )


def read_split(path: str | os.PathLike) -> list[int]:
    """Sequence numbers listed in ``TrainSplit.txt``/``TestSplit.txt`` (``sequenceN`` lines)."""
    path = require_file(path, "7-Scenes split file")
    seqs = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        m = re.fullmatch(r"sequence\s*(\d+)", line)
        if m is None:
            raise ValueError(f"{path}: line {n}: expected 'sequenceN', got {line[:40]!r}")
        seqs.append(int(m.group(1)))
    if not seqs:
        raise ValueError(f"{path}: no sequences listed")
    return seqs


def read_pose(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """World→camera ``(R, t)`` from a 4×4 camera-to-world ``pose.txt``."""
    path = require_file(path, "7-Scenes pose file")
    rows = [ln.split() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    if len(rows) != 4 or any(len(r) != 4 for r in rows):
        bad = next((i + 1 for i, r in enumerate(rows) if len(r) != 4), len(rows) + 1)
        raise ValueError(f"{path}: line {bad}: a pose file holds 4 lines of 4 numbers")
    try:
        T = np.array(rows, dtype=np.float64)
    except ValueError:
        line = next(i + 1 for i, r in enumerate(rows) if not _numbers(r))
        raise ValueError(f"{path}: line {line}: non-numeric value") from None
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{path}: not a rigid 4×4 transform (last row {T[3].tolist()})")
    Rcw = T[:3, :3]
    err = np.abs(Rcw.T @ Rcw - np.eye(3)).max()
    if err > 1e-2 or np.linalg.det(Rcw) < 0:
        raise ValueError(f"{path}: rotation part is not a rotation (|RᵀR - I| = {err:.1e})")
    u, _, vt = np.linalg.svd(Rcw)
    R = (u @ vt).T
    return R, -R @ T[:3, 3]


def _numbers(tokens) -> bool:
    try:
        [float(t) for t in tokens]
        return True
    except ValueError:
        return False


class SevenScenes(Sequence[SevenScenesFrame]):
    """The frames of one 7-Scenes scene for a split.

    **Arguments:** `root` (holding the scene folders), `scene` (``chess``, ``fire`` …), `split`
    ``train``, ``test`` or ``all``, intrinsics `K (3, 3)` and the image `width`, `height`.
    Frames are ordered by (sequence, frame index); poses are read at construction.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        scene: str,
        split: str = "train",
        K: np.ndarray = DEFAULT_K,
        width: int = 640,
        height: int = 480,
    ):
        self.dir = require_dir(Path(root) / scene, f"7-Scenes scene {scene!r}")
        if split == "all":
            seqs = sorted({int(p.name[4:]) for p in self.dir.glob("seq-*") if p.name[4:].isdigit()})
        elif split in ("train", "test"):
            seqs = read_split(self.dir / f"{split.capitalize()}Split.txt")
        else:
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        K = np.asarray(K, np.float64)
        self.frames: list[SevenScenesFrame] = []
        for s in seqs:
            folder = require_dir(self.dir / f"seq-{s:02d}", f"sequence {s}")
            poses = sorted(folder.glob("frame-*.pose.txt"))
            if not poses:
                raise FileNotFoundError(f"{folder}: no frame-XXXXXX.pose.txt files")
            for pose in poses:
                stem = pose.name[: -len(".pose.txt")]
                color = folder / f"{stem}.color.png"
                if not color.is_file():
                    raise FileNotFoundError(f"{color}: colour image missing for {pose.name}")
                R, t = read_pose(pose)
                self.frames.append(
                    SevenScenesFrame(
                        s, int(stem[6:]), color, folder / f"{stem}.depth.png", R, t, K,
                        width, height,
                    )
                )  # fmt: skip

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    def calibrated_images(self) -> list[CalibratedImage]:
        return [f.calibrated() for f in self.frames]
