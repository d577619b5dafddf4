"""Data-parallel training steps: each device runs the step on its shard of the batch
(``shard_map`` over the mesh's ``"data"`` axis), the devices meet only where the arithmetic
needs the whole batch.

A step written for one device's shard (``data_parallel``'s ``local_step``) sums, rather than
averages, over its samples, and calls ``cross_device_sum`` where it needs a total over the
whole batch: the batch-norm statistics (``jaxell.nn.model.batch_norm``, in the forward pass
and, through its gradient, in the backward pass) and, once at the end, the gradients with the
loss and the sample count (``sum_across_devices``, one all-reduce for all of them). Every
device then applies the same update to its copy of the parameters. Outside ``data_parallel``
``cross_device_sum`` is the identity: the same model code runs on one device unchanged.

The sums are ``jax.lax.psum``: XLA's all-reduce, ~23 of them in the ``cpu`` preset's step
(a forward and a backward one per batch-norm, one for the gradients with the loss). A native
sum (a spinning barrier in shared memory between the devices' threads) was tried
and was not faster in the whole step (0.96 [0.90, 1.01] and 0.97 [0.90, 1.07] of psum's
speed, median of 20 alternated rounds [10–90 %], two runs of that version's
``benchmarks.train_step``, 2026-12-21), so it is not kept.

``jit_flat_state`` (the state through ``jit`` as a flat list of arrays) is used by the steps
of ``jaxell.nn.train`` and ``benchmarks.train_step``.
"""

from __future__ import annotations

import contextlib
import functools
import threading

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = [
    "data_parallel",
    "cross_device_sum",
    "sum_across_devices",
    "data_devices",
    "jit_flat_state",
]

AXIS = "data"


class _Trace(threading.local):
    """The number of devices of the ``data_parallel`` step being traced on this thread."""

    def __init__(self):
        self.stack = []


_TRACE = _Trace()


def data_devices() -> int:
    """The number of devices the batch is split over in the ``data_parallel`` step being
    traced (1 outside one)."""
    return _TRACE.stack[-1] if _TRACE.stack else 1


def cross_device_sum(x):
    """``x`` summed over the devices of the ``data_parallel`` step being traced (float32,
    any shape; every device gets the same value); ``x`` itself outside one.

    Differentiable: the gradient of a total that every device uses is the sum of the
    devices' cotangents, summed the same way."""
    if data_devices() == 1:
        return x

    @jax.custom_vjp
    def total(v):
        return jax.lax.psum(v, AXIS)

    total.defvjp(lambda v: (jax.lax.psum(v, AXIS), None), lambda _, g: (jax.lax.psum(g, AXIS),))
    return total(x.astype(jnp.float32))


def sum_across_devices(tree):
    """Every leaf of ``tree`` (float32 arrays) summed over the devices in one all-reduce (of
    all the leaves): a step's gradients, loss and counts; ``tree`` itself outside a step. Not
    for differentiating through (``cross_device_sum`` is)."""
    tree = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), tree)
    return tree if data_devices() == 1 else jax.lax.psum(tree, AXIS)


@contextlib.contextmanager
def _tracing(n: int):
    _TRACE.stack.append(n)
    try:
        yield
    finally:
        _TRACE.stack.pop()


def jit_flat_state(fn, *, donate_state: bool = False, out_shardings=None):
    """``jax.jit(fn)`` for ``fn(state, *args) -> (state, *rest)`` whose state is a pytree of
    NNX variables (``nnx.State``), passed through the jitted program as a flat list of arrays.

    Calling a jitted function flattens and rebuilds its NNX arguments and results in Python
    at every call: 2.6–5.5 ms for the ``cpu`` preset's training state (179 arrays) against
    0.4–0.5 ms for the same arrays as a list (one identity program each, lab script, two runs,
    2026-12-21), host time that competes with the devices' threads for the cores. Here the host
    flattens (0.4 ms) and rebuilds (0.7 ms) the state itself, once, and the program sees arrays.
    In the whole pipelined step the difference was inside the noise (jaxell / torch 0.820
    against 0.825 median of 20 alternated rounds, lab A/B): it frees host time, measured
    alone, not a measured step speed-up.
    ``donate_state``: the input state's buffers are donated; ``out_shardings``: of every
    result."""
    jitted = {}

    def flat(leaves, treedef, *args):
        out = fn(jax.tree.unflatten(treedef, leaves), *args)
        return (jax.tree.leaves(out[0]), *out[1:])

    @functools.wraps(fn)
    def run(state, *args):
        leaves, treedef = jax.tree.flatten(state)
        if treedef not in jitted:
            jitted[treedef] = jax.jit(
                flat, static_argnums=1, donate_argnums=(0,) if donate_state else (),
                out_shardings=out_shardings,
            )  # fmt: skip
        out = jitted[treedef](leaves, treedef, *args)
        return (jax.tree.unflatten(treedef, out[0]), *out[1:])

    return run


def data_parallel(local_step, mesh: Mesh, *, donate_state: bool = True):
    """The jitted step ``run(state, *batch) -> (state, *results)`` of ``local_step(state,
    *shard) -> (state, *results)`` run on every device of ``mesh`` (axis ``"data"``): the state
    replicated, every leaf of ``batch`` split along its first axis, the results replicated
    (``local_step`` makes them equal on every device: totals from ``cross_device_sum``).

    On a one-device mesh ``local_step`` runs on the whole batch, as it is. Traced and run
    under ``jax.set_mesh(mesh)`` (the native convolution of ``jaxell.nn.model`` then runs per
    device, one thread each)."""
    n = int(mesh.shape[AXIS])
    if n == 1:
        body = local_step
    else:

        def local(state, *batch):
            with _tracing(n):
                return local_step(state, *batch)

        def body(state, *batch):
            specs = (PartitionSpec(), *(PartitionSpec(AXIS),) * len(batch))
            return jax.shard_map(
                local, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(), check_vma=False
            )(state, *batch)

    replicated = NamedSharding(mesh, PartitionSpec())
    jitted = jit_flat_state(body, donate_state=donate_state, out_shardings=replicated)

    @functools.wraps(local_step)
    def run(state, *batch):
        with jax.set_mesh(mesh):
            return jitted(state, *batch)

    return run
