import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxell.nn.model import (
    PRESETS,
    EllipseRegressor,
    ModelConfig,
    _adaptive_avg_pool,
    decode,
    load_torchvision_vgg,
)

TINY = dict(depth=11, width=0.125, input_size=32)


#: Jitted calls: op-by-op eager execution compiles every primitive once, slowly on this CPU.
forward = nnx.jit(lambda m, x: m(x))
features = nnx.jit(lambda m, x: m.features(x))


def _images(rng, n, size):
    return jnp.asarray(rng.uniform(0, 1, (n, size, size, 3)), jnp.float32)


@pytest.mark.parametrize("head", ["sampling", "multibin"])
def test_output_layout_and_ranges(head, rng):
    cfg = ModelConfig(**TINY, head=head, bins=6)
    model = EllipseRegressor(cfg, seed=0)
    model.eval()
    out = np.asarray(forward(model, _images(rng, 3, 32)))
    assert out.shape == (3, cfg.outputs)
    assert np.all((out[:, :4] > 0) & (out[:, :4] < 1))
    tail = out[:, 4:] if head == "sampling" else out[:, 4 + 6 :]
    assert np.all(np.abs(tail) <= 1)
    e = jax.jit(decode, static_argnums=1)(jnp.asarray(out), cfg)
    assert e.shape == (3,)
    assert np.all(np.abs(np.asarray(e.angle)) <= np.pi / 2 + 1e-6)
    if head == "sampling":
        np.testing.assert_allclose(np.sin(np.asarray(e.angle)), out[:, 4], atol=1e-6)


def test_channels_follow_depth_and_width():
    assert ModelConfig(depth=19).channels.count("M") == 5
    convs = [c for c in ModelConfig(depth=16, width=0.25).channels if c != "M"]
    assert len(convs) == 13 and convs[0] == 16 and convs[-1] == 128
    with pytest.raises(ValueError, match="depth"):
        ModelConfig(depth=13)
    with pytest.raises(ValueError, match="norm"):
        ModelConfig(norm="group")
    assert PRESETS["paper"].depth == 19 and PRESETS["paper"].input_size == 256


