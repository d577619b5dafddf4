"""jaxell.nn.parallel: the data-parallel step, and jaxell.nn.model.batch_norm against flax."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxell.nn.model import batch_norm
from jaxell.nn.parallel import cross_device_sum, data_devices, sum_across_devices
from jaxell.testing import run_on_cpu_devices


@pytest.mark.parametrize("shape", [(6, 5, 4, 16), (7, 32)])
def test_batch_norm_is_flax_batch_norm(shape):
    """Outside a data-parallel step ``batch_norm`` is ``nnx.BatchNorm`` (torch's defaults as
    the model builds them): outputs, gradients and running statistics in training mode, the
    outputs in evaluation mode."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(2.0, 3.0, shape), jnp.float32)
    C = shape[-1]

    def make():
        n = nnx.BatchNorm(C, momentum=0.9, epsilon=1e-5, rngs=nnx.Rngs(0))
        n.scale[...] = jnp.asarray(rng.uniform(0.5, 1.5, C), jnp.float32)
        n.bias[...] = jnp.asarray(rng.normal(size=C), jnp.float32)
        n.mean[...] = jnp.asarray(rng.normal(size=C), jnp.float32)
        n.var[...] = jnp.asarray(rng.uniform(0.5, 2.0, C), jnp.float32)
        return n

    start = make()
    ours, flax_ = nnx.clone(start), nnx.clone(start)
    for n in (start, ours, flax_):
        n.train()
    y_ours, y_flax = batch_norm(ours, x), flax_(x)
    np.testing.assert_allclose(y_ours, y_flax, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ours.mean[...], flax_.mean[...], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours.var[...], flax_.var[...], rtol=1e-5)
    assert not np.allclose(ours.mean[...], start.mean[...])  # the statistics moved
    # Gradients (each on a copy made inside the differentiated function: NNX lets a trace
    # update only the statistics it created).
    w = jnp.asarray(rng.normal(size=shape), jnp.float32)
    grad = lambda f: jax.grad(lambda x: jnp.sum(f(nnx.clone(start), x) * w))(x)
    g_ours, g_flax = grad(batch_norm), grad(lambda n, x: n(x))
    np.testing.assert_allclose(g_ours, g_flax, rtol=1e-4, atol=1e-5 * float(jnp.abs(g_flax).max()))
    ours.eval()
    flax_.eval()
    np.testing.assert_allclose(batch_norm(ours, x), flax_(x), rtol=1e-5, atol=1e-6)


def test_outside_a_data_parallel_step_the_sum_is_the_identity():
    x = jnp.arange(6.0).reshape(2, 3)
    assert data_devices() == 1
    np.testing.assert_array_equal(cross_device_sum(x), x)
    tree = {"a": x, "b": jnp.float32(2.0)}
    out = sum_across_devices(tree)
    np.testing.assert_array_equal(out["a"], x)
    assert float(out["b"]) == 2.0


_TWO = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np
    from flax import nnx
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from jaxell.nn.model import EllipseRegressor, ModelConfig
    from jaxell.nn.parallel import data_parallel, sum_across_devices

    assert len(jax.devices()) == 2
    cfg = ModelConfig(depth=11, width=0.25, input_size=32, conv_norm="batch")
    model = EllipseRegressor(cfg, seed=1)
    model.train()
    graph, params, stats = nnx.split(model, nnx.Param, ...)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(0, 1, (8, 32, 32, 3)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(8, 5)), jnp.float32)

    def loss(p, s, x, w):
        m = nnx.merge(graph, p, s, copy=True)
        return jnp.sum(m(x) * w), nnx.split(m, nnx.Param, ...)[2]

    def local(state, x, w):
        (l, s2), g = jax.value_and_grad(loss, has_aux=True)(state[0], state[1], x, w)
        g, l = sum_across_devices((g, l))
        return (g, s2), l

    results = {}
    for n in (1, 2):
        mesh = Mesh(np.array(jax.devices()[:n]), ("data",))
        put = lambda a, spec: jax.device_put(a, NamedSharding(mesh, spec))
        step = data_parallel(local, mesh, donate_state=False)
        (g, s2), l = step((params, stats), put(x, P("data")), put(w, P("data")))
        results[n] = [np.asarray(v) for v in jax.tree.leaves((g, s2))], float(l)
    (a, la), (b, lb) = results[1], results[2]
    # Relative to each leaf's scale, or to 1e-2 of the largest gradient for the leaves that
    # are zero but for rounding (the biases just before a batch-norm).
    top = max(float(np.abs(u).max()) for u in a)
    err = [float(np.abs(u - v).max() / max(np.abs(u).max(), 1e-2 * top)) for u, v in zip(a, b)]
    print(json.dumps({"err": err, "loss": [la, lb]}))
    """
)


def test_two_devices_compute_the_one_device_gradients_and_statistics():
    """A ``data_parallel`` step over two devices (each half of the batch, batch-norm
    statistics of the whole batch) gives the one-device step's gradients, loss and running
    statistics."""
    out = run_on_cpu_devices(_TWO, devices=2)
    la, lb = out["loss"]
    assert abs(la - lb) <= 1e-5 * max(1.0, abs(la))
    assert max(out["err"]) < 3e-4, out  # float32 sums in another order: ~1e-5 (the zeros: 1.5e-4)
