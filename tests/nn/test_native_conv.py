"""The native 3×3 convolution (``conv="native"``: ``csrc/conv.cc`` through XLA's FFI) against
XLA's convolution in float64 (values, and the input, kernel and bias gradients), on shapes that
reach every blocking path of the kernels (rows shorter than a pixel block, tails of pixels, of
channels and of the batch); per device under a data mesh; and the whole regressor against
``conv="xla"``."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxell import native
from jaxell.nn.model import EllipseRegressor, ModelConfig, conv3x3
from jaxell.testing import run_on_cpu_devices

pytestmark = pytest.mark.skipif(
    not native.available(), reason=f"native kernels unavailable: {native.unavailable_reason()}"
)


def _reference(x, k, b):
    """XLA's convolution in float64, the independent truth."""
    y = jax.lax.conv_general_dilated(
        x.astype(jnp.float64), k.astype(jnp.float64), (1, 1), ((1, 1), (1, 1)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision="highest",
    )  # fmt: skip
    return y + b.astype(jnp.float64).reshape(1, 1, 1, -1)


@pytest.mark.parametrize(
    "B,H,W,C,O",
    [
        (2, 9, 7, 3, 16),  # the RGB layer: input gradient by XLA (3 channels)
        (3, 5, 17, 16, 32),  # two vectors of outputs, a tail of pixels
        (5, 4, 4, 32, 48),  # rows shorter than a pixel block: blocked across the batch (tail)
        (1, 3, 30, 8, 64),  # two pixel blocks and a tail
        (17, 2, 2, 16, 16),  # batch longer than a block, with a tail
    ],
)
def test_native_conv_and_its_gradients_match_xla_in_float64(B, H, W, C, O):
    if O % native.conv3x3_lanes():
        pytest.skip(f"{O} channels are not a multiple of {native.conv3x3_lanes()} lanes")
    with jax.enable_x64(True):
        rng = np.random.default_rng(B * 1000 + C)
        x = jnp.asarray(rng.normal(size=(B, H, W, C)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(3, 3, C, O)) / np.sqrt(9 * C), jnp.float32)
        b = jnp.asarray(rng.normal(size=O), jnp.float32)
        g = jnp.asarray(rng.normal(size=(B, H, W, O)), jnp.float32)
        y, vjp = jax.vjp(lambda *a: conv3x3(*a[:2], "native", a[2]), x, k, b)
        y0, vjp0 = jax.vjp(_reference, x, k, b)
        assert y.dtype == jnp.float32 and y.shape == (B, H, W, O)
        for got, want in zip((y, *vjp(g)), (y0, *vjp0(g.astype(jnp.float64))), strict=True):
            got, want = np.asarray(got, np.float64), np.asarray(want)
            scale = np.abs(want).max()
            assert scale > 0
            np.testing.assert_allclose(got, want, atol=2e-6 * scale * np.sqrt(9 * C * B * H * W))
            # and not merely small: every element within float32 rounding of the truth
            assert np.abs(got - want).max() <= 1e-5 * scale


def test_native_conv_refuses_what_it_cannot_compute():
    lanes = native.conv3x3_lanes()
    x = jnp.zeros((1, 4, 4, 3), jnp.float32)
    with pytest.raises(ValueError, match="multiple of their vector width"):
        conv3x3(x, jnp.zeros((3, 3, 3, lanes + 1), jnp.float32), "native")
    with pytest.raises(ValueError, match="bfloat16"):
        conv3x3(x.astype(jnp.bfloat16), jnp.zeros((3, 3, 3, lanes), jnp.float32), "native")
    with pytest.raises(ValueError, match="conv must be one of"):
        ModelConfig(conv="winograd")


def test_regressor_with_native_convolutions_matches_xla():
    """The whole network (VGG-11 ×0.25: 16 to 128 channels, batch-norm after every
    convolution) and its parameter gradients, native against XLA's convolutions."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.uniform(0, 1, (4, 32, 32, 3)), jnp.float32)
    outs = {}
    for conv in ("native", "xla"):
        cfg = ModelConfig(depth=11, width=0.25, input_size=32, conv_norm="batch", conv=conv)
        model = EllipseRegressor(cfg, seed=2)
        model.train()
        graph, params, rest = nnx.split(model, nnx.Param, ...)

        def loss(p, graph=graph, rest=rest):
            return jnp.sum(nnx.merge(graph, p, rest, copy=True)(x) ** 2)

        outs[conv] = jax.jit(jax.value_and_grad(loss))(params)
    (v1, g1), (v2, g2) = outs["native"], outs["xla"]
    np.testing.assert_allclose(v1, v2, rtol=1e-5)
    # An absolute tolerance on the largest gradient: the convolution biases before a
    # batch-norm have a gradient of exactly 0 in exact arithmetic (rounding noise either way),
    # and float32 rounding through eight batch-norms moves the others by up to ~6e-5 of it
    # (measured: the same between conv="im2col" and "xla"); a wrong kernel moves them by O(1).
    scale = max(float(np.abs(b).max()) for b in jax.tree.leaves(g2))
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4 * scale)


_SHARDED = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from jaxell.nn.model import conv3x3

    mesh = Mesh(np.array(jax.devices()), ("data",))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(8, 6, 6, 16)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 16, 32)) / 12, jnp.float32)
    b = jnp.asarray(rng.normal(size=32), jnp.float32)
    f = jax.jit(jax.value_and_grad(
        lambda x, k, b: jnp.sum(jnp.sin(conv3x3(x, k, "native", b))), argnums=(0, 1, 2)))
    one = f(x, k, b)
    xs = jax.device_put(x, NamedSharding(mesh, P("data")))
    with jax.set_mesh(mesh):
        two = f(xs, k, b)
        hlo = f.lower(xs, k, b).compile().as_text()
    err = [float(jnp.abs(u - v).max() / jnp.abs(v).max())
           for u, v in zip(jax.tree.leaves(two), jax.tree.leaves(one))]
    print(json.dumps({"err": err, "devices": len(jax.devices()),
                      "all_gather": "all-gather" in hlo, "all_reduce": "all-reduce" in hlo}))
    """
)


