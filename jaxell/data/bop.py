"""BOP datasets (``lm``, ``lmo``, ``tless``, … and jaxell's synthetic ones), read and written.

Layout (BOP "scenewise" format)::

    ROOT/camera.json                      {"fx", "fy", "cx", "cy", "width", "height", ...}
    ROOT/models/models_info.json          {"1": {"diameter", "min_x", ..., "size_z"}, ...}  mm
    ROOT/models/obj_000001.ply            ASCII or binary PLY, mm
    ROOT/SPLIT/000001/scene_camera.json   {"0": {"cam_K": [9], "depth_scale", ["cam_R_w2c",
                                           "cam_t_w2c"]}, ...}
    ROOT/SPLIT/000001/scene_gt.json       {"0": [{"obj_id", "cam_R_m2c": [9], "cam_t_m2c": [3]}]}
    ROOT/SPLIT/000001/scene_gt_info.json  {"0": [{"bbox_obj": xywh, "bbox_visib": xywh,
                                           "px_count_all", "px_count_visib", "visib_fract"}]}
    ROOT/SPLIT/000001/{rgb,gray}/000000.png|jpg, depth/000000.png,
    ROOT/SPLIT/000001/{mask,mask_visib}/000000_000000.png   (image id _ index in scene_gt)

At this boundary millimetres become metres and BOP's ``xywh`` boxes become jaxell's ``xyxy``.
``cam_R_m2c``/``cam_t_m2c`` are model→camera, i.e. world→camera when the model frame is the
world. BOP's boxes hold the extreme pixels of a mask: ``(x, y, w, h)`` with ``w = x_max − x_min``
(bop_toolkit's ``calc_2d_bbox``); in jaxell's pixel-centre coordinates the mask's outer edges
are ``x − ½ … x + w + ½``, which is what ``bbox_visib`` (xyxy) holds here. An empty mask is
``[-1, -1, -1, -1]`` in BOP and ``None`` here.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from jaxell.data._files import (
    ROTATION_EXACT_TOL,
    ROTATION_NOISE_TOL,
    AnnotationNoiseWarning,
    as_array,
    as_int,
    as_number,
    as_rotation,
    get,
    intrinsics,
    key_path,
    read_image,
    read_json,
    require_dir,
    require_file,
)
from jaxell.data.ply import PlyData, read_ply, write_ply
from jaxell.data.types import BoxAnnotation, CalibratedImage
from jaxell.io import write_json_atomic

__all__ = [
    "AnnotationNoiseWarning",
    "BopDataset",
    "BopFrame",
    "BopObject",
    "ModelInfo",
    "models_info",
    "load_model",
    "calibrated_images",
    "xywh_to_xyxy",
    "xyxy_to_xywh",
    "write_camera",
    "write_models",
    "BopSceneWriter",
]

_MM = 1e-3


def xywh_to_xyxy(box) -> np.ndarray | None:
    """BOP box ``(x, y, w, h)`` → jaxell edges ``(x−½, y−½, x+w+½, y+h+½)``; None if empty."""
    x, y, w, h = np.asarray(box, np.float64)
    if w < 0 or h < 0:
        return None
    return np.array([x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5])


def xyxy_to_xywh(box) -> list[int]:
    """Inverse of `xywh_to_xyxy`, rounded to whole pixels."""
    x0, y0, x1, y1 = np.asarray(box, np.float64)
    x, y = round(x0 + 0.5), round(y0 + 0.5)
    return [int(x), int(y), int(round(x1 - 0.5) - x), int(round(y1 - 0.5) - y)]


# ---------------------------------------------------------------------- models


@dataclasses.dataclass(frozen=True)
class ModelInfo:
    """``models_info.json`` entry, in metres: ``diameter``, ``min (3,)``, ``size (3,)``."""

    obj_id: int
    diameter: float
    min: np.ndarray
    size: np.ndarray
    symmetries_discrete: tuple = ()
    symmetries_continuous: tuple = ()


def models_info(root: str | os.PathLike, models_dir: str = "models") -> dict[int, ModelInfo]:
    """Read ``ROOT/models/models_info.json``: ``obj_id → ModelInfo`` in metres."""
    path = Path(root) / models_dir / "models_info.json"
    obj = read_json(path, "models_info.json")
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: must be an object keyed by obj_id")
    out = {}
    for key, info in obj.items():
        oid = as_int(key, path, f"key {key!r}", key=True)
        num = lambda f, info=info, key=key, **kw: as_number(
            get(info, f, path, key), path, f"{key}.{f}", **kw
        )
        d = num("diameter", lo=0.0, lo_open=True)
        mins = [num(f"min_{a}") for a in "xyz"]
        sizes = [num(f"size_{a}", lo=0.0) for a in "xyz"]
        for sym in ("symmetries_discrete", "symmetries_continuous"):
            if not isinstance(info.get(sym, []), list):
                raise ValueError(f"{path}: {key}.{sym} must be a list")
        sym_d = tuple(
            as_array(s, (4, 4), path, key_path(key, "symmetries_discrete", i)) * [1, 1, 1, _MM]
            for i, s in enumerate(info.get("symmetries_discrete", []))
        )
        sym_c = tuple(
            {
                "axis": as_array(
                    get(s, "axis", path, key_path(key, "symmetries_continuous", i)),
                    (3,),
                    path,
                    key_path(key, "symmetries_continuous", i, "axis"),
                ),
                "offset": _MM
                * as_array(
                    get(s, "offset", path, key_path(key, "symmetries_continuous", i)),
                    (3,),
                    path,
                    key_path(key, "symmetries_continuous", i, "offset"),
                ),
            }
            for i, s in enumerate(info.get("symmetries_continuous", []))
        )
        out[oid] = ModelInfo(
            oid, d * _MM, np.asarray(mins) * _MM, np.asarray(sizes) * _MM, sym_d, sym_c
        )
    return out


def load_model(root: str | os.PathLike, obj_id: int, models_dir: str = "models") -> PlyData:
    """The PLY of ``obj_id`` (coordinates as in the file, i.e. mm for BOP)."""
    return read_ply(Path(root) / models_dir / f"obj_{obj_id:06d}.ply")


def model_points(root: str | os.PathLike, obj_id: int, models_dir: str = "models") -> np.ndarray:
    """Vertices ``(n, 3)`` of ``obj_id``'s model, metres."""
    return load_model(root, obj_id, models_dir).points * _MM


