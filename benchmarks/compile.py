"""First-call compile time: how long a new process waits for its first result.

    python -m benchmarks.compile [--calls localize ...] [--dtypes float32 float64] [--json PATH]

For each public call and dtype, two new Python processes run the call once on small inputs
and report the wall time of that first call (tracing, compiling or loading every program it
runs, and running them; not the imports):

- **cold**: with an empty persistent compilation cache (``jaxell.cache``) in a new folder, and
  no build of the native kernels (``jaxell.native``, built next to the cache: the cold first
  ``localize``, ``predict_ellipses`` or training step includes compiling their C++);
- **warm**: a second new process on the folder the cold one filled, as a second run of a
  command is (``jaxell.cache.enable_compilation_cache`` is on by default for the CLIs).

Calls: ``localize`` (a 10-object room frame of ``jaxell.testing.localization_frames``, default
``LocalizeConfig``), ``localize_p2e`` (two of its detections, the scene's up axis known: the
P2E path), ``localize_batch`` (4 such frames), ``predict_ellipses`` (one ``cpu``-preset
network on 6 boxes of a 640×480 image) and ``train_step`` (``jaxell.nn.train.Trainer`` of the
``cpu`` preset, built and stepped once on a batch of 16). The dtype is the localisation's
``LocalizeConfig.dtype``; for the networks, which compute in float32 either way, ``float64``
means a process with ``jax_enable_x64`` on (as the experiments run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CALLS = ("localize", "localize_p2e", "localize_batch", "predict_ellipses", "train_step")

#: Targets of issue 15 on this project's 2-core CPU.
COLD_TARGET_S, WARM_TARGET_S = 30.0, 5.0


def _setup(name: str, dtype: str):
    """Inputs of ``name`` and a function that makes its first call (built before timing)."""
    import numpy as np

    from jaxell.testing import CAMERA_K, localization_frames

    if name in ("localize", "localize_p2e", "localize_batch"):
        import jax

        from jaxell.data.scene import SceneModel
        from jaxell.detections import Detections
        from jaxell.geometry import Ellipsoid
        from jaxell.pose.ransac import LocalizeConfig, localize, localize_batch

        arrays, frames = localization_frames(np.random.default_rng(10), 10, 4)
        c, a, r, cats = arrays
        labels = {int(k): str(int(k)) for k in np.unique(cats)}
        up = np.array([0.0, 0.0, 1.0])  # room_scene's
        scene = SceneModel(Ellipsoid(c, a, r), cats, np.arange(len(cats)), labels, up)
        cfg = LocalizeConfig(dtype=dtype)
        dets = [f["detections"] for f in frames]
        if name == "localize":
            return lambda: localize(dets[0], scene, CAMERA_K, config=cfg)
        if name == "localize_p2e":
            d = dets[0]
            two = np.flatnonzero(frames[0]["truth"] >= 0)[:2]
            pick = lambda x: np.asarray(x)[two]
            d2 = Detections(pick(d.boxes), pick(d.categories), pick(d.scores),
                            jax.tree.map(pick, d.ellipses))  # fmt: skip
            return lambda: localize(d2, scene, CAMERA_K, config=cfg)
        return lambda: localize_batch(dets, scene, CAMERA_K, config=cfg)
    from jaxell.nn.model import PRESETS, EllipseRegressor

    rng = np.random.default_rng(0)
    if name == "predict_ellipses":
        from flax import nnx

        from jaxell.nn.predict import Network, predict_ellipses

        model = EllipseRegressor(PRESETS["cpu"], seed=0)
        model.eval()
        _, params, stats = nnx.split(model, nnx.Param, ...)
        net = Network(PRESETS["cpu"], params, stats)
        image = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        x0 = rng.uniform(0, 500, (6, 2))
        boxes = np.concatenate([x0, x0 + rng.uniform(30, 120, (6, 2))], 1)
        return lambda: predict_ellipses(image, boxes, net)
    if name == "train_step":
        from jaxell.geometry import Ellipse
        from jaxell.nn.train import TRAIN_PRESETS, Trainer

        cfg = TRAIN_PRESETS["cpu"]
        s, b = cfg.model.input_size, cfg.batch_size
        images = rng.integers(0, 256, (b, s, s, 3), dtype=np.uint8)
        labels = Ellipse(
            rng.uniform(0.3, 0.7, (b, 2)).astype(np.float32),
            rng.uniform(0.1, 0.4, (b, 2)).astype(np.float32),
            rng.uniform(-1.5, 1.5, b).astype(np.float32),
        )
        valid = np.ones(b, bool)
        return lambda: float(Trainer(cfg, steps_per_epoch=10).step(images, labels, valid))
    raise ValueError(f"call must be one of {CALLS}, got {name!r}")


def _child(name: str, dtype: str, cache: str) -> None:
    """Run in a new process: set up, then time the first call; print one JSON line."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache(cache)
    call = _setup(name, dtype)
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    call()
    second = time.perf_counter() - t0
    print(json.dumps({"first_s": first, "second_s": second}))


def _run_child(name: str, dtype: str, cache: str) -> dict:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.compile", "--child", name, dtype, cache],
        capture_output=True, text=True, cwd=root, env=env,
    )  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"{name} {dtype} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    from benchmarks._common import machine, parser, table, write_json

    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--calls", nargs="+", default=list(CALLS), choices=CALLS)
    p.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    p.add_argument("--child", nargs=3, help=argparse.SUPPRESS)  # NAME DTYPE CACHE_DIR
    args = p.parse_args(argv)
    if args.child:
        _child(*args.child)
        return {}
    rows = []
    for name in args.calls:
        for dtype in args.dtypes:
            with tempfile.TemporaryDirectory(prefix="jaxell_cache_") as cache:
                # The native kernels' library is built next to it, in .../jax-native.
                cold = _run_child(name, dtype, os.path.join(cache, "jax"))
                warm = _run_child(name, dtype, os.path.join(cache, "jax"))
                size = sum(
                    os.path.getsize(os.path.join(d, f))
                    for d, _, files in os.walk(cache)
                    for f in files
                )
            rows.append(
                {
                    "name": name,
                    "dtype": dtype,
                    "cold_s": cold["first_s"],
                    "warm_s": warm["first_s"],
                    "second_call_s": warm["second_s"],
                    "cache_mb": size / 2**20,
                    "load1": os.getloadavg()[0],
                }
            )
            print(f"{name} {dtype}: cold {cold['first_s']:.1f} s, warm {warm['first_s']:.1f} s")
    print(
        f"first call of a new process (cold: empty compilation cache; warm: the cache a cold run "
        f"filled); targets cold ≤ {COLD_TARGET_S:.0f} s, warm ≤ {WARM_TARGET_S:.0f} s; "
        f"{machine()['processor']}, {len(os.sched_getaffinity(0))} cores, jax {machine()['jax']}"
    )
    print(
        table(
            rows,
            [
                ("name", "call", "s"),
                ("dtype", "dtype", "s"),
                ("cold_s", "cold s", ".1f"),
                ("warm_s", "warm s", ".2f"),
                ("second_call_s", "second call s", ".3f"),
                ("cache_mb", "cache MB", ".1f"),
                ("load1", "load avg (1 min)", ".1f"),
            ],
        )
    )
    met = all(r["cold_s"] <= COLD_TARGET_S and r["warm_s"] <= WARM_TARGET_S for r in rows)
    print(f"targets {'met' if met else 'NOT met'} on every call")
    out = {"calls": rows, "machine": machine(), "targets_met": met}
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
