"""Several processes on this host (``jax.distributed``, gloo): same results as one, timed.

    python -m benchmarks.multihost --processes 2 --json PATH

A fixed training and a fixed evaluation, run once by one process and once by
``--processes`` processes (``jaxell.pipeline.distributed.launch``, localhost ports):

- ``train``: ``jaxell.pipeline.train_networks`` on a synthetic room (``--images`` views at
  ``--scale``, rendered once beforehand): the regressors of its first ``--objects`` instances
  of ``TRAIN_OBJECTS``,
  ``--epochs`` epochs of the ``cpu`` preset (crops of ``--input-size`` pixels) on ``--samples``
  crops each, one object per job
  (round-robin over the processes; process 0 writes the runs). Same result: every weight of
  every network within ``WEIGHT_TOL`` of the one-process run's.
- ``localize``: ``jaxell.pipeline.localize_frames`` on ``--frames`` frames of simulated
  detections (``jaxell.testing.localization_frames``), frames round-robin over the processes,
  gathered on process 0. Same result: the same frames localised, poses within ``POSE_TOL``.

Times (``single_s``, ``multi_s``) are process 0's wall time of the step, compilation included,
after every process has started (a barrier). On this project's 2-core CPU the speed-up is not
the point; the equality and a clean start and stop are. Writes
``{"train": {"processes", "same_result", "single_s", "multi_s", …}, "localize": {…}}``.
``--fail-process I`` makes process ``I`` fail after it starts (to see every process stop).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import machine, parser, write_json

#: Largest |Δ| allowed between the weights of the one- and the multi-process runs: the same
#: program on the same data, but each process has its own XLA thread pool, which may split
#: reductions differently (measured: 0, the runs agree to the bit here).
WEIGHT_TOL = 1e-5
#: Pose tolerance (rotation entries, translation in metres).
POSE_TOL = 1e-6
#: The room's instances trained, in order: those whose ellipsoid its first views reconstruct
#: (instance 1's three annotation views are only 4.2° apart, below ``build_scene_model``'s 5°).
TRAIN_OBJECTS = (0, 2, 3, 4, 5, 6, 7)


def _parser():
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--processes", type=int, default=2, help="processes of the multi run")
    p.add_argument("--images", type=int, default=12, help="views of the synthetic room")
    p.add_argument("--scale", type=float, default=0.5, help="image scale (1: 640×480)")
    p.add_argument("--objects", type=int, default=2, help="networks trained (at most 7)")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--samples", type=int, default=16, help="crops per network")
    p.add_argument("--frames", type=int, default=16, help="frames localised")
    p.add_argument("--work", type=Path, help="working folder (default: a temporary one)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds before all are killed")
    p.add_argument("--fail-process", type=int, help="this process fails after starting")
    p.add_argument("--input-size", type=int, default=64, help="crop side (the cpu preset's)")
    p.add_argument("--worker", type=Path, help=argparse.SUPPRESS)  # a process of a run
    return p


# ----------------------------------------------------------------------------- one process


def _train_job(args, out: Path):
    from jaxell.data import BopDataset, frame_views
    from jaxell.nn.train import training_config
    from jaxell.pipeline import scene_from_views, train_networks

    views: dict[int, list] = {}
    for f in BopDataset(args.work / "room", "test"):
        for v in frame_views(f, 0.3):
            views.setdefault(v.object_id, []).append(v)
    chosen = list(TRAIN_OBJECTS[: args.objects])
    scene, _, _ = scene_from_views({o: views[o] for o in chosen})
    cfg = training_config("cpu", epochs=args.epochs, seed=0, model={"input_size": args.input_size})
    nets, records = train_networks(
        scene, {o: views[o] for o in chosen}, cfg, out / "nets", samples=args.samples,
        progress=False,
    )  # fmt: skip
    return sorted(nets)


def _localize_job(args):
    from jaxell.data import SceneModel
    from jaxell.geometry import Ellipsoid
    from jaxell.pipeline import localize_frames
    from jaxell.pose import LocalizeConfig
    from jaxell.testing import CAMERA_K, localization_frames

    (c, a, r, cats), frames = localization_frames(np.random.default_rng(0), 8, args.frames)
    labels = {int(k): str(k) for k in np.unique(cats)}
    scene = SceneModel(
        Ellipsoid(c, a, r), cats, np.arange(len(cats)), labels, np.array([0, 0, 1.0])
    )
    locs, _ = localize_frames([f["detections"] for f in frames], scene, CAMERA_K,
                              LocalizeConfig(budget=128))  # fmt: skip
    return [
        {"ok": bool(x.ok), "R": x.R.tolist(), "t": x.t.tolist(), "solver": x.solver} for x in locs
    ]


def worker(args) -> int:
    """One process of a run: both steps, timed on process 0, results written by process 0."""
    from jaxell.pipeline import distributed as dist

    cluster = dist.initialize()
    if args.fail_process is not None and cluster.index == args.fail_process:
        raise SystemExit(f"process {cluster.index}: failing on purpose (--fail-process)")
    out = args.worker
    seconds = {}
    dist.barrier("multihost.start")
    t0 = time.perf_counter()
    trained = _train_job(args, out)
    dist.barrier("multihost.train")
    seconds["train"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    poses = _localize_job(args)
    dist.barrier("multihost.localize")
    seconds["localize"] = time.perf_counter() - t0
    if dist.is_writer():
        from jaxell.io import write_json_atomic

        write_json_atomic(out / "worker.json", {"processes": cluster.count, "seconds": seconds,
                                                "networks": trained, "poses": poses})  # fmt: skip
    return 0


# ----------------------------------------------------------------------------- the launcher


def _run(args, label: str, processes: int) -> dict:
    from jaxell.pipeline.distributed import launch

    out = args.work / label
    argv = ["-m", "benchmarks.multihost", "--worker", str(out)]
    flags = ("images", "scale", "objects", "epochs", "samples", "frames", "input_size",
             "fail_process")  # fmt: skip
    for flag in flags:
        v = getattr(args, flag)
        if v is not None:
            argv += [f"--{flag.replace('_', '-')}", str(v)]
    argv += ["--work", str(args.work)]
    t0 = time.perf_counter()
    codes = launch(argv, processes, timeout_s=args.timeout, log_dir=out / "logs",
                   cwd=Path(__file__).resolve().parents[1])  # fmt: skip
    wall = time.perf_counter() - t0
    result = {"codes": codes, "wall_s": wall}
    if all(c == 0 for c in codes):
        result.update(json.loads((out / "worker.json").read_text()))
    return result


def _weights(folder: Path, oid: int) -> list[np.ndarray]:
    import jax

    from jaxell.nn.predict import load_network

    net = load_network(folder / f"obj_{oid}" / "best")
    return [np.asarray(x) for x in jax.tree.leaves((net.params, net.stats))]


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    if args.worker is not None:
        return worker(args)
    if args.processes < 2:
        raise SystemExit(f"--processes must be >= 2, got {args.processes}")
    if not 1 <= args.objects <= len(TRAIN_OBJECTS):
        raise SystemExit(f"--objects must be in [1, {len(TRAIN_OBJECTS)}], got {args.objects}")
    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory(prefix="jaxell_multihost_")
        args.work = Path(tmp.name)
    from jaxell.data.synth import generate

    generate("room", args.work / "room", images=args.images, scale=args.scale, progress=False)
    single = _run(args, "single", 1)
    multi = _run(args, "multi", args.processes)
    keys = ("processes", "images", "scale", "objects", "epochs", "samples", "frames", "input_size")
    report = {"machine": machine(), "settings": {k: getattr(args, k) for k in keys}}
    report["exit_codes"] = {"single": single["codes"], "multi": multi["codes"]}
    if "seconds" in single and "seconds" in multi:
        diffs = [
            float(np.max(np.abs(a - b))) if a.size else 0.0
            for o in single["networks"]
            for a, b in zip(_weights(args.work / "single" / "nets", o),
                            _weights(args.work / "multi" / "nets", o), strict=True)
        ]  # fmt: skip
        p1, p2 = single["poses"], multi["poses"]
        same = lambda a, b: (a["ok"] == b["ok"] and a["solver"] == b["solver"]
                             and np.allclose(a["R"], b["R"], atol=POSE_TOL)
                             and np.allclose(a["t"], b["t"], atol=POSE_TOL))  # fmt: skip
        same_poses = [same(a, b) for a, b in zip(p1, p2, strict=False)]
        report["train"] = {
            "processes": args.processes,
            "same_result": single["networks"] == multi["networks"] and max(diffs) <= WEIGHT_TOL,
            "single_s": single["seconds"]["train"],
            "multi_s": multi["seconds"]["train"],
            "networks": len(single["networks"]),
            "max_abs_weight_diff": max(diffs),
            "weight_tol": WEIGHT_TOL,
        }
        report["localize"] = {
            "processes": args.processes,
            "same_result": len(p1) == len(p2) and all(same_poses),
            "single_s": single["seconds"]["localize"],
            "multi_s": multi["seconds"]["localize"],
            "frames": len(p1),
            "localized": int(sum(a["ok"] for a in p1)),
            "pose_tol": POSE_TOL,
        }
        for step in ("train", "localize"):
            r = report[step]
            print(
                f"{step}: same result with {r['processes']} processes: {r['same_result']}; "
                f"{r['single_s']:.1f} s alone, {r['multi_s']:.1f} s with {r['processes']}"
            )
    else:
        print(f"a run failed: exit codes {report['exit_codes']} (logs in {args.work})")
    write_json(args.json, report)
    if tmp is not None:
        tmp.cleanup()
    return report


if __name__ == "__main__":
    r = main()
    sys.exit(r if isinstance(r, int) else 0 if "train" in r else 1)