# ---------------------------------------------------------------------- frames


@dataclasses.dataclass(frozen=True, eq=False)
class BopObject:
    """One annotated object instance in a frame.

    **Fields:** `obj_id`; `gt_index` (its position in ``scene_gt``, which names its masks);
    `R (3, 3)`, `t (3,)` model→camera, metres; `bbox_obj`, `bbox_visib` xyxy pixels (or None
    without ``scene_gt_info.json``); `visib_fract`, `px_count_visib`; `mask_path`,
    `mask_visib_path` (None if the file is absent).
    """

    obj_id: int
    gt_index: int
    R: np.ndarray
    t: np.ndarray
    bbox_obj: np.ndarray | None = None
    bbox_visib: np.ndarray | None = None
    visib_fract: float | None = None
    px_count_visib: int | None = None
    mask_path: Path | None = None
    mask_visib_path: Path | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class BopFrame:
    """One image of a BOP split.

    **Fields:** `scene_id`, `im_id`, `image_path`, `depth_path` (None if absent), `K (3, 3)`,
    `width`, `height`, `depth_scale` (depth unit in mm), `objects`, and the optional world→camera
    pose `R_w2c (3, 3)`, `t_w2c (3,)` metres.
    """

    scene_id: int
    im_id: int
    image_path: Path
    depth_path: Path | None
    K: np.ndarray
    width: int
    height: int
    depth_scale: float
    objects: tuple[BopObject, ...]
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None

    @property
    def name(self) -> str:
        """``"<scene>/<rgb|gray>/<file>"``: the frame's name as a `CalibratedImage`."""
        return f"{self.scene_id:06d}/{self.image_path.parent.name}/{self.image_path.name}"

    def image(self) -> np.ndarray:
        """RGB ``(H, W, 3)`` uint8 (or gray ``(H, W)``)."""
        return read_image(self.image_path)

    def depth(self) -> np.ndarray:
        """Depth ``(H, W)`` float64 in metres (0 where unknown)."""
        if self.depth_path is None:
            raise FileNotFoundError(f"scene {self.scene_id} image {self.im_id}: no depth image")
        return read_image(self.depth_path).astype(np.float64) * (self.depth_scale * _MM)

    def object(self, obj_id: int) -> BopObject:
        """The first instance of ``obj_id``; ``KeyError`` if not annotated in this frame."""
        for o in self.objects:
            if o.obj_id == obj_id:
                return o
        raise KeyError(f"scene {self.scene_id} image {self.im_id}: no object {obj_id}")

    def calibrated(self, world_obj: int | None = None, name: str | None = None) -> CalibratedImage:
        """As a `CalibratedImage`: world = ``cam_*_w2c`` if present, else ``world_obj``'s frame
        (or the single annotated object's); named ``name`` (default `name`; SfM names an image
        by its file name, ``image_path.name``).
        """
        if world_obj is not None:
            try:
                o = self.object(world_obj)
            except KeyError:
                raise ValueError(
                    f"scene {self.scene_id} image {self.im_id}: world_obj {world_obj!r} is not "
                    f"annotated (objects: {[o.obj_id for o in self.objects]})"
                ) from None
            R, t = o.R, o.t
        elif self.R_w2c is not None:
            R, t = self.R_w2c, self.t_w2c
        elif len(self.objects) == 1:
            R, t = self.objects[0].R, self.objects[0].t
        else:
            raise ValueError(
                f"scene {self.scene_id} image {self.im_id}: no cam_R_w2c and "
                f"{len(self.objects)} objects: pass world_obj to choose the world frame"
            )
        name = self.name if name is None else name
        return CalibratedImage(name, self.K, R, t, self.width, self.height, self.image_path)


