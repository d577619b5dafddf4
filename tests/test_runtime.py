"""jaxell.runtime: the CLIs' CPU devices (each case in a new process: JAX fixes its devices
when it starts)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import pytest

from jaxell.runtime import cpu_device_per_core, usable_cores

REPO = Path(__file__).resolve().parents[1]


def _run(code: str, **env) -> dict:
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXELL_CPU_DEVICES")}
    base.update(PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu", JAXELL_CACHE_DIR="off", **env)
    r = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=base, cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


_COUNT = """
    import json, os
    from jaxell.runtime import configure_cli
    import jax
    configure_cli()
    print(json.dumps({"devices": len(jax.devices()), "cores": len(os.sched_getaffinity(0))}))
"""


def test_one_cpu_device_per_usable_core_by_default():
    out = _run(_COUNT)
    assert out["devices"] == out["cores"] == usable_cores()


def test_the_users_xla_flags_are_left_as_set():
    out = _run(_COUNT, XLA_FLAGS="--xla_force_host_platform_device_count=3", JAXELL_CPU_DEVICES="2")
    assert out["devices"] == 3


def test_a_trainer_shards_over_the_devices_that_divide_its_batch():
    # Three devices, batch 8: the trainer takes two of them, and its predictions (chunks
    # rounded up to a multiple of two) are those of the same network on one device.
    out = _run(
        """
        import json
        import jax, numpy as np
        from jaxell.runtime import cpu_device_per_core
        assert cpu_device_per_core() == 3
        from jaxell.nn.train import Trainer
        from tests.nn._toy import OVERFIT
        import dataclasses
        cfg = dataclasses.replace(OVERFIT, batch_size=8)
        many, one = Trainer(cfg, 1), Trainer(cfg, 1, devices=jax.devices()[:1])
        x = np.random.default_rng(0).integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
        a, b = many.predict(x, chunk=3), one.predict(x, chunk=3)
        print(json.dumps({"devices": len(jax.devices()), "used": len(many.devices),
                          "rows": len(a), "diff": float(np.abs(a - b).max())}))
        """,
        JAXELL_CPU_DEVICES="3",
    )
    assert out["devices"] == 3 and out["used"] == 2
    assert out["rows"] == 5 and out["diff"] < 1e-5


def test_bad_device_counts_are_named(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setenv("JAXELL_CPU_DEVICES", "two")
    with pytest.raises(ValueError, match="JAXELL_CPU_DEVICES must be an integer, got 'two'"):
        cpu_device_per_core()
    with pytest.raises(ValueError, match="≥ 1, got 0"):
        cpu_device_per_core(0)


def test_too_late_once_jax_has_started(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    jax.devices()
    with pytest.raises(RuntimeError):
        cpu_device_per_core(len(jax.devices()) + 1)
