"""The 3D-aware ellipse regressor: VGG features, a small MLP and two heads (Flax NNX).

Architecture (paper, "Network architecture"; DESIGN.md, facts from the reference):
VGG-11/16/19 convolutional features (3×3 convolutions + ReLU, five 2×2 max-pools, no
batch-norm) → adaptive average pool to 2×2 → Linear 4·C → 256 → 256 → 64, each followed by a
normalisation and ReLU → two heads 64 → 32 → k:

- ``head="sampling"`` (the paper): centre (2) and semi-axes (2) with a sigmoid, read as
  fractions of the crop side, and one value with tanh read as sin θ, cos θ ≥ 0, so that
  θ ∈ [−π/2, π/2]. Output ``(B, 5)``: ``(cx, cy, a, b, sin θ)``.
- ``head="multibin"`` (the conference version, a baseline): the same 4 sigmoid values, then
  ``bins`` orientation logits and ``bins`` residuals in [−1, 1] (fractions of half a bin).
  Output ``(B, 4 + 2·bins)``.

Inputs are ``(B, S, S, 3)`` images with values in [0, 1] (uint8 / 255, no ImageNet
normalisation, as in the reference). Layout NHWC; see ``benchmarks/train_step.py`` for the
measurements behind that and the other speed choices.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxell.geometry import Ellipse

__all__ = [
    "ModelConfig",
    "EllipseRegressor",
    "PRESETS",
    "VGG_CONFIGS",
    "decode",
    "load_torchvision_vgg",
]

#: Channels per convolution, "M" for a 2×2 max-pool (torchvision's cfgs A, D, E).
VGG_CONFIGS = {
    11: (64, "M", 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M"),
    16: (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"),
    19: (
        *(64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M"),
        *(512, 512, 512, 512, "M", 512, 512, 512, 512, "M"),
    ),
}

HEADS = ("sampling", "multibin")
CONV_IMPLS = ("auto", "im2col", "xla", "native")
NORMS = ("batch", "layer", "none")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Network shape.

    **Fields:**
    - `depth`: 11, 16 or 19 (VGG variant).
    - `width`: multiplier of every convolution's channels (1.0 is the real VGG).
    - `input_size`: side of the square input crop, pixels (a multiple of 32 is not required).
    - `norm`: normalisation after each hidden Linear: ``"batch"`` (the reference), ``"layer"``
      or ``"none"``.
    - `head`: ``"sampling"`` or ``"multibin"``; `bins`: orientation bins of the latter.
    - `conv_norm`: ``"none"`` (the paper's VGG) or ``"batch"``: batch-norm after every
      convolution, before its ReLU (torchvision's ``vgg*_bn``).
    - `objects`: number of object instances sharing the network: one backbone and MLP, and a
      last head layer per object (``model(x, obj)`` picks object ``obj[i]``'s outputs for image
      ``i``); 1 is the paper's one network per instance.
    - `dtype`: computation dtype of the convolutions (``"float32"`` or ``"bfloat16"``, with
      float32 accumulation); parameters, the MLP, the heads and the loss stay float32.
    - `conv`: how a 3×3 convolution is computed: ``"xla"`` (``lax.conv_general_dilated``;
      cuDNN on a GPU), ``"im2col"`` (nine shifted copies side by side and a matrix product,
      built one cache-sized chunk of rows at a time, with a hand-written backward pass, see
      ``_conv_chunks``), ``"native"`` (float32 on a CPU: jaxell's C++ kernels through XLA's
      FFI, ``jaxell/csrc/conv.cc``; output channels a multiple of the vector width; per
      device under a data mesh) or ``"auto"``: ``native`` for float32 on a CPU where it applies
      and the layer has at most 128 output channels (the ``cpu`` preset's step: 1.08×
      [1.01, 1.20] and 1.06× [0.93, 1.18] the step with ``xla``, median and 10–90 % of 30
      paired rounds, two runs, docs/benchmarks.md), ``im2col`` for bfloat16 on a CPU (but
      ``xla`` for an input of fewer than 16 channels), else ``xla``.
      Measured with ``benchmarks/train_step.py`` (VGG-19, batch 8 at 128 px, two cores): in
      bfloat16, im2col runs its products on AMX and is the fast CPU path (6–7 img/s, where
      XLA's own bfloat16 convolution is no faster than its float32 one); in float32 neither wins
      at every size (one run: ``xla`` 13.5 / 2.9 / 0.57 img/s at 64 / 128 / 256 px, im2col
      9.4 / 2.7 / 0.72) and ``xla`` compiles faster. Same numbers either way, up to rounding.
    """

    depth: int = 19
    width: float = 1.0
    input_size: int = 256
    norm: str = "batch"
    head: str = "sampling"
    bins: int = 8
    dtype: str = "float32"
    conv: str = "auto"
    objects: int = 1
    conv_norm: str = "none"

    def __post_init__(self):
        if self.depth not in VGG_CONFIGS:
            raise ValueError(f"depth must be one of {sorted(VGG_CONFIGS)}, got {self.depth!r}")
        if not (self.width > 0 and math.isfinite(self.width)):
            raise ValueError(f"width must be positive, got {self.width!r}")
        if not (isinstance(self.input_size, int) and self.input_size >= 8):
            raise ValueError(f"input_size must be an integer >= 8, got {self.input_size!r}")
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if not (isinstance(self.bins, int) and self.bins >= 2):
            raise ValueError(f"bins must be an integer >= 2, got {self.bins!r}")
        if self.conv_norm not in ("none", "batch"):
            raise ValueError(f"conv_norm must be 'none' or 'batch', got {self.conv_norm!r}")
        if not (isinstance(self.objects, int) and self.objects >= 1):
            raise ValueError(f"objects must be an integer >= 1, got {self.objects!r}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.conv not in CONV_IMPLS:
            raise ValueError(f"conv must be one of {CONV_IMPLS}, got {self.conv!r}")

    @property
    def channels(self) -> tuple:
        return tuple(
            c if c == "M" else max(1, int(round(c * self.width))) for c in VGG_CONFIGS[self.depth]
        )

    @property
    def outputs(self) -> int:
        return 5 if self.head == "sampling" else 4 + 2 * self.bins


#: Named network shapes; the training schedule of each preset is in ``jaxell.nn.train``.
PRESETS = {
    # The paper's network: VGG-19 on 256×256 crops. For a GPU.
    "paper": ModelConfig(depth=19, width=1.0, input_size=256, norm="batch"),
    # Chosen by measurement on the 2-core CPU (see jaxell.nn.train.TRAIN_PRESETS).
    "cpu": ModelConfig(depth=11, width=0.25, input_size=64, norm="batch", conv_norm="batch"),
}


# Initialisation draws from NumPy: on this CPU, compiling one ``jax.random.normal`` takes
# 2–4 s per distinct shape, which made building a network slower than training it a step.


def _dot(a, b, contract=((1,), (0,))):
    """A matrix product in the inputs' dtype with float32 accumulation."""
    return jax.lax.dot_general(a, b, (contract, ((), ())), preferred_element_type=jnp.float32)


def _bits(x):
    """A 16-bit float array viewed as ``uint16`` (other dtypes unchanged).

    XLA's CPU backend has no bfloat16 pad, slice or concatenate: the optimised HLO of the
    training step widened them to float32 and back, which doubled the memory traffic of the
    im2col copies and added a conversion pass per copy. On the integer view they are plain
    moves.
    """
    return jax.lax.bitcast_convert_type(x, jnp.uint16) if x.dtype.itemsize == 2 else x


def _unbits(x, dtype):
    return jax.lax.bitcast_convert_type(x, dtype) if x.dtype == jnp.uint16 else x


#: Bytes of one chunk's im2col matrix: small enough to stay in cache between its
#: construction and its matrix product, large enough that the scan's per-chunk costs (one
#: dispatch per operation, the products' own setup) are few. Chosen by timing the VGG-19 step
#: of ``benchmarks/train_step.py`` (``--chunk-bytes N``): at 128 px, 1 to 64 MiB gave 4.4, 5.1,
#: 5.7, 6.9–7.7, 7.7, 7.1 and 5.3 img/s; at 64 and 256 px 8 MiB was within 6 % of the best of 2,
#: 8 and 16 MiB. In one benchmark run, 8 MiB against 2 MiB: 24.8 / 6.7 / 1.58 against
#: 24.0 / 6.3 / 1.51 img/s at 64 / 128 / 256 px.
_CHUNK_BYTES = 8 << 20


def _chunking(x) -> tuple[int, int]:
    """``(images, rows)`` per chunk of ``x (B, H, W, C)``: ``rows`` divides ``H``; whole images
    are grouped (``images`` divides ``B``) once one image's im2col is smaller than the target."""
    B, H, W, C = x.shape
    per_row = W * 9 * C * x.dtype.itemsize
    rows = max(1, min(H, _CHUNK_BYTES // per_row))
    while H % rows:
        rows -= 1
    images = 1
    if rows == H:
        images = max(1, min(B, _CHUNK_BYTES // (per_row * H)))
        while B % images:
            images -= 1
    return images, rows


def _windows(x, images: int, rows: int):
    """``(B, H, W, C)`` → ``(n, images, rows + 2, W + 2, C)``: the zero-padded chunks of
    ``rows`` output rows with their one-pixel halo, as ``uint16`` for a 16-bit ``x``."""
    B, H, W, C = x.shape
    xp = jnp.pad(_bits(x), ((0, 0), (1, 1), (1, 1), (0, 0)))
    if rows < H:
        starts = np.arange(H // rows)[:, None] * rows
        xp = xp[:, (starts + np.arange(rows + 2)[None]).reshape(-1)]
    # One of ``images`` and ``H // rows`` is 1, so chunks in (image group, row chunk) order
    # are a plain reshape, here and in the callers (a transpose would copy the activations).
    return xp.reshape(-1, images, rows + 2, W + 2, C)


def _shifted(w, axis: int, rows: int, W: int):
    """The nine 3×3-neighbourhood views of windows ``w`` whose rows and columns are axes
    ``axis`` and ``axis + 1`` (sizes ``rows + 2`` and ``W + 2``), in (i, j) row-major order."""
    return [
        jax.lax.slice_in_dim(
            jax.lax.slice_in_dim(w, i, i + rows, axis=axis), j, j + W, axis=axis + 1
        )
        for i in range(3)
        for j in range(3)
    ]


def _conv_chunks(x, kernel):
    """``conv3x3`` by im2col, one chunk of output rows at a time (``lax.scan``).

    A whole-batch im2col matrix is nine times the activation (150 MB at 128 px for VGG's first
    block): building it streams through memory several times and cost more than the matrix
    product. Chunks of ``_CHUNK_BYTES`` stay in cache: on this CPU, VGG-19's 64 → 64-channel
    layer at 128 px (batch 8) went from 147 ms to 53–92 ms forward (over runs, 2 MiB chunks),
    its kernel gradient from 278 ms to 84–106 ms.
    """
    B, H, W, C = x.shape
    O = kernel.shape[-1]
    images, rows = _chunking(x)
    k = kernel.astype(x.dtype).reshape(9 * C, O)

    def chunk(_, w):  # w: (images, rows + 2, W + 2, C)
        cols = jnp.concatenate(_shifted(w, 1, rows, W), axis=-1)
        return None, _dot(_unbits(cols.reshape(-1, 9 * C), x.dtype), k)

    _, ys = jax.lax.scan(chunk, None, _windows(x, images, rows))
    return ys.reshape(B, H, W, O)


def _kernel_grad_chunks(x, g):
    """``Σ_{b,h,w} x[b, h+i−1, w+j−1, c] · g[b, h, w, o]`` as ``(3, 3, C, O)``, by chunks.

    Each chunk's product contracts its long axis as the minor axis of both operands (columns
    ``(9·C, n)`` channel-major, ``gᵀ (O, n)``), where XLA's CPU matrix kernels and their
    bfloat16 AMX path are fast; contracting the major axis of both ran 3–10× slower.
    """
    B, H, W, C = x.shape
    O = g.shape[-1]
    images, rows = _chunking(x)
    gb = _bits(g).reshape(-1, images, rows, W, O)

    def chunk(acc, wg):
        w, gc = wg
        wc = jnp.moveaxis(w, -1, 0)  # (C, images, rows + 2, W + 2)
        cols = jnp.concatenate(_shifted(wc, 2, rows, W), axis=0)
        cols = _unbits(cols.reshape(9 * C, -1), x.dtype)
        gt = _unbits(jnp.moveaxis(gc, -1, 0).reshape(O, -1), x.dtype)
        return acc + _dot(cols, gt, ((1,), (1,))), None

    zero = jnp.zeros((9 * C, O), jnp.float32)
    acc, _ = jax.lax.scan(chunk, zero, (_windows(x, images, rows), gb))
    return acc.reshape(3, 3, C, O)


@jax.custom_vjp
def _conv_im2col(x, kernel):
    return _conv_chunks(x, kernel)


def _conv_im2col_fwd(x, kernel):
    return _conv_chunks(x, kernel), (x, kernel)


def _conv_im2col_bwd(res, g):
    x, kernel = res
    g = g.astype(x.dtype)
    # Input gradient: the convolution of g with the flipped kernel, inputs and outputs swapped.
    kf = jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2)
    dx = _conv_chunks(g, kf)
    dk = _kernel_grad_chunks(x, g)
    return dx.astype(x.dtype), dk.astype(kernel.dtype)


_conv_im2col.defvjp(_conv_im2col_fwd, _conv_im2col_bwd)


#: ``conv="auto"`` uses the native convolution up to this many output channels: the ``cpu``
#: preset's (16–128) train faster with it (``benchmarks/train_step.py``, docs/benchmarks.md);
#: VGG-19's wider layers were not faster than XLA's convolution (2026-12-21, AVX-512 EPYC).
_NATIVE_AUTO_MAX_CHANNELS = 128


def _native_conv_ok(x, kernel) -> bool:
    """Whether ``conv3x3(..., "native")`` can run: float32 on a CPU, the kernels built, output
    channels a multiple of the kernels' vector width."""
    from jaxell import native

    return (
        x.dtype == jnp.float32
        and jax.default_backend() == "cpu"
        and native.available()
        and kernel.shape[3] % native.conv3x3_lanes() == 0
    )


def _pad1(x):
    return jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))


def _data_mesh(batch: int):
    """The mesh of the data-parallel step being traced (``jax.set_mesh``, as
    ``jaxell.nn.train.Trainer`` traces its step) when it has a ``"data"`` axis that divides
    ``batch``, else None. A native kernel is one opaque call that XLA cannot split over the
    batch; under such a mesh it runs per device in ``shard_map`` instead of on the gathered
    batch."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or "data" not in mesh.axis_names:
        return None
    n = mesh.shape["data"]
    return mesh if n > 1 and batch % n == 0 else None


def _per_device(fn, batch: int, reduce: bool = False):
    """``fn(a, b, serial=...)`` with both arguments' leading axis the batch (``b`` replicated
    when not ``reduce``), run per device under the data mesh, each device's call on its own
    thread (``serial``: the other cores run the other devices); ``reduce``: ``fn``'s result is
    summed over the devices (the kernel gradient), else it is batch-sharded."""
    inside = jax.sharding.get_abstract_mesh()
    if not inside.empty and "data" in inside.manual_axes:
        # Already one device's shard (jaxell.nn.parallel.data_parallel): its own thread; a
        # kernel gradient is this device's part, summed with the step's other gradients.
        return functools.partial(fn, serial=True)
    mesh = _data_mesh(batch)
    if mesh is None:
        return functools.partial(fn, serial=False)
    from jax.sharding import PartitionSpec as P

    fn = functools.partial(fn, serial=True)

    if reduce:
        return jax.shard_map(
            lambda a, b: jax.lax.psum(fn(a, b), "data"), mesh=mesh,
            in_specs=(P("data"), P("data")), out_specs=P(), axis_names={"data"},
        )  # fmt: skip
    return jax.shard_map(
        fn, mesh=mesh, in_specs=(P("data"), P()), out_specs=P("data"), axis_names={"data"}
    )


@jax.custom_vjp
def _conv_native(x, kernel, bias):
    return _conv_native_fwd(x, kernel, bias)[0]


def _conv_native_fwd(x, kernel, bias):
    from jaxell import native

    xp = _pad1(x)
    conv = lambda a, k, serial: native.conv3x3_fwd_native(a, k, bias, serial=serial)
    return _per_device(conv, x.shape[0])(xp, kernel), (xp, kernel)


def _conv_native_bwd(res, g):
    from jaxell import native

    xp, kernel = res
    B = xp.shape[0]
    dk = _per_device(native.conv3x3_wgrad_native, B, reduce=True)(xp, g)
    # Input gradient: the convolution of g with the flipped kernel, inputs and outputs swapped
    # (unused, and removed by XLA, for the first layer: its input is the data).
    kf = jnp.transpose(kernel[::-1, ::-1], (0, 1, 3, 2))
    if kf.shape[3] % native.conv3x3_lanes() == 0:
        dx = _per_device(native.conv3x3_fwd_native, B)(_pad1(g), kf)
    else:
        dx = jax.lax.conv_general_dilated(
            g, kf, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
    return dx, dk, g.sum(axis=(0, 1, 2))


_conv_native.defvjp(_conv_native_fwd, _conv_native_bwd)


def _conv_native_biased(x, kernel, bias):
    b = jnp.zeros(kernel.shape[3], jnp.float32) if bias is None else bias
    return _conv_native(x, kernel.astype(jnp.float32), b.astype(jnp.float32))


def conv3x3(x, kernel, impl: str = "auto", bias=None):
    """3×3 convolution, stride 1, zero padding 1: ``x (B, H, W, C)``, ``kernel (3, 3, C, O)``,
    plus ``bias (O,)`` if given.

    Computed in ``x.dtype`` with float32 accumulation; returns float32 ``(B, H, W, O)``.
    """
    if impl == "auto":
        # float32 on a CPU: the native kernels where they apply. bfloat16: im2col on a CPU,
        # except for a thin input (the RGB layer): with 9·C = 27 columns its product is a poor
        # matrix shape, and XLA's convolution was faster there (forward + kernel gradient,
        # 3 → 64 channels: 15.0 vs 27.3 ms at 64 px, batch 16).
        cpu_bf16 = jax.default_backend() == "cpu" and x.dtype == jnp.bfloat16
        if kernel.shape[3] <= _NATIVE_AUTO_MAX_CHANNELS and _native_conv_ok(x, kernel):
            return _conv_native_biased(x, kernel, bias)
        impl = "im2col" if cpu_bf16 and x.shape[-1] >= 16 else "xla"
    if impl == "native":
        if not _native_conv_ok(x, kernel):
            from jaxell import native

            raise ValueError(
                f"conv='native' needs float32 on a CPU with the native kernels built and "
                f"output channels a multiple of their vector width; got {x.dtype}, "
                f"{jax.default_backend()}, {kernel.shape[3]} channels "
                f"({native.unavailable_reason() or 'kernels available'})"
            )
        return _conv_native_biased(x, kernel, bias)
    if impl == "xla":
        y = jax.lax.conv_general_dilated(
            x, kernel.astype(x.dtype), (1, 1), ((1, 1), (1, 1)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=jnp.float32,
        )  # fmt: skip
    else:
        y = _conv_im2col(x, kernel)
    return y if bias is None else y + bias.reshape(1, 1, 1, -1)


class Conv3x3(nnx.Module):
    """3×3 convolution, stride 1, zero padding 1, + bias, NHWC with an HWIO kernel."""

    def __init__(self, cin: int, cout: int, rng: np.random.Generator, impl: str = "auto"):
        # He-normal fan-out init, as torchvision's VGG (kaiming_normal_, mode="fan_out").
        std = math.sqrt(2.0 / (9 * cout))
        self.kernel = nnx.Param(jnp.asarray(rng.normal(0.0, std, (3, 3, cin, cout)), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((cout,), jnp.float32))
        self.impl = impl

    def __call__(self, x):
        y = conv3x3(x, self.kernel[...], self.impl, self.bias[...])
        return y.astype(x.dtype)


class Linear(nnx.Module):
    """``x @ kernel + bias``, initialised as torch's ``nn.Linear`` (U(±1/√fan_in))."""

    def __init__(self, cin: int, cout: int, rng: np.random.Generator):
        bound = 1.0 / math.sqrt(cin)
        self.kernel = nnx.Param(jnp.asarray(rng.uniform(-bound, bound, (cin, cout)), jnp.float32))
        self.bias = nnx.Param(jnp.asarray(rng.uniform(-bound, bound, (cout,)), jnp.float32))

    def __call__(self, x):
        return x @ self.kernel[...] + self.bias[...][None, :]


def _max_pool2(x):
    """2×2 max-pool, stride 2, floor (torch's default): odd trailing rows/cols are dropped."""
    B, H, W, C = x.shape
    h, w = H // 2, W // 2
    x = x[:, : 2 * h, : 2 * w].reshape(B, h, 2, w, 2, C)
    return x.max(axis=(2, 4))


def _adaptive_avg_pool(x, out: int = 2):
    """torch's ``AdaptiveAvgPool2d(out)``: bin i spans [⌊i·H/out⌋, ⌈(i+1)·H/out⌉)."""
    B, H, W, C = x.shape

    def bounds(n):
        return [(i * n // out, -((-(i + 1) * n) // out)) for i in range(out)]

    if H % out == 0 and W % out == 0:
        return x.reshape(B, out, H // out, out, W // out, C).mean(axis=(2, 4))
    rows = []
    for y0, y1 in bounds(H):
        rows.append(
            jnp.stack([x[:, y0:y1, x0:x1].mean(axis=(1, 2)) for x0, x1 in bounds(W)], axis=1)
        )
    return jnp.stack(rows, axis=1)


def batch_norm(norm: nnx.BatchNorm, x):
    """``norm(x)`` (``nnx.BatchNorm`` over every axis but the last: flax's arithmetic, the
    running statistics updated in training mode) with, in a ``jaxell.nn.parallel``
    data-parallel step, the batch statistics of the whole batch: each device's sums of ``x``
    and ``x²``, one ``cross_device_sum``. Evaluation mode: ``norm(x)`` itself."""
    if norm.use_running_average or norm.use_running_average is None:
        return norm(x)  # evaluation (None: flax's own error)
    from jaxell.nn.parallel import cross_device_sum, data_devices

    axes = tuple(range(x.ndim - 1))
    x = x.astype(jnp.float32)
    count = math.prod(x.shape[:-1]) * data_devices()
    sums = cross_device_sum(jnp.stack([x.sum(axes), (x * x).sum(axes)])) / count
    mean, var = sums[0], jnp.maximum(0.0, sums[1] - sums[0] * sums[0])  # flax's fast variance
    m = norm.momentum
    norm.mean[...] = jax.lax.stop_gradient(m * norm.mean[...] + (1 - m) * mean)
    norm.var[...] = jax.lax.stop_gradient(m * norm.var[...] + (1 - m) * var)
    row = lambda v: v.reshape((1,) * (x.ndim - 1) + (-1,))
    mul = jax.lax.rsqrt(var + norm.epsilon) * norm.scale[...]
    return (x - row(mean)) * row(mul) + row(norm.bias[...])


class Dense(nnx.Module):
    """Linear + normalisation + ReLU."""

    def __init__(self, cin: int, cout: int, norm: str, rng: np.random.Generator):
        self.linear = Linear(cin, cout, rng)
        rngs = nnx.Rngs(0)  # unused: the norms' parameters start at ones and zeros
        if norm == "batch":
            # torch's BatchNorm1d defaults: momentum 0.1 (0.9 here), eps 1e-5.
            self.norm = nnx.BatchNorm(cout, momentum=0.9, epsilon=1e-5, rngs=rngs)
        elif norm == "layer":
            self.norm = nnx.LayerNorm(cout, epsilon=1e-5, rngs=rngs)
        else:
            self.norm = None

    def __call__(self, x):
        x = self.linear(x)
        if isinstance(self.norm, nnx.BatchNorm):
            x = batch_norm(self.norm, x)
        elif self.norm is not None:
            x = self.norm(x)
        return jax.nn.relu(x)


class EllipseRegressor(nnx.Module):
    """VGG features → 2×2 adaptive pool → MLP → heads. ``model(x (B, S, S, 3)) -> (B, k)``.

    ``seed`` draws the initial weights (NumPy). Training and evaluation modes follow NNX
    (``model.train()`` / ``model.eval()``): with ``norm="batch"`` evaluation uses the running
    statistics.
    """

    def __init__(self, config: ModelConfig, seed: int = 0):
        self.config = config
        rng = np.random.default_rng(seed)
        convs = []
        cin = 3
        for c in config.channels:
            if c != "M":
                convs.append(Conv3x3(cin, c, rng, config.conv))
                cin = c
        self.convs = nnx.List(convs)
        n_conv = len(convs)
        if config.conv_norm == "batch":
            rngs = nnx.Rngs(0)  # unused: the norms' parameters start at ones and zeros
            widths = [c for c in config.channels if c != "M"]
            self.conv_norms = nnx.List(
                [nnx.BatchNorm(c, momentum=0.9, epsilon=1e-5, rngs=rngs) for c in widths]
            )
        else:
            self.conv_norms = nnx.List([])
        assert len(self.conv_norms) in (0, n_conv)
        self.mlp = nnx.List(
            [
                Dense(4 * cin, 256, config.norm, rng),
                Dense(256, 256, config.norm, rng),
                Dense(256, 64, config.norm, rng),
            ]
        )
        n_angle = 1 if config.head == "sampling" else 2 * config.bins
        k = config.objects
        self.shape_head = nnx.List([Linear(64, 32, rng), Linear(32, 4 * k, rng)])
        self.angle_head = nnx.List([Linear(64, 32, rng), Linear(32, n_angle * k, rng)])

    def features(self, x):
        """VGG features ``(B, S/32, S/32, C)`` of images ``(B, S, S, 3)`` in [0, 1]."""
        x = x.astype(jnp.dtype(self.config.dtype))
        i = 0
        for c in self.config.channels:
            if c == "M":
                x = _max_pool2(x)
            else:
                y = self.convs[i](x)
                if len(self.conv_norms):
                    y = batch_norm(self.conv_norms[i], y.astype(jnp.float32)).astype(x.dtype)
                x = jax.nn.relu(y)
                i += 1
        return x.astype(jnp.float32)

    def __call__(self, x, obj=None):
        """Outputs ``(B, k)`` of images ``x (B, S, S, 3)`` in [0, 1]; ``obj (B,)`` int: the object
        head of each image (required when ``config.objects > 1``)."""
        f = _adaptive_avg_pool(self.features(x), 2)
        # Flatten in torch's (C, H, W) order so that torchvision-shaped weights line up.
        h = jnp.transpose(f, (0, 3, 1, 2)).reshape(f.shape[0], -1)
        for layer in self.mlp:
            h = layer(h)
        shape = self.shape_head[1](jax.nn.relu(self.shape_head[0](h)))
        angle = self.angle_head[1](jax.nn.relu(self.angle_head[0](h)))
        if self.config.objects > 1:
            if obj is None:
                raise ValueError(f"obj is required: the network has {self.config.objects} heads")
            pick = lambda v: jnp.take_along_axis(
                v.reshape(v.shape[0], self.config.objects, -1),
                jnp.asarray(obj, jnp.int32).reshape(-1, 1, 1),
                axis=1,
            )[:, 0]
            shape, angle = pick(shape), pick(angle)
        shape = jax.nn.sigmoid(shape)
        if self.config.head == "sampling":
            return jnp.concatenate([shape, jnp.tanh(angle)], axis=-1)
        k = self.config.bins
        return jnp.concatenate([shape, angle[:, :k], jnp.tanh(angle[:, k:])], axis=-1)


def multibin_centers(bins: int, dtype=jnp.float32):
    """Centres of ``bins`` equal orientation bins covering [−π/2, π/2)."""
    width = jnp.pi / bins
    return (-jnp.pi / 2 + width * (jnp.arange(bins, dtype=dtype) + 0.5)).astype(dtype)


def decode(out, config: ModelConfig) -> Ellipse:
    """Ellipses in crop-normalised coordinates ([0, 1]², y down) from network outputs ``(B, k)``.

    Sampling head: θ = arcsin(s), evaluated as arctan2(s, √(1 − s²)) with a square root whose
    gradient is finite at s = ±1 (``arcsin``'s is not). Multibin head: θ is the centre of the
    most likely bin plus its residual times half a bin.
    """
    center = out[..., 0:2]
    axes = out[..., 2:4]
    if config.head == "sampling":
        s = out[..., 4]
        c2 = jnp.maximum(1.0 - s * s, 0.0)
        pos = c2 > 0
        c = jnp.where(pos, jnp.sqrt(jnp.where(pos, c2, 1.0)), 0.0)
        angle = jnp.arctan2(s, c)
    else:
        k = config.bins
        logits, res = out[..., 4 : 4 + k], out[..., 4 + k :]
        best = jnp.argmax(logits, axis=-1)
        r = jnp.take_along_axis(res, best[..., None], axis=-1)[..., 0]
        angle = multibin_centers(k, out.dtype)[best] + r * (jnp.pi / (2 * k))
    return Ellipse(center, axes, angle)


def load_torchvision_vgg(model: EllipseRegressor, path: str | Path) -> int:
    """Copy the convolution weights of a local torchvision VGG ``state_dict`` into ``model``.

    ``path`` is a ``.pth``/``.pt`` file saved by ``torch.save(vgg.state_dict())`` (read with
    torch, from the ``bench`` extra) or an ``.npz`` with the same keys. The convolutions are the
    four-dimensional ``features.{i}.weight`` (O, I, 3, 3) with their ``features.{i}.bias``, in
    order of ``i``; their number and shapes must match the model's convolutions. A ``vgg*_bn``
    file (a ``BatchNorm2d`` at ``features.{i+1}``: ``weight``, ``bias``, ``running_mean``,
    ``running_var``) loads into a model with ``conv_norm="batch"``, its batch-norms too; into a
    model without them it is refused (its features would differ). A plain VGG file into a
    ``conv_norm="batch"`` model sets the convolutions and leaves the batch-norms at their
    initial values. Returns the number of convolutions copied. Nothing is downloaded.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"init weights: no file at {str(path)!r}")
    if path.suffix == ".npz":
        with np.load(path) as z:
            sd = {k: np.asarray(z[k]) for k in z.files}
    else:
        import torch

        sd = {
            k: v.detach().cpu().numpy()
            for k, v in torch.load(path, map_location="cpu", weights_only=True).items()
        }
    weights = {
        int(k.split(".")[1]): np.asarray(v)
        for k, v in sd.items()
        if k.startswith("features.") and k.endswith(".weight") and k.count(".") == 2
    }
    idx = sorted(i for i, w in weights.items() if w.ndim == 4)
    bn = [i + 1 for i in idx if f"features.{i + 1}.running_mean" in sd]
    if len(idx) != len(model.convs):
        raise ValueError(
            f"init weights: {path} has {len(idx)} convolutions, the model has {len(model.convs)}"
        )
    if bn and not len(model.conv_norms):
        raise ValueError(
            f"init weights: {path} has a batch-norm after its convolutions (features.{bn[0]}, "
            "a vgg*_bn); the model has none: build it with conv_norm='batch'"
        )
    if bn and len(bn) != len(idx):
        raise ValueError(
            f"init weights: {path} has batch-norms after {len(bn)} of its {len(idx)} convolutions"
        )
    for conv, i in zip(model.convs, idx, strict=True):
        w = weights[i]
        b = sd[f"features.{i}.bias"]
        want = conv.kernel.shape
        if w.shape != (want[3], want[2], 3, 3):
            raise ValueError(
                f"init weights: features.{i}.weight has shape {w.shape}, "
                f"expected {(want[3], want[2], 3, 3)}"
            )
        conv.kernel[...] = jnp.asarray(np.transpose(w, (2, 3, 1, 0)), jnp.float32)
        conv.bias[...] = jnp.asarray(b, jnp.float32)
    for norm, j in zip(model.conv_norms if bn else (), bn, strict=True):
        for ours, theirs in (("scale", "weight"), ("bias", "bias"), ("mean", "running_mean"),
                             ("var", "running_var")):  # fmt: skip
            v = np.asarray(sd[f"features.{j}.{theirs}"], np.float32)
            if v.shape != getattr(norm, ours).shape:
                raise ValueError(
                    f"init weights: features.{j}.{theirs} has shape {v.shape}, "
                    f"expected {getattr(norm, ours).shape}"
                )
            getattr(norm, ours)[...] = jnp.asarray(v)
    return len(idx)