def _list_images(folder: Path) -> dict[int, Path]:
    out = {}
    if folder.is_dir():
        for entry in os.scandir(folder):
            stem, ext = os.path.splitext(entry.name)
            if ext.lower() in (".png", ".jpg", ".jpeg", ".tif") and stem.isdigit():
                out[int(stem)] = Path(entry.path)
    return out


def _camera_size(root: Path) -> tuple[int, int] | None:
    path = root / "camera.json"
    if not path.is_file():
        cands = sorted(root.glob("camera*.json"))
        if len(cands) != 1:
            return None
        path = cands[0]
    cam = read_json(path, "camera.json")
    return (
        as_int(get(cam, "width", path, ""), path, "width", lo=1),
        as_int(get(cam, "height", path, ""), path, "height", lo=1),
    )


def _read_scene(scene_dir: Path, size, known_ids, errors: list[float]) -> list[BopFrame]:
    """The frames of one scene folder; appends each rotation's |RᵀR − I| to ``errors``."""

    def rotation(value, path, name):
        R, err = as_rotation(value, path, name)
        errors.append(err)
        return R

    scene_id = int(scene_dir.name)
    cam_path = scene_dir / "scene_camera.json"
    gt_path = scene_dir / "scene_gt.json"
    info_path = scene_dir / "scene_gt_info.json"
    cams = read_json(cam_path, "scene_camera.json")
    gts = read_json(gt_path, "scene_gt.json") if gt_path.is_file() else {}
    infos = read_json(info_path, "scene_gt_info.json") if info_path.is_file() else None
    for p, o in ((cam_path, cams), (gt_path, gts), (info_path, infos)):
        if o is not None and not isinstance(o, dict):
            raise ValueError(f"{p}: must be an object keyed by image id")
    images = _list_images(scene_dir / "rgb") or _list_images(scene_dir / "gray")
    depths = _list_images(scene_dir / "depth")
    frames = []
    for key in sorted(cams, key=lambda k: as_int(k, cam_path, f"key {k!r}", key=True)):
        im_id = as_int(key, cam_path, f"key {key!r}", key=True)
        cam = cams[key]
        K = as_array(get(cam, "cam_K", cam_path, key), (3, 3), cam_path, f"{key}.cam_K")
        intrinsics(K, cam_path, f"{key}.cam_K (image {im_id})")
        depth_scale = 1.0
        if "depth_scale" in cam:
            depth_scale = as_number(
                cam["depth_scale"], cam_path, f"{key}.depth_scale", lo=0.0, lo_open=True
            )
        R_w2c = t_w2c = None
        if "cam_R_w2c" in cam:
            R_w2c = rotation(cam["cam_R_w2c"], cam_path, f"{key}.cam_R_w2c (image {im_id})")
            t_w2c = (
                as_array(get(cam, "cam_t_w2c", cam_path, key), (3,), cam_path, f"{key}.cam_t_w2c")
                * _MM
            )
        if im_id not in images:
            raise FileNotFoundError(
                f"{scene_dir / 'rgb'}: no image {im_id:06d}.png/.jpg for {cam_path} key {key!r}"
            )
        image_path = images[im_id]
        if size is None:
            h, w = read_image(image_path).shape[:2]
        else:
            w, h = size
        gt_list = gts.get(key, []) if gts else []
        if not isinstance(gt_list, list):
            raise ValueError(f"{gt_path}: {key} must be a list of objects")
        info_list = None
        if infos is not None:
            info_list = get(infos, key, info_path, "", list)
            if len(info_list) != len(gt_list):
                raise ValueError(
                    f"{info_path}: {key} has {len(info_list)} entries, scene_gt has {len(gt_list)}"
                )
        objects = []
        for i, g in enumerate(gt_list):
            w_ = key_path(key, i)
            oid = as_int(get(g, "obj_id", gt_path, w_), gt_path, f"{w_}.obj_id", lo=0)
            if known_ids is not None and oid not in known_ids:
                raise ValueError(
                    f"{gt_path}: {w_}.obj_id {oid} is not in models_info.json "
                    f"(known: {sorted(known_ids)})"
                )
            R = rotation(
                get(g, "cam_R_m2c", gt_path, w_),
                gt_path,
                f"{w_}.cam_R_m2c (image {im_id}, instance {i})",
            )
            t = as_array(get(g, "cam_t_m2c", gt_path, w_), (3,), gt_path, f"{w_}.cam_t_m2c")
            extra = {}
            if info_list is not None:
                inf = info_list[i]
                wi = key_path(key, i)
                for f in ("bbox_obj", "bbox_visib"):
                    b = as_array(get(inf, f, info_path, wi), (4,), info_path, f"{wi}.{f}")
                    if (b[2:] < 0).any() and not (b == -1).all():
                        raise ValueError(
                            f"{info_path}: {wi}.{f} must be x, y, w, h with w, h >= 0 (or "
                            f"[-1, -1, -1, -1] for an empty mask), got {b.tolist()}"
                        )
                    extra[f] = xywh_to_xyxy(b)
                extra["visib_fract"] = as_number(
                    get(inf, "visib_fract", info_path, wi), info_path, f"{wi}.visib_fract", 0, 1
                )
                if "px_count_visib" in inf:
                    extra["px_count_visib"] = as_int(
                        inf["px_count_visib"], info_path, f"{wi}.px_count_visib", lo=0
                    )
            mask = scene_dir / "mask" / f"{im_id:06d}_{i:06d}.png"
            mask_visib = scene_dir / "mask_visib" / f"{im_id:06d}_{i:06d}.png"
            objects.append(
                BopObject(
                    oid,
                    i,
                    R,
                    t * _MM,
                    mask_path=mask if mask.is_file() else None,
                    mask_visib_path=mask_visib if mask_visib.is_file() else None,
                    **extra,
                )
            )
        frames.append(
            BopFrame(
                scene_id,
                im_id,
                image_path,
                depths.get(im_id),
                K,
                w,
                h,
                depth_scale,
                tuple(objects),
                R_w2c,
                t_w2c,
            )
        )
    return frames


