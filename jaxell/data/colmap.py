"""COLMAP models (pycolmap 4.x): read calibrated images, and run SfM on a folder of images.

COLMAP's image coordinates put the origin at the top-left *corner* of the top-left pixel
(the centre of that pixel is (0.5, 0.5)); jaxell's put it at that pixel's centre. So a COLMAP
principal point ``(cx, cy)`` becomes ``(cx − ½, cy − ½)`` here, and a point COLMAP projects
to ``u`` is at ``u − ½`` in jaxell. Poses are ``cam_from_world``, already world→camera.
Only undistorted camera models (``SIMPLE_PINHOLE``, ``PINHOLE``) are read as they are; a model
with distortion raises unless ``ignore_distortion=True`` (its distortion is then dropped).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from jaxell.data._files import require_dir
from jaxell.data.types import CalibratedImage

__all__ = ["load_cameras", "run_sfm", "UNDISTORTED_MODELS"]

UNDISTORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


class _Cursor:
    """Bounds-checked little-endian reads over a file's bytes."""

    def __init__(self, path: Path):
        self.path, self.data, self.pos = path, path.read_bytes(), 0

    def take(self, fmt: str, what: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise ValueError(
                f"{self.path}: truncated at byte {self.pos} (reading {what}, file has "
                f"{len(self.data)} bytes)"
            )
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, n: int, size: int, what: str):
        if n < 0 or self.pos + n * size > len(self.data):
            raise ValueError(
                f"{self.path}: {what}: {n} entries of {size} bytes do not fit in the "
                f"{len(self.data) - self.pos} bytes left at byte {self.pos} (truncated?)"
            )
        self.pos += n * size

    def name(self, what: str):
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise ValueError(f"{self.path}: unterminated name in {what} at byte {self.pos}")
        self.pos = end + 1

    def done(self):
        if self.pos != len(self.data):
            raise ValueError(
                f"{self.path}: {len(self.data) - self.pos} unexpected bytes after byte {self.pos}"
            )


def _num_params() -> dict[int, int]:
    import pycolmap

    out = {}
    for m in pycolmap.CameraModelId.__members__.values():
        if m.name != "INVALID":
            out[int(m)] = len(pycolmap.Camera.create_from_model_id(1, m, 1.0, 1, 1).params)
    return out


def _check_binary(model_dir: Path) -> None:
    """Walk COLMAP's binary files (formats of COLMAP 3.x/4.x) before pycolmap reads them.

    pycolmap's reader trusts the counts in the files: a truncated or damaged file can make it
    loop forever or allocate without bound (a name read past the end of ``images.bin`` grew
    to 15 GB here). This walk checks that every count fits in the bytes present.
    """
    pose = 7 * 8  # quaternion + translation, doubles
    path = model_dir / "rigs.bin"
    if path.is_file():
        c = _Cursor(path)
        for i in range(c.take("Q", "the number of rigs")[0]):
            _, n = c.take("II", f"rig {i}")
            if n > 0:
                c.take("iI", f"rig {i} reference sensor")
            for j in range(max(n - 1, 0)):
                c.take("iI", f"rig {i} sensor {j}")
                if c.take("B", f"rig {i} sensor {j}")[0]:
                    c.skip(1, pose, f"rig {i} sensor {j} pose")
        c.done()
    c = _Cursor(model_dir / "cameras.bin")
    params = _num_params()
    for i in range(c.take("Q", "the number of cameras")[0]):
        _, model, _, _ = c.take("IiQQ", f"camera {i}")
        if model not in params:
            raise ValueError(f"{c.path}: camera {i} has unknown model id {model}")
        c.skip(params[model], 8, f"camera {i} parameters")
    c.done()
    path = model_dir / "frames.bin"
    if path.is_file():
        c = _Cursor(path)
        for i in range(c.take("Q", "the number of frames")[0]):
            c.take("II", f"frame {i}")
            c.skip(1, pose, f"frame {i} pose")
            c.skip(c.take("I", f"frame {i}")[0], 16, f"frame {i} data ids")
        c.done()
    c = _Cursor(model_dir / "images.bin")
    for i in range(c.take("Q", "the number of images")[0]):
        c.take("I", f"image {i} id")
        c.skip(1, pose + 4, f"image {i} pose")
        c.name(f"image {i}")
        c.skip(c.take("Q", f"image {i}")[0], 24, f"image {i} 2D points")
    c.done()
    path = model_dir / "points3D.bin"
    if path.is_file():
        c = _Cursor(path)
        for i in range(c.take("Q", "the number of 3D points")[0]):
            c.skip(1, 8 + 24 + 3 + 8, f"point {i}")
            c.skip(c.take("Q", f"point {i}")[0], 8, f"point {i} track")
        c.done()


