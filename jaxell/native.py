"""Build and load jaxell's native CPU kernels (``csrc/``, C++ called through XLA's FFI).

One library holds every kernel: the P3P RANSAC's (``jaxell.pose.native`` binds them) and the
regressor's float32 3×3 convolution (bound here, ``conv3x3_fwd_native``,
``conv3x3_wgrad_native``; ``jaxell.nn.model`` differentiates it, ``ModelConfig(conv="native")``).
This module sits below ``jaxell.pose`` and ``jaxell.nn`` (DESIGN.md's layers): both use it.

The library is compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``;
a few seconds, once) against the FFI headers jaxlib ships (``jax.ffi.include_dir()``), for
this CPU (``-march=native``), keyed by the sources, jaxlib's version, the compiler and the
CPU's flags, and written atomically: next to the persistent compilation cache when
``jaxell.cache`` turned it on (``~/.cache/jaxell/jax-native`` for the CLIs and experiments), else
in a private folder of the temporary directory (``/tmp/jaxell-native-<uid>``). Where there is
no compiler, the build fails or the backend is not the CPU, ``available()`` is False and the
callers use their JAX functions; ``JAXELL_NATIVE=off`` forces that.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "available",
    "unavailable_reason",
    "build",
    "library",
    "ffi_target",
    "NativeBuildError",
    "conv3x3_fwd_native",
    "conv3x3_wgrad_native",
    "conv3x3_lanes",
]

_CSRC = Path(__file__).parent / "csrc"
_SOURCES = tuple(_CSRC / f for f in ("p3p.cc", "score.cc", "sets.cc", "conv.cc"))
_HEADERS = (_CSRC / "parallel.h",)
#: FFI target name → the library's symbol, per kernel and dtype.
_SYMBOLS = {
    f"jaxell_{kernel}_{suffix.lower()}": f"Jaxell{symbol}{suffix}"
    for kernel, symbol in (
        ("p3p", "P3P"),
        ("pair_iou", "PairIou"),
        ("greedy", "Greedy"),
        ("prescore", "Prescore"),
    )
    for suffix in ("F32", "F64")
} | {  # the regressor's convolution (jaxell.nn.model, conv="native"): float32 only
    "jaxell_conv3x3_fwd_f32": "JaxellConv3x3FwdF32",
    "jaxell_conv3x3_wgrad_f32": "JaxellConv3x3WgradF32",
}
# -fno-fast-math: the kernels test for NaN and inf; a compiler whose default is a fast model
# (e.g. icpx) must not assume them away.
_FLAGS = ["-O3", "-march=native", "-fno-fast-math", "-fno-math-errno", "-std=c++17", "-fPIC"]


class NativeBuildError(RuntimeError):
    """The native kernels could not be compiled or loaded (the message says why)."""


def _compiler() -> str | None:
    cxx = os.environ.get("CXX") or "c++"
    return shutil.which(cxx) or shutil.which("g++") or shutil.which("clang++")


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _build_dir() -> Path:
    """Next to JAX's persistent compilation cache when it is on (``jaxell.cache``: the CLIs
    and experiments), else a folder of this user's in the temporary directory (the library
    does not write to a user's home unasked)."""
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        return Path(cache).with_name(Path(cache).name + "-native")
    return Path(tempfile.gettempdir()) / f"jaxell-native-{os.getuid()}"


def _private(folder: Path) -> Path:
    """``folder`` exists, is a real directory (not a symbolic link) and only its owner, this
    user, can write to it: the library loads and runs what it finds there. Returns it."""
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        st = folder.lstat()
    except OSError as e:
        raise NativeBuildError(f"cannot create {folder}: {e}") from e
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        raise NativeBuildError(
            f"{folder} is not private to this user (a directory owned by uid {os.getuid()}, "
            f"writable by it only; found owner uid {st.st_uid}, mode {stat.filemode(st.st_mode)})"
            f": refusing to load a library from it"
        )
    return folder


def build(folder: str | os.PathLike | None = None) -> Path:
    """Compile ``csrc/*.cc`` into one library (unless already built for these sources,
    jaxlib, compiler and CPU) and return its path. ``NativeBuildError`` if it cannot."""
    import jaxlib

    cxx = _compiler()
    if cxx is None:
        raise NativeBuildError("no C++ compiler found ($CXX, c++, g++, clang++)")
    try:
        version = subprocess.run(
            [cxx, "--version"], capture_output=True, text=True, timeout=30
        ).stdout
    except (OSError, subprocess.SubprocessError) as e:
        raise NativeBuildError(f"{cxx} --version failed: {e}") from e
    key = hashlib.sha256()
    parts = [p.read_bytes() for p in _SOURCES + _HEADERS]
    parts += [jaxlib.__version__.encode(), version.encode(), _cpu_flags().encode()]
    for part in parts + [" ".join(_FLAGS).encode()]:
        key.update(part)
        key.update(b"\0")
    out_dir = Path(folder) if folder is not None else _build_dir()
    _private(out_dir)
    lib = out_dir / f"jaxell_pose_{key.hexdigest()[:16]}.so"
    if lib.exists():
        return lib
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    include = f"-I{jax.ffi.include_dir()}"
    objects = [f"{tmp[:-3]}.{src.stem}.o" for src in _SOURCES]
    # One compiler per source, concurrently (the FFI headers dominate: ~4 s each), then link.
    compiles = [
        [cxx, *_FLAGS, "-c", include, str(src), "-o", obj]
        for src, obj in zip(_SOURCES, objects, strict=True)
    ]
    link = [cxx, "-shared", "-fPIC", *objects, "-o", tmp]
    procs = []
    try:
        procs += [subprocess.Popen(c, stderr=subprocess.PIPE, text=True) for c in compiles]
        results = [
            (c, p.communicate(timeout=300)[1], p.returncode)
            for c, p in zip(compiles, procs, strict=True)
        ]
        done = subprocess.run(link, capture_output=True, text=True, timeout=300)
        results.append((link, done.stderr, done.returncode))
        for cmd, stderr, code in results:
            if code != 0:
                errors = [ln for ln in stderr.splitlines() if "error" in ln] or [stderr]
                raise NativeBuildError(f"{' '.join(cmd)} failed:\n" + "\n".join(errors)[:2000])
        os.replace(tmp, lib)  # atomic: a concurrent build or reader sees all or nothing
    except subprocess.TimeoutExpired as e:
        raise NativeBuildError(f"{' '.join(e.cmd)} took over 300 s") from e
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for path in [tmp, *objects]:
            if os.path.exists(path):
                os.unlink(path)
    return lib


