"""Native XLA:CPU kernels of the P3P RANSAC (and the regressor's convolution), called through
XLA's FFI (``jax.ffi``).

Four of ``jaxell.pose``'s functions written again in C++ (``csrc/``), the same algorithms with
the same validity rules, each called from inside the jitted RANSAC program as one custom call:

- ``p3p_native``: ``jaxell.pose.p3p`` (``csrc/p3p.cc``);
- ``prescore_native``: the Bhattacharyya pre-score of every pose (``ransac._prescore``);
- ``pair_iou_native``: the exact IoU (``geometry.ellipse_iou``) of each candidate pair of the
  best poses (``ransac._similarity_iou``);
- ``greedy_native``: the one-to-one matching (``ransac._greedy``).

The same library holds the regressor's float32 3×3 convolution (``csrc/conv.cc``:
``conv3x3_fwd_native``, ``conv3x3_wgrad_native``), which ``jaxell.nn.model`` differentiates
and uses with ``ModelConfig(conv="native")`` (``"auto"`` on a CPU); ``tests/nn/
test_native_conv.py`` checks it against XLA's convolution in float64. It lives here because
this module builds the library; the build would move to a ``jaxell.native`` of its own if more
kernels outside ``jaxell.pose`` join.

Why: at the RANSAC's sizes (≤ 1024 minimal sets, 16 poses re-scored, ≤ 20 detections)
XLA:CPU spends its time launching and synchronising small fused loops (262 for the P3P solver
alone), not computing; each native kernel is one loop (the pre-score's vectorised over blocks
of poses). ``python -m benchmarks.ransac`` times both paths in one run; the answers agree to
rounding (``tests/pose/test_native.py``). The JAX functions stay the reference, the path on
GPUs and what gradients go through.

The library is compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``;
a few seconds, once) against the FFI headers jaxlib ships (``jax.ffi.include_dir()``), for
this CPU (``-march=native``), keyed by the sources, jaxlib's version, the compiler and the
CPU's flags, and written atomically: next to the persistent compilation cache when
``jaxell.cache`` turned it on (``~/.cache/jaxell/jax-native`` for the CLIs and experiments), else
in a private folder of the temporary directory (``/tmp/jaxell-native-<uid>``). Where there is
no compiler, the build fails or the backend is not the CPU, ``available()`` is False and
``localize`` uses the JAX functions (``LocalizeConfig(kernels="auto")``); ``JAXELL_NATIVE=off``
forces that.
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
    "p3p_native",
    "pair_iou_native",
    "greedy_native",
    "prescore_native",
    "minimal_sets",
    "conv3x3_fwd_native",
    "conv3x3_wgrad_native",
    "conv3x3_lanes",
    "build",
    "NativeBuildError",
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


def _target(kernel: str, dtype) -> str:
    why = _load()
    if why:
        raise NativeBuildError(why)
    if np.dtype(dtype) not in (np.float32, np.float64):
        raise ValueError(f"the native {kernel} kernel takes float32 or float64, got {dtype}")
    return f"jaxell_{kernel}_f{np.dtype(dtype).itemsize * 8}"


def p3p_native(bearings, points, *, n_cubic: int | None = None, n_refine: int | None = None):
    """``jaxell.pose.p3p`` as one native call: the same ``(R (..., 4, 3, 3), t (..., 4, 3),
    valid (..., 4))`` from ``bearings (..., 3, 3)``, ``points (..., 3, 3)`` (float32 or float64;
    batch shapes must be equal). Works inside ``jit`` and ``vmap``; not differentiable. Raises
    ``NativeBuildError`` if the kernel is not available (``available()``). Inputs are not
    validated (``p3p`` does that for concrete arrays)."""
    bearings, points = jnp.asarray(bearings), jnp.asarray(points)
    dtype = jnp.result_type(bearings, points)
    if bearings.shape != points.shape or bearings.shape[-2:] != (3, 3):
        raise ValueError(
            f"bearings {bearings.shape} and points {points.shape} must both be (..., 3, 3)"
        )
    if n_cubic is None:
        n_cubic = 5 if dtype == jnp.float64 else 4
    batch = bearings.shape[:-2]
    out = (
        jax.ShapeDtypeStruct(batch + (4, 3, 3), dtype),
        jax.ShapeDtypeStruct(batch + (4, 3), dtype),
        jax.ShapeDtypeStruct(batch + (4,), jnp.bool_),
    )
    call = jax.ffi.ffi_call(_target("p3p", dtype), out, vmap_method="broadcast_all")
    return call(
        bearings.astype(dtype),
        points.astype(dtype),
        n_cubic=np.int64(n_cubic),
        n_refine=np.int64(2 if n_refine is None else n_refine),
    )


def pair_iou_native(proj, vis, E, cand, pair_ok):
    """Exact IoU ``(P, D, M)`` of each pose's projection of each candidate with its ellipse:
    ``iou[p, d, m] = ellipse_iou(proj[p, cand[d, m]], E[d, m])`` where ``pair_ok[d, m]`` and
    ``vis[p, cand[d, m]]``, else 0. ``proj``: an ``Ellipse`` of ``(P, O)``; ``vis (P, O)``;
    ``E``: an ``Ellipse`` of ``(D, M)``; ``cand (D, M)`` int32 object indices; ``pair_ok
    (D, M)``. The pairs whose tight boxes are disjoint are skipped (their IoU is 0). One native
    call (``csrc/score.cc``), inside ``jit``; no ``vmap``, no gradient."""
    proj = jax.tree.map(jnp.asarray, proj)
    dtype = proj.center.dtype
    P, D, M = vis.shape[0], cand.shape[0], cand.shape[1]
    call = jax.ffi.ffi_call(_target("pair_iou", dtype), jax.ShapeDtypeStruct((P, D, M), dtype))
    return call(
        proj.center, proj.axes, proj.angle, vis, E.center.astype(dtype), E.axes.astype(dtype),
        E.angle.astype(dtype), cand.astype(jnp.int32), pair_ok,
    )  # fmt: skip


def greedy_native(sim, cand, valid):
    """``ransac._greedy`` as one native call: the one-to-one matching of ``sim (P, D, M)``
    (the globally best remaining pair first, each detection and object at most once) over
    ``cand (D, M)`` objects where ``valid (D, M)``; returns ``assign (P, D)`` int32 (−1: none)
    and ``matched (P, D)``."""
    sim = jnp.asarray(sim)
    P, D, M = sim.shape
    out = (jax.ShapeDtypeStruct((P, D), jnp.int32), jax.ShapeDtypeStruct((P, D), sim.dtype))
    call = jax.ffi.ffi_call(_target("greedy", sim.dtype), out)
    return call(sim, cand.astype(jnp.int32), valid)


def prescore_native(R, t, ok, minimal, q, K, E, det_ok, cand, cand_ok):
    """``ransac._prescore`` as one native call: the Bhattacharyya pre-score cost ``(N,)`` of
    poses ``R (N, 3, 3)``, ``t (N, 3)``, ``ok (N,)`` whose ``minimal (N, k)`` objects must
    project in front, against the frame's ellipses ``E`` ``(D, M)`` of candidates ``cand
    (D, M)`` (``det_ok (D,)``, ``cand_ok (D, M)``), the scene's ellipsoids ``q`` ``(O,)`` and
    ``K (3, 3)``: ``Σ_d (1 − max_m BC)`` over usable detections, ``inf`` for invalid poses."""
    R = jnp.asarray(R)
    dtype = R.dtype
    call = jax.ffi.ffi_call(_target("prescore", dtype), jax.ShapeDtypeStruct(ok.shape, dtype))
    c = lambda x: jnp.asarray(x).astype(dtype)
    return call(
        R, c(t), ok, minimal.astype(jnp.int32), c(q.center), c(q.axes), c(q.rotation), c(K),
        c(E.center), c(E.axes), c(E.angle), det_ok, cand.astype(jnp.int32), cand_ok,
    )  # fmt: skip


def minimal_sets(n_cand, cand, index=None, capacity: int | None = None):
    """The P3P minimal sets of a frame (host-side, C; ``ransac._set_index`` and ``_decode``'s
    sets in their order): for candidate counts ``n_cand (D,)`` (0: an unusable detection) and
    candidates ``cand (D, M)``, the sets of indices ``index (n,)`` (any order; default every
    index, ascending) with three distinct objects, as ``(dets, choices, objs)`` ``(k, 3)``
    int32, and the number of set indices ``total``: ``(dets, choices, objs, total)``. Without
    ``index``, more than ``capacity`` indices are not decoded: ``(None, None, None, total)``.
    ``NativeBuildError`` if the library is not available."""
    why = _load()
    if why:
        raise NativeBuildError(why)
    lib = _LIB[0]
    n = np.ascontiguousarray(n_cand, np.int64)
    c = np.ascontiguousarray(cand, np.int32)
    D, M = c.shape
    if n.shape != (D,):
        raise ValueError(f"n_cand must be ({D},) for cand {c.shape}, got {n.shape}")
    if D and not (n.min() >= 0 and n.max() <= M):
        raise ValueError(f"n_cand must be in [0, {M}] (cand has {M} columns), got {n.tolist()}")
    if index is None:
        rows = int(lib.jaxell_sets_total(n.ctypes.data, D))
        rows, idx_ptr, n_idx = (rows if capacity is None else min(rows, capacity)), None, 0
    else:
        index = np.ascontiguousarray(index, np.int64)
        rows, idx_ptr, n_idx = len(index), index.ctypes.data, len(index)
    out = np.empty((3, rows, 3), np.int32)
    total = ctypes.c_int64()
    k = lib.jaxell_sets_decode(
        n.ctypes.data, D, c.ctypes.data, M, idx_ptr, n_idx, rows, out.ctypes.data,
        ctypes.byref(total),
    )  # fmt: skip
    if k < 0:
        raise ValueError(f"index holds a set index outside [0, {total.value})")
    if index is None and total.value > rows:
        return None, None, None, total.value
    return out[0, :k], out[1, :k], out[2, :k], total.value


def conv3x3_lanes() -> int:
    """The vector width (float32 lanes: 16 with AVX-512, 8 otherwise) that the output
    channels of ``conv3x3_fwd_native`` and ``conv3x3_wgrad_native`` must be a multiple of.
    Raises ``NativeBuildError`` if the kernels are not available."""
    why = _load()
    if why:
        raise NativeBuildError(why)
    return int(_LIB[0].jaxell_conv3x3_lanes())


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
    return jax.ffi.ffi_call(_target("conv3x3_fwd", jnp.float32), out)(xp, k, bias, serial=serial)


def conv3x3_wgrad_native(xp, g, *, serial: bool = False):
    """The kernel gradient of ``conv3x3_fwd_native``: ``dk (3, 3, C, O) = Σ_{b, h, w}
    xp[b, h + i, w + j, c] g[b, h, w, o]`` from ``xp (B, H + 2, W + 2, C)`` and ``g (B, H, W,
    O)`` float32, one native call (``serial`` as ``conv3x3_fwd_native``)."""
    out = jax.ShapeDtypeStruct((3, 3, xp.shape[3], g.shape[3]), jnp.float32)
    return jax.ffi.ffi_call(_target("conv3x3_wgrad", jnp.float32), out)(xp, g, serial=serial)
