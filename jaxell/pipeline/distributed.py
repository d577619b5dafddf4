"""Several processes, one result: jobs sharded across ``jax.distributed`` processes, gathered on
process 0, which alone writes the results.

jaxell's jobs are independent per item — one network per object instance, one RANSAC per
frame — so a multi-process run gives each process a share of the items (``shard``:
round-robin, item ``i`` to process ``i mod P``), each process computes its share on its own
devices (``jax.local_devices()``; no collective inside a job), and the results are gathered
(``gather``: pickled, exchanged with ``jax.experimental.multihost_utils.process_allgather``
over JAX's CPU collectives, gloo) back into the items' order (``map_resumable``: jobs that
resume, the finished ones skipped and each saved as it is done). Process 0 alone writes files
(``is_writer``), the trained networks' checkpoints included: another process trains its networks
in memory and sends their states (``jaxell.pipeline.training.PendingRun``), so ``--out`` need
only be on process 0's host; the input data must be readable by every process (``on_writer``:
a value, e.g. a rendered dataset, computed by process 0 alone and sent to the others).

``initialize`` joins the run described by its arguments or the environment:
``JAXELL_COORDINATOR`` (``host:port`` of process 0), ``JAXELL_NUM_PROCESSES``,
``JAXELL_PROCESS_ID`` (or JAX's own detection: Slurm, Open MPI, …, with
``JAXELL_COORDINATOR=auto``); with none of them it is one process and does nothing.
Every process stops by itself: JAX's coordination service ends the others (heartbeats,
``heartbeat_s``) when one dies, and ``launch`` — N processes of one command on this host —
kills the rest when one fails and all at ``timeout_s``.
"""

from __future__ import annotations

import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

__all__ = [
    "Cluster",
    "initialize",
    "add_arguments",
    "from_arguments",
    "process_index",
    "process_count",
    "is_writer",
    "shard",
    "gather",
    "allgather",
    "map_sharded",
    "map_resumable",
    "on_writer",
    "broadcast",
    "barrier",
    "launch",
    "free_port",
    "ENV",
]

#: The environment variables ``initialize`` reads (and ``launch`` sets).
ENV = ("JAXELL_COORDINATOR", "JAXELL_NUM_PROCESSES", "JAXELL_PROCESS_ID")


class Cluster:
    """Where this process stands: ``index`` of ``count`` processes (``0`` of ``1`` alone)."""

    def __init__(self, index: int = 0, count: int = 1):
        self.index, self.count = int(index), int(count)

    def __repr__(self) -> str:
        return f"Cluster(index={self.index}, count={self.count})"


def _int(name: str, value) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an integer, got {value!r}") from None


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    timeout_s: int = 120,
    heartbeat_s: int = 20,
) -> Cluster:
    """Join a multi-process run (module docstring); arguments override the environment.

    **Arguments:** `coordinator`: ``host:port`` of process 0 (``"auto"``: JAX's cluster
    detection); `num_processes`, `process_id`; `timeout_s`: how long to wait for every process
    to join; `heartbeat_s`: how soon a dead process is noticed (the others then stop).

    **Returns:** the ``Cluster``. Call it before any JAX computation. ``ValueError`` naming the
    argument (or variable) for inconsistent values.
    """
    env = os.environ
    coordinator = coordinator or env.get("JAXELL_COORDINATOR") or None
    if num_processes is None and env.get("JAXELL_NUM_PROCESSES"):
        num_processes = _int("JAXELL_NUM_PROCESSES", env["JAXELL_NUM_PROCESSES"])
    if process_id is None and env.get("JAXELL_PROCESS_ID"):
        process_id = _int("JAXELL_PROCESS_ID", env["JAXELL_PROCESS_ID"])
    if coordinator is None and num_processes in (None, 1):
        return Cluster()
    import jax

    # Collectives between CPU processes (the gathers) go through gloo.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator == "auto":
        jax.distributed.initialize(
            initialization_timeout=timeout_s, heartbeat_timeout_seconds=heartbeat_s
        )
    else:
        if coordinator is None or num_processes is None or process_id is None:
            raise ValueError(
                "a multi-process run needs the coordinator (host:port), the number of processes "
                f"and this process's id; got coordinator={coordinator!r}, "
                f"num_processes={num_processes!r}, process_id={process_id!r}"
            )
        if not num_processes >= 1 or not 0 <= process_id < num_processes:
            raise ValueError(
                f"process_id must be in [0, num_processes); got {process_id} of {num_processes}"
            )
        if ":" not in coordinator:
            raise ValueError(f"coordinator must be host:port, got {coordinator!r}")
        jax.distributed.initialize(
            coordinator,
            num_processes,
            process_id,
            initialization_timeout=timeout_s,
            heartbeat_timeout_seconds=heartbeat_s,
            shutdown_timeout_seconds=heartbeat_s,
        )
    return Cluster(jax.process_index(), jax.process_count())


