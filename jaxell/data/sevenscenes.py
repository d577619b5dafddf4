"""Microsoft 7-Scenes: RGB-D sequences of indoor scenes with camera poses.

Layout (as distributed, one folder per scene)::

    ROOT/chess/TrainSplit.txt, TestSplit.txt    lines "sequence1", "sequence4", ...
    ROOT/chess/seq-01/frame-000000.color.png    640×480 RGB
    ROOT/chess/seq-01/frame-000000.depth.png    uint16, mm (65535: invalid)
    ROOT/chess/seq-01/frame-000000.pose.txt     4×4 camera-to-world, metres (whitespace- or
                                                comma-separated: some derivatives use commas)

The dataset ships no intrinsics; the usual values (fx = fy = 585, cx = 320, cy = 240) are the
default and can be replaced. Poses become world→camera: ``R = R_c2wᵀ``, ``t = −R_c2wᵀ t_c2w``.

**The reference's frame** (``frame="reference"``). The paper's public code (Zins et al., GitHub
mirror ``wangg12/3D-Aware-Ellipses-for-Visual-Localization``) stores its Chess scene model
(``data/7-Scenes_Chess_scene.json``) in a re-based frame whose Z axis is the scene's vertical,
and its ``prepare_7-Scenes.py`` converts every pose into it with the transform "from the new
basis to the 7-Scenes chess basis", ``X_7scenes = R_corr X_ref + t_corr``, so that
``R_ref = R R_corr`` and ``t_ref = R t_corr + t``; it also uses the authors' own RGB calibration
fx = 532.57, fy = 531.54, cx = 320, cy = 240 (`REFERENCE_K`). Both constants are copied from
that script into `REFERENCE_FRAMES` and `REFERENCE_K`. Only Chess has a published frame.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxell.data._files import intrinsics, read_image, require_dir, require_file
from jaxell.data.types import CalibratedImage
from jaxell.geometry import validation as _checks

__all__ = [
    "SevenScenes",
    "SevenScenesFrame",
    "DEFAULT_K",
    "REFERENCE_K",
    "REFERENCE_FRAMES",
    "read_pose",
    "read_split",
]

DEFAULT_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])

#: The reference code's RGB intrinsics for 7-Scenes (``prepare_7-Scenes.py``, module docstring).
REFERENCE_K = np.array([[532.57, 0.0, 320.0], [0.0, 531.54, 240.0], [0.0, 0.0, 1.0]])

#: ``scene → (R_corr (3, 3), t_corr (3,) metres)`` with ``X_7scenes = R_corr X_ref + t_corr``:
#: the reference scene model's frame (module docstring), from ``prepare_7-Scenes.py``.
REFERENCE_FRAMES: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "chess": (
        np.array(
            [
                [0.9999979570965712, 0.0, 0.002021336855660397],
                [0.001976414712027971, -0.2096522088946130, -0.9777740255756928],
                [0.0004237777367092936, 0.9777760230776830, -0.2096517805953966],
            ]
        ),
        np.array([0.0002316996306835403, -0.1120792311204506, -0.02403173919283708]),
    ),
}
for _R, _t in REFERENCE_FRAMES.values():
    _R.setflags(write=False)
    _t.setflags(write=False)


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
    """World→camera ``(R, t)`` from a 4×4 camera-to-world ``pose.txt`` (numbers separated by
    whitespace or commas)."""
    path = require_file(path, "7-Scenes pose file")
    lines = path.read_text(errors="replace").splitlines()
    rows = [re.split(r"[\s,]+", ln.strip().strip(",")) for ln in lines if ln.strip(" \t,")]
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

    **Arguments:**
    - `root`: the folder holding the scene folders; `scene`: ``chess``, ``fire`` …
    - `split`: ``train``, ``test`` or ``all``.
    - `K (3, 3)`: intrinsics (default `DEFAULT_K`, or `REFERENCE_K` with ``frame="reference"``);
      `width`, `height`: the image size, pixels.
    - `frame`: ``"dataset"`` (default): poses as the dataset gives them; ``"reference"``: poses
      in the frame of the reference code's scene model (module docstring; Chess only), so that
      its ``7-Scenes_Chess_scene.json`` projects onto the images.

    Frames are ordered by (sequence, frame index); poses are read at construction.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        scene: str,
        split: str = "train",
        K: np.ndarray | None = None,
        width: int = 640,
        height: int = 480,
        frame: str = "dataset",
    ):
        if split not in ("train", "test", "all"):
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        if frame not in ("dataset", "reference"):
            raise ValueError(f"frame must be 'dataset' or 'reference', got {frame!r}")
        if frame == "reference" and scene not in REFERENCE_FRAMES:
            raise ValueError(
                f"frame='reference': the reference code published a scene frame only for "
                f"{sorted(REFERENCE_FRAMES)}, not for scene {scene!r}"
            )
        if K is None:
            K = REFERENCE_K if frame == "reference" else DEFAULT_K
        K = _checks.matrix("K", K, (3, 3)).astype(np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"SevenScenes: K must be 3x3, got {K.shape}")
        intrinsics(K, "SevenScenes", "K")
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, int) or not 0 < v < 2**31:
                raise ValueError(f"SevenScenes: {name} must be a positive int, got {v!r}")
        self.dir = require_dir(Path(root) / scene, f"7-Scenes scene {scene!r}")
        self.frame = frame
        if split == "all":
            seqs = sorted({int(p.name[4:]) for p in self.dir.glob("seq-*") if p.name[4:].isdigit()})
        else:
            seqs = read_split(self.dir / f"{split.capitalize()}Split.txt")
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
                if frame == "reference":
                    R_corr, t_corr = REFERENCE_FRAMES[scene]
                    R, t = R @ R_corr, R @ t_corr + t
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
