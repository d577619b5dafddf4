"""Reading the files of a dataset with errors that name the file and the key or line.

Every reader of ``jaxell.data`` goes through these helpers, so that a missing file, malformed
JSON, a missing key or a value of the wrong shape is reported the same way: a
``FileNotFoundError`` or ``ValueError`` whose message starts with the path and names the key
(``objects[3].ellipsoid.R``) or the line.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def require_file(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` as a ``Path``; ``FileNotFoundError`` naming it (and ``what`` it is) if absent."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    return path


def require_dir(path: str | os.PathLike, what: str = "directory") -> Path:
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: {what} not found")
    return path


def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Parse a JSON file; malformed JSON raises ``ValueError`` naming the file, line and column."""
    path = require_file(path, what)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text (byte {e.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(
            f"{path}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}"
        ) from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply") from None


def key_path(*parts: str | int) -> str:
    """``key_path("objects", 3, "ellipsoid")`` → ``"objects[3].ellipsoid"``."""
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out


def get(obj: Any, key: str | int, path: Path, where: str, kind: type | tuple = object) -> Any:
    """``obj[key]``, with a ``ValueError`` naming ``path`` and the key if missing or mistyped."""
    name = key_path(where, key) if where else key_path(key)
    if isinstance(key, int):
        if not isinstance(obj, list) or not -len(obj) <= key < len(obj):
            raise ValueError(f"{path}: missing entry {name}")
        value = obj[key]
    else:
        if not isinstance(obj, dict):
            raise ValueError(f"{path}: {where or 'the top level'} must be an object (a dict)")
        if key not in obj:
            raise ValueError(f"{path}: missing key {name}")
        value = obj[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    numeric = int in kinds or float in kinds
    if not isinstance(value, kind) or (numeric and isinstance(value, bool)):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ValueError(f"{path}: {name} must be {names}, got {type(value).__name__}")
    return value


def _bad_leaf(value: Any, where: str = "") -> tuple[str, Any] | None:
    """The first entry of a nested list that is not a JSON number (``(index, value)``)."""
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            bad = _bad_leaf(v, f"{where}[{i}]")
            if bad is not None:
                return bad
        return None
    if isinstance(value, np.ndarray):
        return None if value.dtype.kind in "iuf" else (where, value.dtype)
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        return where, value
    return None


def as_array(
    value: Any,
    shape: tuple[int, ...],
    path: Path,
    name: str,
    dtype=np.float64,
    integer: bool = False,
):
    """``value`` as a finite array of ``shape`` (a flat list of the right size is reshaped).

    The one strict number reader of every format: entries must be JSON numbers (nested lists
    of ints and floats); strings, booleans and ``null`` are refused, never coerced (NumPy
    would read ``"1234"`` as ``[1, 2, 3, 4]`` and ``true`` as 1). With ``integer=True`` every
    entry must be integral and the array is int64.
    """
    bad = _bad_leaf(value)
    if bad is not None:
        at = f" at {bad[0]}" if bad[0] else ""
        raise ValueError(f"{path}: {name} must be numbers with shape {shape}; found {bad[1]!r}{at}")
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{path}: {name} must be numeric with shape {shape}") from None
    if a.shape != shape:
        if a.size == int(np.prod(shape)) and a.ndim == 1:
            a = a.reshape(shape)
        else:
            raise ValueError(f"{path}: {name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: {name} has non-finite values: {a.tolist()}")
    if integer:
        if not np.all(a == np.round(a)) or not np.all(np.abs(a) < 2**63):
            raise ValueError(f"{path}: {name} must be integers, got {a.tolist()}")
        return a.astype(np.int64)
    return a.astype(dtype)


def as_number(
    value: Any,
    path: Path,
    name: str,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> float:
    """A finite JSON number (not a string or boolean) within ``[lo, hi]`` (``(lo, hi]`` with
    ``lo_open``); ``ValueError`` naming ``path`` and ``name`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{path}: {name} must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:
        raise ValueError(f"{path}: {name} is too large: {value!r}") from None
    below = lo is not None and (v <= lo if lo_open else v < lo)
    if not np.isfinite(v) or below or (hi is not None and v > hi):
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        interval = f"{'(' if lo_open or lo is None else '['}{lo_s}, {hi_s}]"
        raise ValueError(f"{path}: {name} must be a finite number in {interval}, got {value!r}")
    return v


def as_int(value: Any, path: Path, name: str, key: bool = False, lo: int | None = None) -> int:
    """An integer: a JSON integer (or an integral float such as ``3.0``), at least ``lo``.

    Strings are accepted only for ``key=True``: JSON object keys are strings, and BOP keys its
    tables by image id (``"0"``, ``"12"``). ``true``, ``1.7`` and ``"3"`` as a value are refused.
    """
    out = None
    if isinstance(value, bool):
        pass
    elif isinstance(value, int):
        out = value
    elif isinstance(value, float) and value.is_integer():
        out = int(value)
    elif key and isinstance(value, str) and value.strip().lstrip("-").isdigit():
        out = int(value)
    if out is None:
        raise ValueError(f"{path}: {name} must be an integer, got {value!r}")
    if lo is not None and out < lo:
        raise ValueError(f"{path}: {name} must be an integer >= {lo}, got {value!r}")
    return out


def intrinsics(K: np.ndarray, path: Path, name: str) -> np.ndarray:
    """``K`` if it is ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy > 0 (what
    `CalibratedImage` requires), checked when the file is read rather than when it is used."""
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
        raise ValueError(
            f"{path}: {name} must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
            f"got {K.tolist()}"
        )
    return K


class AnnotationNoiseWarning(UserWarning):
    """A dataset's annotations needed correcting (e.g. rotations that are not orthonormal)."""


#: Largest |RᵀR − I| accepted as annotation noise and corrected by `as_rotation`. Real LINEMOD-
#: Occluded ground truth reaches 9.4e-3 (det 1.0137, scene 2: 348 of 1517 matrices above 1e-3);
#: 0.05 leaves a 5× margin, while a reflection, a shear or a scale error above ~2.5 % is refused.
ROTATION_NOISE_TOL = 0.05
#: Below this |RᵀR − I| a matrix is a rotation as written (float32 and 8-digit text give ≲ 1e-7).
ROTATION_EXACT_TOL = 1e-6


def as_rotation(
    value: Any, path: Path, name: str, tol: float = ROTATION_NOISE_TOL
) -> tuple[np.ndarray, float]:
    """``value`` (9 numbers or 3×3) as the nearest rotation, and its error |RᵀR − I| (max entry).

    A matrix within ``tol`` of a rotation with a positive determinant is orthonormalised by SVD
    (the polar factor ``U Vᵀ``, the rotation nearest in the Frobenius norm); anything else
    raises a ``ValueError`` naming ``path`` and ``name`` with the error and the determinant.
    Callers count the returned errors above `ROTATION_EXACT_TOL` to report the corrections.
    """
    R = as_array(value, (3, 3), path, name)
    with np.errstate(over="ignore", invalid="ignore"):
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        det = float(np.linalg.det(R))
    if not (err <= tol and det > 0):
        raise ValueError(
            f"{path}: {name} is not a rotation matrix (|RᵀR - I| = {err:.1e}, det = {det:.4f}; "
            f"annotation noise up to |RᵀR - I| = {tol:g} with det > 0 is corrected)"
        )
    u, _, vt = np.linalg.svd(R)
    return u @ vt, err


def read_image(path: str | os.PathLike, flags: int | None = None) -> np.ndarray:
    """Decode an image with OpenCV (``IMREAD_UNCHANGED`` by default), RGB order for colour.

    **Returns:** ``(H, W)`` or ``(H, W, 3)`` array of the file's dtype (uint8 or uint16).
    ``FileNotFoundError`` if absent, ``ValueError`` naming the file if it cannot be decoded.
    """
    import cv2

    path = require_file(path, "image")
    data = np.frombuffer(path.read_bytes(), dtype=np.uint8)
    img = None
    if data.size:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED if flags is None else flags)
    if img is None:
        raise ValueError(f"{path}: cannot decode image (truncated, corrupted or not an image)")
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., [2, 1, 0, 3]]
    return np.ascontiguousarray(img)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An image as ``(H, W, 3)`` uint8 RGB: grey is repeated to three channels, alpha dropped.

    What the regressor's crops are made of. ``ValueError`` naming the file if it is not 8-bit.
    """
    img = read_image(path)
    if img.dtype != np.uint8:
        raise ValueError(f"{path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, -1)
    return img[..., :3]
