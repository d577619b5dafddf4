"""``jaxell.pipeline.distributed``: two local CPU processes give the results of one, and every
process stops by itself (bounded time, nothing left running) when one fails or hangs."""

import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from jaxell.pipeline import distributed as dist

ROOT = Path(__file__).resolve().parents[2]


def test_one_process_is_the_identity():
    c = dist.initialize()
    assert (c.index, c.count) == (0, 1) and dist.is_writer()
    assert dist.shard(5) == [0, 1, 2, 3, 4]
    assert dist.gather(["a", "b"], 2) == ["a", "b"]
    assert dist.map_sharded(lambda x: x * x, [1, 2, 3]) == [1, 4, 9]
    assert dist.broadcast({"k": 1}) == {"k": 1} and dist.allgather(7) == [7]
    dist.barrier("alone")


def test_one_process_resumable_jobs_skip_the_finished_ones():
    """``map_resumable`` alone: a finished item is not run; each other one is run, then saved
    (as it finishes), and its value is what ``save`` returns."""
    calls = []
    cached = lambda x: "done b" if x == "b" else None
    run = lambda x: calls.append(("run", x)) or f"result {x}"
    save = lambda r: calls.append(("save", r)) or f"value of {r}"
    got = dist.map_resumable(["a", "b", "c"], cached, run, save)
    assert got == ["value of result a", "done b", "value of result c"]
    assert calls == [("run", "a"), ("save", "result a"), ("run", "c"), ("save", "result c")]
    assert dist.on_writer(lambda: 42) == 42

    def bad():
        raise ValueError("no dataset here")

    with pytest.raises(ValueError, match="no dataset here"):
        dist.on_writer(bad)


def test_bad_setups_name_the_argument(monkeypatch):
    monkeypatch.setenv("JAXELL_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAXELL_NUM_PROCESSES"):
        dist.initialize()
    monkeypatch.delenv("JAXELL_NUM_PROCESSES")
    with pytest.raises(ValueError, match="process_id"):
        dist.initialize("localhost:1234", 2, None)
    with pytest.raises(ValueError, match="process_id must be in"):
        dist.initialize("localhost:1234", 2, 5)
    with pytest.raises(ValueError, match="host:port"):
        dist.initialize("localhost", 2, 0)
    with pytest.raises(ValueError, match="processes"):
        dist.launch(["-c", "pass"], 0)


def _alive(marker: str) -> list[str]:
    """The command lines of the live processes that hold ``marker`` (zombies excluded)."""
    out = []
    for proc in Path("/proc").iterdir():
        try:
            if (proc / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                continue
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError):
            continue
        if marker in cmd:
            out.append(f"{proc.name}: {cmd[:200]}")
    return out


_WORKER = """
import sys, time
from jaxell.pipeline import distributed as d
c = d.initialize(timeout_s=60, heartbeat_s=5)
if c.index == 1 and sys.argv[1] == "fail":
    sys.exit(3)
if sys.argv[1] == "hang" and c.index == 0:
    time.sleep(600)
d.barrier("test.wait")  # process 0 waits here for a process that is gone (or hangs)
"""


_RESUMABLE = """
import json, sys
from pathlib import Path
from jaxell.pipeline import distributed as d
c = d.initialize(timeout_s=120, heartbeat_s=5)
work = Path(sys.argv[1])
items = ["a", "b", "c", "d", "e"]
cached = lambda x: "finished b" if x == "b" else None
def run(x):
    with open(work / f"runs_{c.index}.txt", "a") as f:
        f.write(x + "\\n")
    return (x, c.index)
def save(r):
    with open(work / f"saves_{c.index}.txt", "a") as f:
        f.write(r[0] + "\\n")
    return f"value of {r[0]} from process {r[1]}"
got = d.map_resumable(items, cached, run, save)
(work / f"got_{c.index}.json").write_text(json.dumps(got))
"""


def test_two_processes_share_resumable_jobs(tmp_path):
    """``map_resumable`` over two processes: the finished item is run by neither, every other
    item by exactly one (``shard``: the k-th item left goes to process k mod 2), only process 0
    saves (each item once, after gathering), and process 0 gets every value in item order
    while process 1 gets None."""
    codes = dist.launch(["-c", _RESUMABLE, str(tmp_path)], 2, cwd=ROOT, log_dir=tmp_path,
                        timeout_s=240)  # fmt: skip
    logs = "".join((tmp_path / f"process_{i}.log").read_text()[-2000:] for i in range(2))
    assert codes == [0, 0], logs
    runs = [(tmp_path / f"runs_{i}.txt").read_text().split() for i in range(2)]
    assert runs == [["a", "d"], ["c", "e"]]  # left: a c d e
    assert sorted((tmp_path / "saves_0.txt").read_text().split()) == ["a", "c", "d", "e"]
    assert not (tmp_path / "saves_1.txt").exists()
    got = [json.loads((tmp_path / f"got_{i}.json").read_text()) for i in range(2)]
    assert got[0] == ["value of a from process 0", "finished b", "value of c from process 1",
                      "value of d from process 0", "value of e from process 1"]  # fmt: skip
    assert got[1] is None


