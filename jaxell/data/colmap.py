"""COLMAP models (pycolmap 4.x): read calibrated images, undistort, run SfM on a folder of images.

COLMAP's image coordinates put the origin at the top-left *corner* of the top-left pixel
(the centre of that pixel is (0.5, 0.5)); jaxell's put it at that pixel's centre. So a COLMAP
principal point ``(cx, cy)`` becomes ``(cx − ½, cy − ½)`` here, and a point COLMAP projects
to ``u`` is at ``u − ½`` in jaxell. Poses are ``cam_from_world``, already world→camera.

jaxell's cameras are pinhole. Only undistorted camera models (``SIMPLE_PINHOLE``, ``PINHOLE``)
are read as they are. A real phone model is ``SIMPLE_RADIAL`` or ``OPENCV``, and dropping its
distortion is not an option (on a 4032×3024 model with k = −0.021 it takes the mean
reprojection error from 1.0 px to 6.0 px, 40 px at worst, and the ellipsoids and labels
inherit it): `undistort_model` resamples the images and rewrites the model as ``PINHOLE``
(``pycolmap.undistort_images``), so that the scene model, the labels, the training crops and
the queries (`undistort_image`) all live in the undistorted images. `run_sfm` with a distorted
``camera_model`` returns the undistorted model. `load_cameras` refuses a distorted model unless
told to drop the distortion (``ignore_distortion=True``).
"""

from __future__ import annotations

import os
import shutil
import struct
from pathlib import Path

import numpy as np

from jaxell.data._files import require_dir
from jaxell.data.types import CalibratedImage

__all__ = ["load_cameras", "run_sfm", "undistort_model", "undistort_image", "UNDISTORTED_MODELS"]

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
            "the model and its images (jaxell.data.colmap.undistort_model, or `python -m "
            "jaxell.data.colmap undistort`), or pass ignore_distortion=True to drop it"
        )
    if not camera.is_perspective():
        raise ValueError(f"{model_dir}: camera {camera.camera_id} ({name}) is not perspective")
    fx, fy = camera.focal_length_x, camera.focal_length_y
    cx, cy = camera.principal_point_x - 0.5, camera.principal_point_y - 0.5
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _workspace_images(model_dir: Path) -> Path | None:
    """The image folder of a COLMAP undistortion workspace (``WS/sparse`` with ``WS/images``
    and ``WS/stereo``, as `undistort_model` and ``colmap image_undistorter`` write it)."""
    ws = model_dir.parent
    if model_dir.name == "sparse" and (ws / "images").is_dir() and (ws / "stereo").is_dir():
        return ws / "images"
    return None


def load_cameras(
    model_dir: str | os.PathLike,
    ignore_distortion: bool = False,
    image_dir: str | os.PathLike | None = None,
) -> list[CalibratedImage]:
    """The registered images of a COLMAP model (binary or text), sorted by name.

    **Arguments:** `model_dir` holding ``cameras``, ``images`` (and ``points3D``) files;
    `ignore_distortion`: read distorted models by dropping their distortion (module docstring:
    prefer `undistort_model`); `image_dir`: where the images are, to fill in
    `CalibratedImage.path` (default: the ``images`` folder of an undistortion workspace, as
    `undistort_model` writes it, else no paths).
    """
    model_dir = require_dir(model_dir, "COLMAP model folder")
    if image_dir is None:
        image_dir = _workspace_images(model_dir)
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


def _undistort_options(max_image_size: int):
    import pycolmap

    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = int(max_image_size)
    return options


def undistort_model(
    model_dir: str | os.PathLike,
    image_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    max_image_size: int = -1,
    num_threads: int = 2,
) -> Path:
    """Undistort a COLMAP model and its registered images (``pycolmap.undistort_images``).

    Writes the workspace ``out_dir/images/`` (undistorted images, same names) and
    ``out_dir/sparse/`` (the model with ``PINHOLE`` cameras and undistorted 2D points, the
    same poses and 3D points); returns ``out_dir/sparse``, which `load_cameras` reads with
    image paths into ``out_dir/images``. The undistorted images keep every pixel of the
    originals (COLMAP's default: the image grows as far as needed, bounded by
    ``max_image_size`` pixels on the longest side if positive). Boxes for `build_scene_model`
    are drawn on the undistorted images; queries from the same camera go through
    `undistort_image`. The workspace is written in a temporary sibling folder and moved into
    place when complete. ``FileNotFoundError`` if a registered image is missing.
    """
    import pycolmap

    model_dir = require_dir(model_dir, "COLMAP model folder")
    image_dir = require_dir(image_dir, "image folder")
    if isinstance(max_image_size, bool) or not isinstance(max_image_size, int):
        raise ValueError(f"max_image_size must be an int, got {max_image_size!r}")
    rec = _read(model_dir)
    missing = [im.name for im in rec.images.values() if not (image_dir / im.name).is_file()]
    if missing:  # pycolmap skips them with a log line and writes a model without their images
        raise FileNotFoundError(
            f"{image_dir}: {len(missing)} image(s) of the model {model_dir} are missing, "
            f"e.g. {sorted(missing)[:3]}"
        )
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.with_name(f".{out_dir.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        pycolmap.undistort_images(
            tmp,
            model_dir,
            image_dir,
            undistort_options=_undistort_options(max_image_size),
            num_threads=num_threads,
        )
        if not (tmp / "sparse" / "cameras.bin").is_file():
            raise ValueError(f"{model_dir}: pycolmap.undistort_images wrote no model")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out_dir / "sparse"