class BopDataset(Sequence[BopFrame]):
    """The frames of one split of a BOP dataset, ordered by (scene id, image id).

    **Arguments:**
    - `root`: the dataset folder (holding ``camera.json``, ``models/``, the splits).
    - `split`: a split folder name: ``test``, ``train_pbr``, ``val``, ``test_primesense`` …
    - `scenes`: restrict to these scene ids (default: every scene folder).
    - `models_dir`: where ``models_info.json`` lives; when present, every ``obj_id`` in
      ``scene_gt.json`` must be listed in it.

    Indexing returns a `BopFrame`; ``len()`` is the number of frames. All JSON files are read
    at construction; images only on demand.

    Rotations are taken as real annotation tools write them: LINEMOD-family ground truth is
    not orthonormal (|RᵀR − I| up to 9.4e-3, det up to 1.014 in LM-O). A matrix within
    ``ROTATION_NOISE_TOL`` (0.05) of a rotation, with a positive determinant, is replaced by the
    nearest rotation (SVD); the split's count is `rotations_corrected`, reported once by an
    `AnnotationNoiseWarning`. Anything else (a reflection, a matrix far from any rotation) raises
    a ``ValueError`` naming the file, the image id and the instance index.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str,
        scenes: Iterable[int] | None = None,
        models_dir: str = "models",
    ):
        self.root = require_dir(root, "BOP dataset folder")
        self.split = split
        split_dir = require_dir(self.root / split, f"split {split!r}")
        info_path = self.root / models_dir / "models_info.json"
        self.models = models_info(self.root, models_dir) if info_path.is_file() else None
        known = None if self.models is None else set(self.models)
        size = _camera_size(self.root)
        wanted = None if scenes is None else {int(s) for s in scenes}
        self.frames: list[BopFrame] = []
        errors: list[float] = []
        dirs = sorted(d for d in split_dir.iterdir() if d.is_dir() and d.name.isdigit())
        for d in dirs:
            if wanted is not None and int(d.name) not in wanted:
                continue
            self.frames.extend(_read_scene(d, size, known, errors))
        errors_ = np.asarray(errors)
        #: How many of the split's rotations (``cam_R_m2c`` and ``cam_R_w2c``) were not
        #: orthonormal as written and were replaced by the nearest rotation.
        self.rotations_corrected = int((errors_ > ROTATION_EXACT_TOL).sum())
        if self.rotations_corrected:
            warnings.warn(
                f"{split_dir}: {self.rotations_corrected} of {len(errors)} rotation matrices are "
                f"not orthonormal (|RᵀR - I| up to {errors_.max():.1e}, annotation noise below "
                f"{ROTATION_NOISE_TOL:g}); each was replaced by the nearest rotation (SVD)",
                AnnotationNoiseWarning,
                stacklevel=2,
            )
        if wanted is not None:
            missing = wanted - {int(d.name) for d in dirs}
            if missing:
                raise FileNotFoundError(f"{split_dir}: no scene folder for {sorted(missing)}")

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    @property
    def scene_ids(self) -> list[int]:
        return sorted({f.scene_id for f in self.frames})

    def calibrated_images(self, world_obj: int | None = None) -> list[CalibratedImage]:
        return [f.calibrated(world_obj) for f in self.frames]

    def box_annotations(self, indices: Iterable[int] | None = None, min_visib: float = 0.1):
        """The ground-truth visible boxes as `jaxell.data.scene.BoxAnnotation`s, for building a
        scene model: ``image`` is the frame's `CalibratedImage` name, ``object_id`` the
        instance's index in ``scene_gt`` (an instance id across the frames of a scene, as
        jaxell's synthetic scenes write them), ``category_id`` its ``obj_id``. Instances less
        visible than ``min_visib`` are skipped.
        """
        frames = self.frames if indices is None else [self.frames[i] for i in indices]
        out = []
        for f in frames:
            for o in f.objects:
                if o.bbox_visib is None or (o.visib_fract or 0.0) < min_visib:
                    continue
                out.append(
                    BoxAnnotation(f.name, o.gt_index, o.obj_id, tuple(o.bbox_visib.tolist()))
                )
        return out


def calibrated_images(scene_dir: str | os.PathLike, world_obj: int | None = None):
    """The frames of one BOP scene folder (``ROOT/SPLIT/SCENE``) as `CalibratedImage`s."""
    scene_dir = require_dir(scene_dir, "BOP scene folder")
    require_file(scene_dir / "scene_camera.json", "scene_camera.json")
    root = scene_dir.parent.parent
    ds = BopDataset(root, scene_dir.parent.name, scenes=[int(scene_dir.name)])
    return ds.calibrated_images(world_obj)


# ---------------------------------------------------------------------- writing


def _flat(a) -> list[float]:
    return [float(v) for v in np.asarray(a, np.float64).reshape(-1)]


def write_camera(root, K, width: int, height: int, depth_scale: float = 1.0) -> None:
    """``ROOT/camera.json``."""
    K = np.asarray(K, np.float64)
    write_json_atomic(
        Path(root) / "camera.json",
        {
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "depth_scale": float(depth_scale),
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "height": int(height),
            "width": int(width),
        },
    )


def diameter(points: np.ndarray, n_dirs: int = 100) -> float:
    """Largest distance between two of ``points (n, 3)`` (BOP's model diameter), exactly.

    A lower bound ``D0`` comes from the points extreme along ``n_dirs`` directions. A pair
    farther apart than ``D0`` has both ends farther than ``D0 − r_max`` from the centroid
    (``r_max`` the largest such distance), so only those points are compared pairwise.
    """
    points = np.asarray(points, np.float64)

    def brute(a, b):
        best = 0.0
        sb = np.sum(b * b, axis=1)
        for i in range(0, len(a), 1024):
            x = a[i : i + 1024]
            d2 = np.sum(x * x, axis=1)[:, None] + sb[None, :] - 2 * x @ b.T
            best = max(best, float(d2.max()))
        return best

    if len(points) <= 2048:
        return float(np.sqrt(max(brute(points, points), 0.0)))
    k = np.arange(n_dirs) + 0.5
    z = 1 - 2 * k / n_dirs
    r = np.sqrt(1 - z * z)
    phi = np.pi * (3 - np.sqrt(5)) * k
    u = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    proj = u @ points.T  # (n_dirs, n): reduce along contiguous rows
    cand = points[np.unique(np.concatenate([proj.argmax(1), proj.argmin(1)]))]
    d0 = np.sqrt(max(brute(cand, cand), 0.0))
    dist = np.linalg.norm(points - points.mean(0), axis=1)
    far = points[dist >= d0 - dist.max() - 1e-9 * d0]
    return float(np.sqrt(max(brute(far, far), d0 * d0)))


def write_models(root, models: dict[int, dict], models_dir: str = "models") -> None:
    """Write ``obj_XXXXXX.ply`` (binary) and ``models_info.json`` for each model.

    ``models[obj_id]`` holds ``points (n, 3)`` metres and optionally ``normals``, ``colors``.
    Files are in millimetres, as BOP's.
    """
    folder = Path(root) / models_dir
    info = {}
    for oid, m in sorted(models.items()):
        pts = np.asarray(m["points"], np.float64) / _MM
        write_ply(
            folder / f"obj_{oid:06d}.ply",
            pts,
            m.get("normals"),
            m.get("colors"),
            comments=(f"jaxell model {m.get('name', oid)}, mm",),
        )
        lo, hi = pts.min(0), pts.max(0)
        info[str(oid)] = {
            "diameter": diameter(pts),
            "min_x": float(lo[0]),
            "min_y": float(lo[1]),
            "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]),
            "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2]),
        }
    write_json_atomic(folder / "models_info.json", info)


def _mask_box(mask: np.ndarray) -> list[int]:
    """BOP ``(x, y, w, h)`` of a mask's extreme pixels (``w = x_max − x_min``)."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def _write_file(path: Path, data: bytes) -> None:
    """Write through a temporary file and a rename: a file is whole or absent after a crash of
    the process. No fsync (it cost more than the PNG encoding): the JSON files, written with
    `write_json_atomic`, are what marks an image as done.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _png(img: np.ndarray, level: int = 1) -> bytes:
    import cv2

    if img.ndim == 3:
        img = img[..., ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


class BopSceneWriter:
    """Writes one scene folder image by image, resumably.

    ``add`` writes the image files at once and the scene JSONs every ``flush_every`` images
    (and on ``flush``); an image counts as done (``done(im_id)``) once its entries are in the
    JSONs on disk, so an interrupted run is resumed by rewriting the images after the last flush.
    """

    def __init__(self, scene_dir, flush_every: int = 25):
        self.dir = Path(scene_dir)
        self.flush_every = flush_every
        self.camera, self.gt, self.info = {}, {}, {}
        paths = [self.dir / f for f in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")]
        if all(p.is_file() for p in paths):
            cam, gt, info = (read_json(p) for p in paths)
            common = set(cam) & set(gt) & set(info)
            self.camera = {k: cam[k] for k in common}
            self.gt = {k: gt[k] for k in common}
            self.info = {k: info[k] for k in common}
        self._pending = 0

    def done(self, im_id: int) -> bool:
        return str(im_id) in self.camera and (self.dir / "rgb" / f"{im_id:06d}.png").is_file()

    def add(
        self,
        im_id: int,
        rgb: np.ndarray,
        K: np.ndarray,
        objects: Sequence[dict],
        depth_mm: np.ndarray | None = None,
        depth_scale: float = 1.0,
        R_w2c: np.ndarray | None = None,
        t_w2c: np.ndarray | None = None,
        px_count_all: Sequence[int] | None = None,
    ) -> None:
        """Write image ``im_id``.

        ``objects[i]`` holds ``obj_id``, ``R (3, 3)``, ``t (3,)`` metres, ``mask`` and
        ``mask_visib`` (H, W) bool. ``px_count_all[i]`` is the object's full silhouette area
        in pixels including what falls outside the image (default: the in-image mask count).
        """
        name = f"{im_id:06d}"
        _write_file(self.dir / "rgb" / f"{name}.png", _png(rgb))
        if depth_mm is not None:
            raw = np.clip(np.round(depth_mm / depth_scale), 0, 65535).astype(np.uint16)
            _write_file(self.dir / "depth" / f"{name}.png", _png(raw))
        cam = {"cam_K": _flat(K), "depth_scale": float(depth_scale)}
        if R_w2c is not None:
            cam["cam_R_w2c"] = _flat(R_w2c)
            cam["cam_t_w2c"] = _flat(np.asarray(t_w2c) / _MM)
        gts, infos = [], []
        valid = None if depth_mm is None else depth_mm > 0
        for i, o in enumerate(objects):
            mask, vis = np.asarray(o["mask"], bool), np.asarray(o["mask_visib"], bool)
            _write_file(self.dir / "mask" / f"{name}_{i:06d}.png", _png(mask * np.uint8(255)))
            _write_file(self.dir / "mask_visib" / f"{name}_{i:06d}.png", _png(vis * np.uint8(255)))
            gts.append(
                {
                    "cam_R_m2c": _flat(o["R"]),
                    "cam_t_m2c": _flat(np.asarray(o["t"]) / _MM),
                    "obj_id": int(o["obj_id"]),
                }
            )
            n_all = int(mask.sum()) if px_count_all is None else int(px_count_all[i])
            n_vis = int(vis.sum())
            infos.append(
                {
                    "bbox_obj": o.get("bbox_obj_xywh", _mask_box(mask)),
                    "bbox_visib": _mask_box(vis),
                    "px_count_all": n_all,
                    "px_count_valid": int((mask & valid).sum()) if valid is not None else n_all,
                    "px_count_visib": n_vis,
                    "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
                }
            )
        self.camera[str(im_id)], self.gt[str(im_id)], self.info[str(im_id)] = cam, gts, infos
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        order = sorted(self.camera, key=int)
        for fname, table in (
            ("scene_camera.json", self.camera),
            ("scene_gt.json", self.gt),
            ("scene_gt_info.json", self.info),
        ):
            write_json_atomic(self.dir / fname, {k: table[k] for k in order})
        self._pending = 0