_LOCK = threading.Lock()


def _load() -> str:
    """Build, load and register the kernels once per process; '' if that worked, else why."""
    with _LOCK:
        if _STATE:
            return _STATE[0]
        why = _load_once()
        _STATE.append(why)
        return why


_STATE: list = []  # the outcome of _load_once, once


def _load_once() -> str:
    if os.environ.get("JAXELL_NATIVE", "").strip().lower() in {"0", "off", "false", "no"}:
        return "JAXELL_NATIVE is off"
    if jax.default_backend() != "cpu":
        return f"the native kernels are for the CPU; the default backend is {jax.default_backend()}"
    try:
        lib = ctypes.cdll.LoadLibrary(str(build()))
        for target, symbol in _SYMBOLS.items():
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), "cpu")
    except (NativeBuildError, OSError, AttributeError, ValueError, RuntimeError) as e:
        return f"{type(e).__name__}: {e}"
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.jaxell_sets_total.argtypes = [ptr, i64]
    lib.jaxell_sets_total.restype = i64
    lib.jaxell_sets_decode.argtypes = [ptr, i64, ptr, i64, ptr, i64, i64, ptr, ptr]
    lib.jaxell_sets_decode.restype = i64
    lib.jaxell_conv3x3_lanes.restype = i64
    _LIB.append(lib)
    return ""


_LIB: list = []  # the loaded library, once _load() succeeded


def unavailable_reason() -> str:
    """Why the native kernels cannot be used ('' when they can; builds them on first call)."""
    return _load()


def available() -> bool:
    """Whether the native kernels are built and registered (building them on first call)."""
    return not _load()


def ffi_target(kernel: str, dtype) -> str:
    """The FFI target name of ``kernel`` for ``dtype`` (float32 or float64), building and
    registering the library first; ``NativeBuildError`` if it cannot be."""
    why = _load()
    if why:
        raise NativeBuildError(why)
    if np.dtype(dtype) not in (np.float32, np.float64):
        raise ValueError(f"the native {kernel} kernel takes float32 or float64, got {dtype}")
    return f"jaxell_{kernel}_f{np.dtype(dtype).itemsize * 8}"


def library():
    """The loaded library (``ctypes``), building it first; ``NativeBuildError`` if it cannot
    be (for the kernels called through ``ctypes``, not XLA)."""
    why = _load()
    if why:
        raise NativeBuildError(why)
    return _LIB[0]


def conv3x3_lanes() -> int:
    """The vector width (float32 lanes: 16 with AVX-512, 8 otherwise) that the output
    channels of ``conv3x3_fwd_native`` and ``conv3x3_wgrad_native`` must be a multiple of.
    Raises ``NativeBuildError`` if the kernels are not available."""
    return int(library().jaxell_conv3x3_lanes())


def conv3x3_fwd_native(xp, k, bias=None, *, serial: bool = False):
    """3×3 convolution of an already padded input, one native call (``csrc/conv.cc``):
    ``xp (B, H + 2, W + 2, C)``, ``k (3, 3, C, O)``, ``bias (O,)`` (default 0) float32 →
    ``y (B, H, W, O)``, ``y[b, h, w, o] = bias[o] + Σ xp[b, h + i, w + j, c] k[i, j, c, o]``.
    ``O`` a multiple of ``conv3x3_lanes()``. ``serial``: on the calling thread only (else
    spread over XLA's intra-op pool). Inside ``jit``; no ``vmap``, no gradient
    (``jaxell.nn.model`` gives it one)."""
    B, Hp, Wp, _ = xp.shape
    O = k.shape[3]
    bias = jnp.zeros((O,), jnp.float32) if bias is None else bias
    out = jax.ShapeDtypeStruct((B, Hp - 2, Wp - 2, O), jnp.float32)
    return jax.ffi.ffi_call(ffi_target("conv3x3_fwd", jnp.float32), out)(xp, k, bias, serial=serial)


def conv3x3_wgrad_native(xp, g, *, serial: bool = False):
    """The kernel gradient of ``conv3x3_fwd_native``: ``dk (3, 3, C, O) = Σ_{b, h, w}
    xp[b, h + i, w + j, c] g[b, h, w, o]`` from ``xp (B, H + 2, W + 2, C)`` and ``g (B, H, W,
    O)`` float32, one native call (``serial`` as ``conv3x3_fwd_native``)."""
    out = jax.ShapeDtypeStruct((3, 3, xp.shape[3], g.shape[3]), jnp.float32)
    return jax.ffi.ffi_call(ffi_target("conv3x3_wgrad", jnp.float32), out)(xp, g, serial=serial)