def add_arguments(parser) -> None:
    """The command-line flags of a multi-process run (defaults: the environment, ``ENV``)."""
    g = parser.add_argument_group("multi-process run (jax.distributed; default: one process)")
    g.add_argument("--coordinator", help="host:port of process 0 (env JAXELL_COORDINATOR)")
    g.add_argument("--num-processes", type=int, help="processes in all (JAXELL_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, help="this process, 0 … n−1 (JAXELL_PROCESS_ID)")


def from_arguments(args) -> Cluster:
    """``initialize`` from the flags of ``add_arguments``."""
    return initialize(args.coordinator, args.num_processes, args.process_id)


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_writer() -> bool:
    """Whether this process writes results (process 0; the only one when alone)."""
    return process_index() == 0


def shard(n: int) -> list[int]:
    """The indices of ``n`` items this process computes: ``i`` with ``i mod P == p``."""
    return list(range(process_index(), n, process_count()))


def allgather(obj) -> list:
    """Every process's ``obj`` (any picklable object), on every process, by process index."""
    if process_count() == 1:
        return [obj]
    from jax.experimental import multihost_utils

    blob = np.frombuffer(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([blob.size], np.int64)))
    sizes = sizes.reshape(-1)
    padded = np.zeros(int(sizes.max()), np.uint8)
    padded[: blob.size] = blob
    blobs = np.asarray(multihost_utils.process_allgather(padded))
    return [pickle.loads(blobs[p, : int(sizes[p])].tobytes()) for p in range(len(sizes))]


def gather(values: Sequence, n: int) -> list:
    """The results of all processes, back in item order: ``values`` are this process's results
    for its ``shard(n)``; returns the ``n`` results on every process (pickled and exchanged,
    so any picklable object goes)."""
    if process_count() == 1:
        return list(values)
    values = list(values)
    if len(values) != len(shard(n)):
        raise ValueError(f"gather: {len(values)} values for a shard of {len(shard(n))} items")
    out: list = [None] * n
    for p, part in enumerate(allgather(values)):
        for i, v in zip(range(p, n, process_count()), part, strict=True):
            out[i] = v
    return out


def map_sharded(fn: Callable, items: Sequence) -> list:
    """``[fn(x) for x in items]`` with the items sharded across the processes (``shard``) and
    the results gathered (``gather``) on every process."""
    return gather([fn(items[i]) for i in shard(len(items))], len(items))


def map_resumable(
    items: Sequence,
    cached: Callable,
    run: Callable,
    save: Callable,
    *,
    desc: str = "jobs",
    unit: str = "job",
) -> list | None:
    """``[cached(x) or save(run(x)) for x in items]``, resumable and sharded: process 0's
    ``cached(x)`` (a finished item's value, or None) decides which items are left; each
    process runs its share of them (``shard``, a progress bar titled ``desc``); the process
    that writes calls ``save(result)``, which writes it and returns the item's value — alone as
    each finishes (a later run resumes after it), else once gathered. Returns the values in
    item order on the process that writes, None on the others."""
    from tqdm import tqdm

    done = broadcast({i: v for i, x in enumerate(items) if (v := cached(x)) is not None})
    todo = [i for i in range(len(items)) if i not in done]
    mine, values = [], dict(done)
    for k in tqdm(shard(len(todo)), desc=desc, unit=unit):
        result = run(items[todo[k]])
        if process_count() == 1:
            values[todo[k]] = save(result)
        mine.append(result)
    finished = gather(mine, len(todo))
    if process_count() > 1 and is_writer():
        values.update({i: save(r) for i, r in zip(todo, finished, strict=True)})
    barrier("jaxell.pipeline.distributed.map_resumable")
    return [values[i] for i in range(len(items))] if is_writer() else None


def on_writer(fn: Callable):
    """``fn()`` computed by process 0 alone (e.g. a dataset it renders), its value on every
    process; a ``ValueError`` it raises is raised on every process (with its message)."""
    if is_writer():
        try:
            value = (fn(), None)
        except ValueError as e:
            value = (None, str(e))
    value, error = broadcast(value if is_writer() else None)
    if error is not None:
        raise ValueError(error)
    return value