def undistort_image(
    image: np.ndarray,
    model_dir: str | os.PathLike,
    camera_id: int | None = None,
    max_image_size: int = -1,
) -> tuple[np.ndarray, np.ndarray]:
    """A new image of one of the model's (distorted) cameras, undistorted as `undistort_model`
    undistorts the model's own images: a query taken with the phone that made the model.

    **Arguments:** `image (H, W, 3)` uint8 RGB of the camera's size; `model_dir` the
    *distorted* model; `camera_id` (default: the model's only camera); `max_image_size` as
    for `undistort_model`.

    **Returns:** ``(undistorted (H', W', 3) uint8, K (3, 3))``, ``K`` in jaxell's pixel
    convention (the camera of the undistorted model).
    """
    import pycolmap

    model_dir = require_dir(model_dir, "COLMAP model folder")
    rec = _read(model_dir)
    if camera_id is None:
        if len(rec.cameras) != 1:
            raise ValueError(
                f"{model_dir}: {len(rec.cameras)} cameras (ids {sorted(rec.cameras)}): pass "
                "camera_id"
            )
        camera_id = next(iter(rec.cameras))
    if camera_id not in rec.cameras:
        raise ValueError(f"{model_dir}: no camera {camera_id!r} (ids {sorted(rec.cameras)})")
    cam = rec.cameras[camera_id]
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.shape != (cam.height, cam.width, 3):
        raise ValueError(
            f"image must be uint8 RGB of the camera's size ({cam.height}, {cam.width}, 3), got "
            f"{image.dtype} {image.shape}"
        )
    bitmap = pycolmap.Bitmap.from_array(np.ascontiguousarray(image))
    out, ucam = pycolmap.undistort_image(_undistort_options(max_image_size), bitmap, cam)
    return np.asarray(out.to_array()), _intrinsics(ucam, model_dir, False)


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
    jaxell reads directly: right for rendered or already undistorted images. Real lenses need
    a distorted model (``SIMPLE_RADIAL``, COLMAP's default for a phone, or ``OPENCV``): the
    chosen reconstruction is then undistorted (`undistort_model`) into
    ``out_dir/undistorted/``, and the folder returned is its ``sparse`` model, whose
    `load_cameras` images are the undistorted ones. ``FileNotFoundError`` if the folder is
    missing; ``ValueError`` if no model could be built.
    """
    import pycolmap

    image_dir = require_dir(image_dir, "image folder")
    known = [m.name for m in pycolmap.CameraModelId.__members__.values() if m.name != "INVALID"]
    if camera_model not in known:
        raise ValueError(
            f"camera_model must be a COLMAP camera model {known}, got {camera_model!r}"
        )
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
    if camera_model not in UNDISTORTED_MODELS:
        return undistort_model(folder, image_dir, out_dir / "undistorted", num_threads=num_threads)
    return folder


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m jaxell.data.colmap", description="COLMAP models for jaxell."
    )
    sub = p.add_subparsers(dest="command", required=True)
    u = sub.add_parser("undistort", help="undistort a model and its images (PINHOLE model)")
    u.add_argument("--model", required=True, type=Path, help="the (distorted) COLMAP model")
    u.add_argument("--images", required=True, type=Path, help="the folder of its images")
    u.add_argument("--out", required=True, type=Path, help="the workspace to write")
    u.add_argument("--max-image-size", type=int, default=-1, help="longest side, px (-1: any)")
    args = p.parse_args(argv)
    if args.max_image_size == 0 or args.max_image_size < -1:
        p.error(f"--max-image-size must be -1 or positive, got {args.max_image_size}")
    try:
        sparse = undistort_model(args.model, args.images, args.out, args.max_image_size)
    except (FileNotFoundError, ValueError) as e:
        p.exit(2, f"{p.prog}: error: {e}\n")
    n = len(load_cameras(sparse))
    print(f"wrote {sparse} ({n} undistorted images in {sparse.parent / 'images'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
