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
from pathlib import Path

import numpy as np

from jaxell.data._files import require_dir
from jaxell.data.types import CalibratedImage

__all__ = ["load_cameras", "run_sfm", "UNDISTORTED_MODELS"]

UNDISTORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def _read(model_dir: Path):
    import pycolmap

    names = {p.name for p in model_dir.iterdir()}
    if not ({"cameras.bin", "images.bin"} <= names or {"cameras.txt", "images.txt"} <= names):
        raise FileNotFoundError(
            f"{model_dir}: not a COLMAP model (needs cameras.bin/images.bin or .txt files)"
        )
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