def _read(model_dir: Path):
    import pycolmap

    names = {p.name for p in model_dir.iterdir()}
    if not ({"cameras.bin", "images.bin"} <= names or {"cameras.txt", "images.txt"} <= names):
        raise FileNotFoundError(
            f"{model_dir}: not a COLMAP model (needs cameras.bin/images.bin or .txt files)"
        )
    if {"cameras.bin", "images.bin"} <= names:
        _check_binary(model_dir)
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with C++ messages
        raise ValueError(f"{model_dir}: cannot read the COLMAP model: {e}") from None


def _intrinsics(camera, model_dir: Path, ignore_distortion: bool) -> np.ndarray:
    name = camera.model.name
    if name not in UNDISTORTED_MODELS and not ignore_distortion:
        raise ValueError(
            f"{model_dir}: camera {camera.camera_id} uses the distorted model {name}; undistort "
            "the images (pycolmap.undistort_images) or pass ignore_distortion=True"
        )
    if not camera.is_perspective():
        raise ValueError(f"{model_dir}: camera {camera.camera_id} ({name}) is not perspective")
    fx, fy = camera.focal_length_x, camera.focal_length_y
    cx, cy = camera.principal_point_x - 0.5, camera.principal_point_y - 0.5
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def load_cameras(
    model_dir: str | os.PathLike,
    ignore_distortion: bool = False,
    image_dir: str | os.PathLike | None = None,
) -> list[CalibratedImage]:
    """The registered images of a COLMAP model (binary or text), sorted by name.

    **Arguments:** `model_dir` holding ``cameras``, ``images`` (and ``points3D``) files;
    `ignore_distortion`: read distorted models by dropping their distortion; `image_dir`:
    where the images are, to fill in `CalibratedImage.path`.
    """
    model_dir = require_dir(model_dir, "COLMAP model folder")
    rec = _read(model_dir)
    out = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        K = _intrinsics(cam, model_dir, ignore_distortion)
        T = image.cam_from_world()
        path = None if image_dir is None else Path(image_dir) / image.name
        try:
            out.append(
                CalibratedImage(
                    image.name,
                    K,
                    np.asarray(T.rotation.matrix()),
                    np.asarray(T.translation),
                    cam.width,
                    cam.height,
                    path,
                )
            )
        except ValueError as e:  # e.g. a zero focal length read from a damaged file
            raise ValueError(f"{model_dir}: camera {image.camera_id}: {e}") from None
    return sorted(out, key=lambda im: im.name)


def run_sfm(
    image_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    camera_model: str = "PINHOLE",
    single_camera: bool = True,
    num_threads: int = 2,
    min_model_size: int = 3,
) -> Path:
    """Structure from motion on the CPU: SIFT features, exhaustive matching, incremental mapping.

    Writes ``out_dir/database.db`` and the reconstructions ``out_dir/sparse/<k>/``; returns the
    folder of the one with the most registered images (read it with `load_cameras`).
    ``camera_model`` ``PINHOLE`` (default) or ``SIMPLE_PINHOLE`` gives undistorted cameras that
    jaxell reads directly. ``FileNotFoundError`` if the folder is missing; ``ValueError`` if no
    model could be built.
    """
    import pycolmap

    image_dir = require_dir(image_dir, "image folder")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    database = out_dir / "database.db"
    if database.exists():
        database.unlink()  # a stale database would mix features from another run
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.use_gpu = False
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO
    pycolmap.extract_features(
        database,
        image_dir,
        camera_mode=mode,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.min_model_size = min_model_size
    sparse = out_dir / "sparse"
    sparse.mkdir(exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, sparse, options=options)
    if not models:
        raise ValueError(f"{image_dir}: SfM registered no images (too few matches?)")
    best = max(models, key=lambda k: models[k].num_reg_images())
    folder = sparse / str(best)
    if not folder.is_dir():  # older pycolmap versions leave writing to the caller
        folder.mkdir(parents=True)
        models[best].write(folder)
    return folder