def test_native_conv_runs_per_device_under_a_data_mesh():
    """Under ``jax.set_mesh`` (as ``Trainer`` runs its step) each device convolves its own shard
    of the batch: the same values and gradients as one device, no activation gathered (the
    kernel gradient is summed across the devices)."""
    out = run_on_cpu_devices(_SHARDED, devices=2)
    assert out["devices"] == 2
    assert max(out["err"]) < 1e-5, out
    assert not out["all_gather"] and out["all_reduce"], out


_AVX2 = textwrap.dedent(
    """
    import json, os, tempfile
    from pathlib import Path
    import jaxell.native as native

    native._FLAGS = native._FLAGS + ["-mno-avx512f"]  # the build of a CPU without AVX-512
    tmp = tempfile.TemporaryDirectory()  # removed when the process exits
    native._build_dir = lambda: Path(tmp.name)
    import numpy as np, jax, jax.numpy as jnp
    from jaxell.nn.model import conv3x3

    rng = np.random.default_rng(0)
    err = []
    for B, H, W, C, O in [(2, 9, 7, 3, 16), (5, 4, 4, 32, 48), (1, 3, 30, 8, 64), (3, 6, 5, 8, 24)]:
        x = jnp.asarray(rng.normal(size=(B, H, W, C)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(3, 3, C, O)) / np.sqrt(9 * C), jnp.float32)
        b = jnp.asarray(rng.normal(size=O), jnp.float32)
        g = jnp.asarray(rng.normal(size=(B, H, W, O)), jnp.float32)
        res = []
        for impl in ("native", "xla"):
            y, vjp = jax.vjp(lambda x, k, b: conv3x3(x, k, impl, b), x, k, b)
            res.append((y, *vjp(g)))
        err += [float(jnp.abs(u - v).max() / jnp.abs(v).max()) for u, v in zip(*res)]
    print(json.dumps({"lanes": native.conv3x3_lanes(), "err": err}))
    """
)


def test_the_avx2_build_of_the_kernels_matches_xla():
    """On a CPU with AVX-512 the library is built for it; the AVX2 build (8 lanes, other
    blocking: what a CPU without AVX-512 runs) is checked here too, in a process of its own."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        pytest.skip("no /proc/cpuinfo")
    if "avx512f" not in flags:
        pytest.skip("no AVX-512: the default build is the AVX2 one, tested above")
    out = run_on_cpu_devices(_AVX2, devices=1)
    assert out["lanes"] == 8
    assert max(out["err"]) < 5e-6, out