@pytest.mark.parametrize("mode", ["fail", "hang"])
def test_every_process_stops_when_one_fails_or_hangs(mode, tmp_path):
    marker = f"jaxell-test-{uuid.uuid4().hex}"
    t0 = time.monotonic()
    # "fail": a generous grace, so that the survivor must stop by itself (JAX's coordination
    # service ends it); "hang": a short timeout, after which the launcher kills everything.
    kw = {"grace_s": 90.0, "timeout_s": 300.0} if mode == "fail" else {"timeout_s": 8.0}
    codes = dist.launch(["-c", _WORKER, mode, marker], 2, cwd=ROOT, log_dir=tmp_path, **kw)
    elapsed = time.monotonic() - t0
    assert not _alive(marker), _alive(marker)
    if mode == "fail":
        # The failed process exits with an error (3, or JAX's abort when its shutdown barrier
        # cannot complete).
        assert codes[1] != 0, codes
        # Process 0 stopped by itself, with an error, well before the launcher's grace ran out.
        assert codes[0] not in (0, -9, -15), (codes, (tmp_path / "process_0.log").read_text())
        assert elapsed < 80, elapsed
    else:
        assert codes[0] in (-9, -15) and 8 <= elapsed < 40, (codes, elapsed)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_the_processes_stop_when_the_launcher_dies(sig):
    import signal

    marker = f"jaxell-test-{uuid.uuid4().hex}"
    code = (
        "from jaxell.pipeline.distributed import launch; "
        f"launch(['-c', 'import time; time.sleep(600)', {marker!r}], 2, timeout_s=300)"
    )
    launcher = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT)
    t0 = time.monotonic()
    while len(_alive(marker)) < 3 and time.monotonic() - t0 < 60:  # launcher + 2 processes
        time.sleep(0.2)
    assert len(_alive(marker)) == 3, _alive(marker)
    launcher.send_signal(getattr(signal, sig))
    launcher.wait(timeout=30)
    t0 = time.monotonic()
    while _alive(marker) and time.monotonic() - t0 < 20:
        time.sleep(0.2)
    assert not _alive(marker), _alive(marker)


def test_two_processes_train_and_localize_as_one(tmp_path):
    """``python -m benchmarks.multihost`` runs the same training (2 networks, 1 epoch) and
    localisation (4 frames) with one process and with two; here both runs' outputs are read
    back and compared directly."""
    work = tmp_path / "work"
    r = subprocess.run(
        [sys.executable, "-m", "benchmarks.multihost", "--processes", "2", "--epochs", "1",
         "--input-size", "32", "--images", "8", "--scale", "0.25", "--frames", "4",
         "--work", str(work), "--json", str(tmp_path / "out.json"),
         "--timeout", "600"],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads((tmp_path / "out.json").read_text())
    assert report["exit_codes"] == {"single": [0], "multi": [0, 0]}
    for step in ("train", "localize"):
        assert set(report[step]) >= {"processes", "same_result", "single_s", "multi_s"}
        assert report[step]["processes"] == 2 and report[step]["same_result"] is True

    from jaxell.nn.predict import load_network

    one, two = (json.loads((work / k / "worker.json").read_text()) for k in ("single", "multi"))
    assert one["processes"] == 1 and two["processes"] == 2
    assert one["networks"] == two["networks"] and len(one["networks"]) == 2
    for oid in one["networks"]:
        a, b = (
            load_network(work / k / "nets" / f"obj_{oid}" / "best") for k in ("single", "multi")
        )
        for x, y in zip(*(jax_leaves(n) for n in (a, b)), strict=True):
            np.testing.assert_allclose(x, y, atol=1e-5)
        # The records written by process 0 hold both objects' runs (one trained by process 1).
        rec = json.loads((work / "multi" / "nets" / f"obj_{oid}" / "record.json").read_text())
        assert rec["record"]["object_id"] == oid
    assert len(one["poses"]) == len(two["poses"]) == 4
    for p, q in zip(one["poses"], two["poses"], strict=True):
        assert p["ok"] == q["ok"]
        np.testing.assert_allclose(p["R"], q["R"], atol=1e-6)
        np.testing.assert_allclose(p["t"], q["t"], atol=1e-6)
    assert sum(p["ok"] for p in one["poses"]) >= 3


def jax_leaves(net):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves((net.params, net.stats))]
