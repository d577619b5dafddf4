"""Process setup for jaxell's command-line programs: one XLA device per CPU core, and the
persistent compilation cache (``jaxell.cache``).

XLA:CPU runs each operation of a program over one shared pool of threads. The regressor's
training step at the ``cpu`` preset (VGG-11 ×0.25 on 64 px crops, batch 16) is a chain of small
operations, and the pool's threads meet at every one of them. Data parallelism over one CPU
device per core does not pay that: each device runs its half of the batch on its own thread,
and ``jaxell.nn.train.Trainer`` shards its batch over the devices (the same global batch,
batch-norm statistics over all of it, the gradients summed across devices). Measured on a
2-core AMD EPYC (AVX2), rounds of ten consecutive steps of the `cpu` preset (``python -m
benchmarks.train_step --depth 11 --width 0.25 --sizes 64 --batch 16 --conv-norm batch
--precisions float32 --steps 10 --repeats 5 --devices 1``, then ``2``): 206 against 301
images/s. Programs that are not sharded (prediction, localisation) run on the first device as
before.

``configure_cli()`` is what every ``python -m experiments.<name>``, ``jaxell …``,
``python -m jaxell.nn.train`` and ``python -m jaxell.data.synth`` calls before its first JAX
operation. The library itself, the benchmarks and the tests do not: a library should not change
a process's devices unasked.

``$JAXELL_CPU_DEVICES`` sets the number of CPU devices (``1``: the XLA default, one device
using every core); a ``--xla_force_host_platform_device_count`` in ``$XLA_FLAGS`` is left as
the user set it. In a multi-process run on one host (``$JAXELL_NUM_PROCESSES``, see
``jaxell.pipeline.distributed``) each process takes its share of the cores.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from jaxell.cache import enable_compilation_cache

__all__ = ["configure_cli", "cpu_device_per_core", "usable_cores"]


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cpu_device_per_core(n: int | None = None) -> int | None:
    """Ask JAX for ``n`` CPU devices (default: ``$JAXELL_CPU_DEVICES``, else one per usable core,
    divided among the processes of a one-host multi-process run) and return ``n``; None when
    ``$XLA_FLAGS`` already sets the count (left as it is).

    Call it before the process's first JAX operation (``RuntimeError`` after: JAX fixes its
    devices when it starts its backends).
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if n is None:
        env = os.environ.get("JAXELL_CPU_DEVICES", "").strip()
        if env:
            try:
                n = int(env)
            except ValueError:
                raise ValueError(f"JAXELL_CPU_DEVICES must be an integer, got {env!r}") from None
        else:
            processes = int(os.environ.get("JAXELL_NUM_PROCESSES", "1") or 1)
            n = usable_cores() // max(1, processes)
    if n < 1:
        raise ValueError(f"the number of CPU devices must be ≥ 1, got {n}")
    jax.config.update("jax_num_cpu_devices", int(n))
    return int(n)


def configure_cli() -> Path | None:
    """One CPU device per core (``cpu_device_per_core``) and the persistent compilation cache
    (``jaxell.cache.enable_compilation_cache``); returns the cache folder (None: off)."""
    cpu_device_per_core()
    return enable_compilation_cache()