@pytest.mark.parametrize("h", [1, 2, 3, 5, 8])
def test_adaptive_pool_matches_torch(h, rng):
    torch = pytest.importorskip("torch")
    x = rng.normal(size=(2, h, h + 1, 3)).astype(np.float32)
    ours = np.asarray(_adaptive_avg_pool(jnp.asarray(x), 2))
    ref = torch.nn.functional.adaptive_avg_pool2d(torch.from_numpy(x).permute(0, 3, 1, 2), 2)
    np.testing.assert_allclose(ours, ref.permute(0, 2, 3, 1).numpy(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "norm,conv_norm", [("batch", "none"), ("layer", "none"), ("batch", "batch")]
)
def test_same_network_as_the_torch_twin(norm, conv_norm, rng):
    """The benchmark's PyTorch network computes what jaxell's does, in both modes (with the
    batch-norm after every convolution of the ``cpu`` preset too: torchvision's ``vgg*_bn``)."""
    torch = pytest.importorskip("torch")
    from benchmarks.train_step import copy_weights, torch_regressor

    cfg = ModelConfig(depth=11, width=0.125, input_size=48, norm=norm, conv_norm=conv_norm)
    model = EllipseRegressor(cfg, seed=1)
    if conv_norm == "batch":  # statistics and affine parameters away from 0 and 1
        for n in model.conv_norms:
            c = n.scale.shape[0]
            n.scale[...] = jnp.asarray(rng.uniform(0.5, 1.5, c), jnp.float32)
            n.bias[...] = jnp.asarray(rng.normal(0, 0.1, c), jnp.float32)
            n.mean[...] = jnp.asarray(rng.normal(0, 0.1, c), jnp.float32)
            n.var[...] = jnp.asarray(rng.uniform(0.5, 2.0, c), jnp.float32)
    net = torch_regressor(cfg)
    copy_weights(model, net)
    x = rng.uniform(0, 1, (4, 48, 48, 3)).astype(np.float32)
    tx = torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
    # Eval first: a train-mode pass updates the running statistics, and torch's running
    # variance is the unbiased one (n / (n - 1)), flax's the biased one.
    for train in (False, True):
        model.train() if train else model.eval()
        net.train(train)
        with torch.no_grad():
            ref = net(tx).numpy()
        np.testing.assert_allclose(np.asarray(forward(model, jnp.asarray(x))), ref, atol=1e-4)


def test_init_weights_from_a_torchvision_state_dict(tmp_path, rng):
    torch = pytest.importorskip("torch")
    from benchmarks.train_step import torch_regressor

    cfg = ModelConfig(depth=11, width=0.125, input_size=32)
    net = torch_regressor(cfg)
    # torchvision's vgg state_dict names: features.{i}.weight / .bias, classifier.* (ignored).
    sd = {k: v for k, v in net.state_dict().items() if k.startswith("features.")}
    sd["classifier.0.weight"] = torch.zeros(3, 3)
    torch.save(sd, tmp_path / "vgg.pth")
    np.savez(tmp_path / "vgg.npz", **{k: v.numpy() for k, v in sd.items()})
    x = rng.uniform(0, 1, (2, 32, 32, 3)).astype(np.float32)
    with torch.no_grad():
        ref = net.features(torch.from_numpy(x.transpose(0, 3, 1, 2).copy())).numpy()
    for f in ("vgg.pth", "vgg.npz"):
        model = EllipseRegressor(cfg, seed=5)
        assert load_torchvision_vgg(model, tmp_path / f) == 8
        got = np.asarray(features(model, jnp.asarray(x)))
        np.testing.assert_allclose(got, ref.transpose(0, 2, 3, 1), atol=2e-5)
    with pytest.raises(ValueError, match="convolutions"):
        load_torchvision_vgg(
            EllipseRegressor(ModelConfig(**{**TINY, "depth": 16}), seed=0),
            tmp_path / "vgg.npz",
        )
    with pytest.raises(ValueError, match="no file"):
        load_torchvision_vgg(model, tmp_path / "missing.pth")


def test_init_weights_from_a_torchvision_vgg_bn_state_dict(tmp_path, rng):
    """A ``vgg*_bn`` file (conv, BatchNorm2d, ReLU: 1-D ``features.{i}.weight`` between the
    convolutions) loads its convolutions and batch-norms; the features match torch's in eval
    mode. Into a model without batch-norms it is refused, naming the layer."""
    torch = pytest.importorskip("torch")
    from benchmarks.train_step import torch_regressor

    cfg = ModelConfig(depth=11, width=0.125, input_size=32, conv_norm="batch")
    net = torch_regressor(cfg).eval()
    with torch.no_grad():  # running statistics and affine parameters away from 0 and 1
        for m in net.features:
            if isinstance(m, torch.nn.BatchNorm2d):
                c = m.num_features
                m.weight.copy_(torch.from_numpy(rng.uniform(0.5, 1.5, c).astype(np.float32)))
                m.bias.copy_(torch.from_numpy(rng.normal(0, 0.1, c).astype(np.float32)))
                m.running_mean.copy_(torch.from_numpy(rng.normal(0, 0.1, c).astype(np.float32)))
                m.running_var.copy_(torch.from_numpy(rng.uniform(0.5, 2, c).astype(np.float32)))
    sd = {k: v for k, v in net.state_dict().items() if k.startswith("features.")}
    assert sum(v.ndim == 1 and k.endswith(".weight") for k, v in sd.items()) == 8  # the BNs
    torch.save(sd, tmp_path / "vgg_bn.pth")
    x = rng.uniform(0, 1, (2, 32, 32, 3)).astype(np.float32)
    with torch.no_grad():
        ref = net.features(torch.from_numpy(x.transpose(0, 3, 1, 2).copy())).numpy()
    model = EllipseRegressor(cfg, seed=5)
    model.eval()
    assert load_torchvision_vgg(model, tmp_path / "vgg_bn.pth") == 8
    got = np.asarray(features(model, jnp.asarray(x)))
    np.testing.assert_allclose(got, ref.transpose(0, 2, 3, 1), atol=2e-5)
    with pytest.raises(ValueError, match=r"batch-norm .*features\.1"):
        load_torchvision_vgg(EllipseRegressor(ModelConfig(**{**cfg.__dict__, "conv_norm": "none"})),
                             tmp_path / "vgg_bn.pth")  # fmt: skip


def _numpy_vgg_features(sd, channels, x_nchw):
    """torchvision's VGG ``features`` written out in NumPy (NCHW, OIHW kernels, cross-correlation,
    ReLU, floor 2×2 max-pool): the oracle of the weight layout without torch."""
    i = 0
    for c in channels:
        if c == "M":
            B, C, H, W = x_nchw.shape
            h, w = H // 2, W // 2
            x_nchw = x_nchw[:, :, : 2 * h, : 2 * w].reshape(B, C, h, 2, w, 2).max(axis=(3, 5))
            i += 1
            continue
        k, b = sd[f"features.{i}.weight"], sd[f"features.{i}.bias"]
        H, W = x_nchw.shape[2:]
        xp = np.pad(x_nchw, ((0, 0), (0, 0), (1, 1), (1, 1)))
        y = sum(
            np.einsum("bihw,oi->bohw", xp[:, :, dy : dy + H, dx : dx + W], k[:, :, dy, dx])
            for dy in range(3)
            for dx in range(3)
        )
        y = y + b[None, :, None, None]
        if f"features.{i + 1}.running_mean" in sd:  # vgg*_bn: Conv2d, BatchNorm2d (eval), ReLU
            bn = lambda name, i=i: sd[f"features.{i + 1}.{name}"][None, :, None, None]
            y = (y - bn("running_mean")) / np.sqrt(bn("running_var") + 1e-5)
            y = y * bn("weight") + bn("bias")
            i += 1
        x_nchw = np.maximum(y, 0.0)
        i += 2  # Conv2d, ReLU
    return x_nchw


def _vgg_state_dict(rng, channels, batch_norm: bool = False) -> dict:
    """A torchvision VGG ``features`` state dict of random weights (``vgg*_bn``'s layout, with
    batch-norm statistics away from 0 and 1, when ``batch_norm``): conv (, BN), ReLU, pools."""
    sd, i, cin = {}, 0, 3
    for c in channels:
        if c == "M":
            i += 1
            continue
        sd[f"features.{i}.weight"] = rng.normal(0, np.sqrt(2 / (9 * cin)), (c, cin, 3, 3))
        sd[f"features.{i}.bias"] = rng.normal(0, 0.1, c)
        if batch_norm:
            sd[f"features.{i + 1}.weight"] = rng.uniform(0.5, 1.5, c)
            sd[f"features.{i + 1}.bias"] = rng.normal(0, 0.1, c)
            sd[f"features.{i + 1}.running_mean"] = rng.normal(0, 0.1, c)
            sd[f"features.{i + 1}.running_var"] = rng.uniform(0.5, 2.0, c)
            sd[f"features.{i + 1}.num_batches_tracked"] = np.array(100)
            i += 1
        cin, i = c, i + 2
    return sd


def test_init_weights_from_an_npz_state_dict(tmp_path, rng):
    """The ``.npz`` branch of ``load_torchvision_vgg`` (no torch needed): torchvision's key
    names and OIHW layout, checked against the NumPy oracle above."""
    cfg = ModelConfig(**TINY)
    sd = _vgg_state_dict(rng, cfg.channels)
    sd["classifier.0.weight"] = np.zeros((3, 3))  # ignored, as torchvision's classifier
    np.savez(tmp_path / "vgg.npz", **{k: v.astype(np.float32) for k, v in sd.items()})
    model = EllipseRegressor(cfg, seed=5)
    assert load_torchvision_vgg(model, tmp_path / "vgg.npz") == 8
    x = rng.uniform(0, 1, (2, 32, 32, 3))
    ref = _numpy_vgg_features(sd, cfg.channels, x.transpose(0, 3, 1, 2))
    got = np.asarray(features(model, jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(got, ref.transpose(0, 2, 3, 1), rtol=1e-4, atol=1e-4)
    bad = dict(sd, **{"features.0.weight": sd["features.0.weight"][:, :2]})
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match=r"features\.0\.weight has shape"):
        load_torchvision_vgg(EllipseRegressor(cfg, seed=0), tmp_path / "bad.npz")


def test_init_weights_from_an_npz_vgg_bn_state_dict(tmp_path, rng):
    """A ``vgg*_bn`` state dict (torchvision's layout: conv, BatchNorm2d, ReLU, so 1-D
    ``features.{i}.weight`` between the convolutions, and ``num_batches_tracked``) in the
    ``.npz`` branch: convolutions and batch-norms loaded, features as the NumPy oracle's in eval
    mode; refused by a model without batch-norms. No torch needed."""
    cfg = ModelConfig(**{**TINY, "conv_norm": "batch"})
    sd = _vgg_state_dict(rng, cfg.channels, batch_norm=True)
    np.savez(tmp_path / "vgg_bn.npz", **{k: v.astype(np.float32) for k, v in sd.items()})
    model = EllipseRegressor(cfg, seed=5)
    model.eval()
    assert load_torchvision_vgg(model, tmp_path / "vgg_bn.npz") == 8
    x = rng.uniform(0, 1, (2, 32, 32, 3))
    ref = _numpy_vgg_features(sd, cfg.channels, x.transpose(0, 3, 1, 2))
    got = np.asarray(features(model, jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(got, ref.transpose(0, 2, 3, 1), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"batch-norm .*features\.1"):
        load_torchvision_vgg(EllipseRegressor(ModelConfig(**TINY)), tmp_path / "vgg_bn.npz")


@pytest.mark.parametrize("h", [1, 2, 3, 5, 8])
def test_adaptive_pool_known_bins(h, rng):
    """torch's documented bins (start ⌊i·n/2⌋, end ⌈(i+1)·n/2⌉), written out: no torch needed."""
    x = rng.normal(size=(2, h, h + 1, 3))
    bins = lambda n: [(0, -(-n // 2)), (n // 2, n)]
    ref = np.stack(
        [
            np.stack([x[:, a:b, c:d].mean(axis=(1, 2)) for c, d in bins(h + 1)], 1)
            for a, b in bins(h)
        ],
        1,
    )
    np.testing.assert_allclose(np.asarray(_adaptive_avg_pool(jnp.asarray(x), 2)), ref, atol=1e-12)


def test_bfloat16_features_stay_close(rng):
    cfg = ModelConfig(**TINY)
    m32 = EllipseRegressor(cfg, seed=0)
    m16 = EllipseRegressor(ModelConfig(**TINY, dtype="bfloat16"), seed=0)
    x = _images(rng, 2, 32)
    a, b = np.asarray(features(m32, x)), np.asarray(features(m16, x))
    assert b.dtype == np.float32
    assert np.abs(a - b).max() <= 0.05 * np.abs(a).max()


# Chunks of the im2col convolution: whole images grouped (default), 3 of 6 rows, single rows.
@pytest.mark.parametrize("chunk_rows", [None, 3, 1])
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_im2col_and_xla_convolutions_agree_with_gradients(dtype, chunk_rows, rng, monkeypatch):
    from jaxell.nn import model
    from jaxell.nn.model import conv3x3

    x = jnp.asarray(rng.normal(size=(2, 6, 6, 5)), jnp.dtype(dtype))
    k = jnp.asarray(rng.normal(size=(3, 3, 5, 4)), jnp.float32)
    g = jnp.asarray(rng.normal(size=(2, 6, 6, 4)), jnp.float32)
    if chunk_rows is not None:  # bytes of `chunk_rows` rows of x's im2col matrix
        monkeypatch.setattr(model, "_CHUNK_BYTES", chunk_rows * 6 * 9 * 5 * x.dtype.itemsize)
    images, rows = model._chunking(x)
    assert (images, rows) == {None: (2, 6), 3: (1, 3), 1: (1, 1)}[chunk_rows]

    @jax.jit
    def both(x, k):
        out = {}
        for impl in ("xla", "im2col"):
            f = lambda x, k, impl=impl: jnp.sum(conv3x3(x, k, impl) * g)
            out[impl] = (conv3x3(x, k, impl), *jax.grad(f, argnums=(0, 1))(x, k))
        return out

    r = both(x, k)
    tol = 1e-4 if dtype == "float32" else 3e-2
    for a, b in zip(r["xla"], r["im2col"], strict=True):
        assert a.dtype == b.dtype
        a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
        assert np.abs(a - b).max() <= tol * np.abs(a).max()
    # An independent reference: the sum over the 3×3 window, written out.
    xp = np.pad(np.asarray(x, np.float64), ((0, 0), (1, 1), (1, 1), (0, 0)))
    kk = np.asarray(k.astype(x.dtype), np.float64)
    ref = sum(
        np.einsum("bhwc,co->bhwo", xp[:, i : i + 6, j : j + 6], kk[i, j])
        for i in range(3)
        for j in range(3)
    )
    got = np.asarray(r["im2col"][0], np.float64)
    assert np.abs(got - ref).max() <= (1e-5 if dtype == "float32" else 1e-2) * np.abs(ref).max()


def test_shared_network_heads_are_slices_of_the_last_layers(rng):
    """With ``objects=3``, image i's outputs are head obj[i]'s: computed by hand from the MLP's
    64 features and the slices of the last two head layers that belong to that object."""
    cfg = ModelConfig(**TINY, objects=3)
    model = EllipseRegressor(cfg, seed=2)
    model.eval()
    x = _images(rng, 4, 32)
    obj = jnp.asarray([2, 0, 1, 2], jnp.int32)
    out = np.asarray(nnx.jit(lambda m, x, o: m(x, o))(model, x, obj))

    def hidden(m, x):
        f = _adaptive_avg_pool(m.features(x), 2)
        h = jnp.transpose(f, (0, 3, 1, 2)).reshape(f.shape[0], -1)
        for layer in m.mlp:
            h = layer(h)
        return h

    h = np.asarray(nnx.jit(hidden)(model, x), np.float64)

    def head(layers, width, k):
        a = np.maximum(h @ np.asarray(layers[0].kernel[...]) + np.asarray(layers[0].bias[...]), 0)
        w = np.asarray(layers[1].kernel[...])[:, k * width : (k + 1) * width]
        return a @ w + np.asarray(layers[1].bias[...])[k * width : (k + 1) * width]

    for i, k in enumerate(np.asarray(obj)):
        shape = 1 / (1 + np.exp(-head(model.shape_head, 4, k)[i]))
        np.testing.assert_allclose(out[i, :4], shape, atol=1e-5)
        np.testing.assert_allclose(out[i, 4], np.tanh(head(model.angle_head, 1, k)[i]), atol=1e-5)
    with pytest.raises(ValueError, match="obj is required"):
        model(x)
    with pytest.raises(ValueError, match="objects"):
        ModelConfig(**TINY, objects=0)
