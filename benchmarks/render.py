"""Synthetic renderer: images/s at 640×480 for the linemod and room presets.

    python -m benchmarks.render [--views 20] [--repeats 3] [--json PATH]

``render`` is the JAX ray caster alone (rgb, depth, instance and full-mask labels);
``generate`` adds what `jaxell.data.synth.dataset` does per image: the sensor model, the
masks, the enlarged silhouette render for objects cut by the border, and writing the BOP files
(PNG encoding included), sequentially (``1``) or, as the generator runs, with the writing of
image i in a thread while image i + 1 renders (``1 + writer``). ``threads 2`` renders two views
concurrently (XLA releases the GIL). Compile time is reported apart (first call). "images per
CPU s" divides by the CPU time this process used: on a machine shared with other jobs it is
what one free core would give.
"""

from __future__ import annotations

import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from benchmarks._common import machine, parser, table, write_json
from jaxell.data import bop
from jaxell.data.synth import dataset as gen
from jaxell.data.synth import scenes


def _views(preset: str, n: int, seed: int):
    rng = np.random.default_rng(seed)
    if preset == "linemod":
        layouts = [scenes.layout_linemod(rng, t) for t in ("driller", "duck", "can")]
    else:
        layouts = [scenes.layout_room(rng)]
    arrays = [gen.prepare_layout(lay) for lay in layouts]
    views = []
    for i in range(n):
        k = i % len(layouts)
        if preset == "linemod":
            R, t = scenes.camera_linemod(rng, layouts[k])
        else:
            R, t = scenes.camera_room(rng, layouts[k], 5 * i)
        views.append((layouts[k], arrays[k], R, t))
    return views


def _render(view, spec, supersample):
    layout, arrays, R, t = view
    out = gen.render_view(arrays, layout, spec, R, t, supersample)
    return out


def _generate_one(view, spec, writer, i, supersample, pool=None):
    layout, arrays, R, t = view
    rng = np.random.default_rng(i)
    out = gen.render_view(arrays, layout, spec, R, t, supersample)
    objs, px_all = gen._annotations(arrays, layout, spec, out, R, t)
    job = (writer, i, rng, out, objs, px_all, spec, R, t, True)
    return gen._write_image(*job) if pool is None else pool.submit(gen._write_image, *job)


def _rate(fn, views, threads, repeats):
    """Best images/s over ``repeats`` runs, wall clock, and the same run's images per CPU
    second (this process's threads), which other load on the machine hardly changes.
    """
    best, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        if threads == 1:
            for i, v in enumerate(views):
                fn(i, v)
        else:
            with ThreadPoolExecutor(threads) as pool:
                list(pool.map(lambda a: fn(*a), enumerate(views)))
        wall, used = time.perf_counter() - t0, time.process_time() - c0
        if wall < best:
            best, cpu = wall, used
    return len(views) / best, len(views) / cpu


def _pipelined(views, spec, writer, repeats):
    """As `generate` does: image i is written in a thread while image i + 1 renders."""
    best, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        with ThreadPoolExecutor(1) as pool:
            futures = [_generate_one(v, spec, writer, i, 1, pool) for i, v in enumerate(views)]
            for f in futures:
                f.result()
        wall, used = time.perf_counter() - t0, time.process_time() - c0
        if wall < best:
            best, cpu = wall, used
    return len(views) / best, len(views) / cpu


def main(argv=None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--views", type=int, default=20, help="views per measurement")
    p.add_argument("--presets", nargs="+", default=["linemod", "room"])
    args = p.parse_args(argv)
    rows = []
    for preset in args.presets:
        spec = gen.preset_intrinsics(preset)
        views = _views(preset, args.views, args.seed)
        for ss in (1, 2):
            t0 = time.perf_counter()
            jax.block_until_ready(_render(views[0], spec, ss)["rgb"])
            compile_s = time.perf_counter() - t0
            for threads in (1, 2):
                fn = lambda i, v, spec=spec, ss=ss: _render(v, spec, ss)
                rate, cpu = _rate(fn, views, threads, args.repeats)
                rows.append(
                    {"preset": preset, "stage": "render", "supersample": ss, "threads": threads,
                     "images_per_s": rate, "images_per_cpu_s": cpu, "compile_s": compile_s}
                )  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            writer = bop.BopSceneWriter(f"{tmp}/test/000001", flush_every=10**9)
            # Warm the silhouette render's compile before timing.
            _generate_one(views[0], spec, writer, 0, 1)
            fn = lambda i, v, spec=spec, w=writer: _generate_one(v, spec, w, i, 1)
            for threads, (rate, cpu) in (
                (1, _rate(fn, views, 1, args.repeats)),
                ("1 + writer", _pipelined(views, spec, writer, args.repeats)),
            ):
                rows.append(
                    {"preset": preset, "stage": "generate", "supersample": 1, "threads": threads,
                     "images_per_s": rate, "images_per_cpu_s": cpu}
                )  # fmt: skip
    cols = [
        ("preset", "preset", "s"),
        ("stage", "stage", "s"),
        ("supersample", "supersample", "d"),
        ("threads", "threads", ""),
        ("images_per_s", "images/s (640×480)", ".1f"),
        ("images_per_cpu_s", "images per CPU s", ".1f"),
        ("compile_s", "compile (s)", ".1f"),
    ]
    print(table(rows, cols))
    load = os.getloadavg()
    print(f"load average during the run: {load[0]:.2f} (1 min), {load[1]:.2f} (5 min)")
    result = {
        "benchmark": "render",
        "machine": machine(),
        "load_average": load,
        "views": args.views,
        "rows": rows,
    }
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