def broadcast(value):
    """Process 0's ``value`` on every process (what it decided: e.g. which items are left)."""
    if process_count() == 1:
        return value
    return allgather(value if process_index() == 0 else None)[0]


def barrier(name: str) -> None:
    """Wait until every process gets here (no-op alone)."""
    if process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


# ----------------------------------------------------------------------------- launching


def free_port() -> int:
    """A TCP port free on localhost now (for the coordinator of ``launch``)."""
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


#: Run first in each launched process: stop when the launcher dies, however it dies (Linux
#: ``prctl(PR_SET_PDEATHSIG)``, kept across ``exec``), then become the command. (Not a
#: ``preexec_fn``: forking a process that runs JAX's threads is unsafe.)
_TRAMPOLINE = """
import ctypes, os, signal, sys
try:
    ctypes.CDLL(None).prctl(1, signal.SIGTERM)
except (OSError, AttributeError):
    pass
if os.getppid() != int(os.environ["JAXELL_LAUNCHER_PID"]):
    sys.exit(1)
os.execv(sys.executable, [sys.executable] + sys.argv[1:])
"""


def _raise_exit(signum, frame):
    raise SystemExit(128 + signum)


def _stop(procs: list[subprocess.Popen], wait_s: float, term_s: float = 5.0) -> None:
    """Give the processes still alive ``wait_s`` to stop by themselves, then terminate their
    process groups (SIGTERM), and kill what is left ``term_s`` later (SIGKILL)."""

    def wait(seconds):
        t0 = time.monotonic()
        while any(p.poll() is None for p in procs) and time.monotonic() - t0 < seconds:
            time.sleep(0.05)

    wait(wait_s)
    for sig, then in ((signal.SIGTERM, term_s), (signal.SIGKILL, None)):
        for p in procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
        if then is not None:
            wait(then)
    for p in procs:
        p.wait()


def launch(
    argv: Sequence[str],
    processes: int,
    *,
    timeout_s: float = 600.0,
    grace_s: float = 10.0,
    env: dict | None = None,
    cwd=None,
    log_dir=None,
) -> list[int]:
    """Run ``python argv…`` as ``processes`` processes of one multi-process run on this host.

    Each gets ``JAXELL_COORDINATOR=localhost:<free port>``, ``JAXELL_NUM_PROCESSES`` and its
    ``JAXELL_PROCESS_ID`` (read by ``initialize``), in its own process group. When one exits
    with an error the others get ``grace_s`` to stop by themselves (JAX's coordination service
    ends them) and are then terminated, and killed 5 s later if need be (with their children);
    at ``timeout_s`` all are; so are they when the launcher gets SIGTERM or dies (Linux: each
    child is told to stop when its parent dies). ``log_dir``: each process's
    output goes to ``log_dir/process_<i>.log`` (default: inherited). **Returns:** the exit
    codes (negative: the signal that ended it).
    """
    if not (isinstance(processes, int) and processes >= 1):
        raise ValueError(f"processes must be an integer >= 1, got {processes!r}")
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be positive, got {timeout_s}")
    port = free_port()
    procs, logs = [], []
    # A SIGTERM to the launcher stops its processes too (the finally below runs).
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_exit) if main else None
    try:
        for i in range(processes):
            e = dict(os.environ if env is None else env)
            e.update(
                JAXELL_COORDINATOR=f"localhost:{port}",
                JAXELL_NUM_PROCESSES=str(processes),
                JAXELL_PROCESS_ID=str(i),
                JAXELL_LAUNCHER_PID=str(os.getpid()),
            )
            out = None
            if log_dir is not None:
                os.makedirs(log_dir, exist_ok=True)
                out = open(os.path.join(log_dir, f"process_{i}.log"), "wb")  # noqa: SIM115
                logs.append(out)
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", _TRAMPOLINE, *argv], env=e, cwd=cwd, stdout=out,
                    stderr=out, start_new_session=True,
                )
            )  # fmt: skip
        t0 = time.monotonic()
        while any(p.poll() is None for p in procs):
            if any(p.poll() not in (None, 0) for p in procs):
                _stop(procs, grace_s)
                break
            if time.monotonic() - t0 > timeout_s:
                _stop(procs, 0.0, term_s=min(grace_s, 5.0))
                break
            time.sleep(0.1)
    finally:
        _stop(procs, 0.0, term_s=0.0)  # nothing left running, whatever ended the loop
        for f in logs:
            f.close()
        if main:
            signal.signal(signal.SIGTERM, previous)
    return [p.returncode for p in procs]
