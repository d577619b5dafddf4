"""6-DoF camera pose from several objects (the paper's virtual scene, Table 1): predicted vs
inscribed ellipses inside the same RANSAC.

    python -m experiments.full_pose                         # synthetic room, simulated detections
    python -m experiments.full_pose --detections dets.json  # the room with a detector's output
    python -m experiments.full_pose --data 7scenes/chess --scene-model chess.json \\
        --detections dets.json                              # 7-Scenes (train / test splits)

**Data (default).** One synthetic ``room`` scene (``jaxell.data.synth``, seed ``--seed``):
8–12 objects, categories repeating (three chairs), cameras on distinct trajectories of
``ROOM_LOOP`` = 120 views each (``jaxell.data.synth.scenes.room_trajectory``): each its own
closed curve around the table, the near ones 3.6–4.9 m from the scene centre, every fifth a
far one (5.6–6.9 m). ``--images`` = 600 views are five trajectories: as in 7-Scenes, three
near trajectories train, a fourth near one is the **in-distribution** test (it covers the same
band of space as the training ones without repeating their views), and the far fifth is the
**far** test (the paper's virtual-scene test 3: farther than every training view). With fewer
than two trajectories (small test runs), the first trajectory's first half trains and its
second half tests.

**Scene model.** One ellipsoid per object instance, reconstructed (``build_scene_model``) from
the ellipses inscribed in its visible boxes in ``--recon-views`` = 3 training views
(``jaxell.pipeline.annotation_views``: the most spread camera centres among views where
≥ 90 % of it is visible and its box is clear of the image border, or among its most visible
views if there are too few).

**Networks.** One regressor per instance (the paper's choice; each of the three chairs has its
own), trained on its training crops (visible ≥ 50 %) labelled by projecting its ellipsoid,
preset ``--preset`` (``jaxell.pipeline.train_networks``); the default ``cpu`` preset's 180
epochs are reduced to ``--epochs`` = 60 (its cosine decay over those,
``jaxell.nn.train.training_config``) so that the networks of the default scene train in a few
minutes on the 2-core CPU. ``--seeds N`` trains N sets of networks (training seeds
``seed … seed+N−1``); predictions average ``--tta`` test-time views.

**Detections.** Simulated per test frame (seeded by frame) from the true visible boxes of the
instances ≥ ``--min-visib`` visible: each box corner coordinate moves by N(0, ``--jitter``²) px,
each true detection is dropped with probability ``--miss``, and Poisson(``--fp``) false
positives per frame are added (uniform centre in the image, side 20–150 px, a random category
of the scene, score 0.5; ``jaxell.pipeline.simulate_detections``). They are written to
``detections.json`` (the ``load_detections`` format, xyxy), and ``--detections PATH`` reads
such a file instead (``--bbox-format``).

**Localisation.** ``jaxell.pipeline.localize_frames`` (RANSAC over P3P hypotheses, ``--budget``
minimal sets; no refinement, as in the paper, unless ``--refine``): frames with ≥ 3 detections
in one ``localize_batch`` call (run twice, the second timed: compilation excluded), the others
with ``localize`` (P2E for two detections). (a) With the ellipses predicted by every candidate
instance's network from the detection's crop, (b) with the ellipses inscribed in the boxes.
Reported per group: median position / orientation errors and the fraction valid (< 20 cm and
< 20°; a frame without a pose counts as invalid and as an infinite error), each with a 95 %
bootstrap interval over training seeds × test frames (``jaxell.metrics.bootstrap``), the paired
difference predicted − inscribed (a tie when its interval holds 0), ms per frame (prediction
and localisation separately), training time.
Writes ``results.json``, ``report.md``, ``frame_errors.png``, ``scene_model.json`` and
``detections.json`` to ``--out``; resumable (finished networks and localisations are reused).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic

DEFAULT_DATA = Path("data/synth_room")
DEFAULT_IMAGES = 600  # five trajectories: three train, one in-distribution test, one far test
#: Measured (in-distribution valid, error ratio to inscribed): 40 epochs 0.84, 0.70; 60: 0.87, 0.59.
DEFAULT_EPOCHS = 60
DEFAULT_TTA = 9
VALID_M, VALID_DEG = 0.20, 20.0
METHODS = ("predicted", "inscribed")


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.full_pose", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, help="a 7-Scenes scene folder (default: synthetic room)")
    p.add_argument("--scene-model", type=Path, help="scene model JSON (required with --data)")
    p.add_argument("--detections", type=Path, help="detections JSON (jaxell.load_detections)")
    p.add_argument("--bbox-format", choices=["xyxy", "xywh"], default="xyxy")
    p.add_argument("--room", type=Path, default=DEFAULT_DATA, help="synthetic room folder")
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="synthetic views")
    p.add_argument("--scale", type=float, default=1.0, help="synthetic image scale (1: 640x480)")
    p.add_argument("--objects", type=int, nargs="+", help="instance ids to use (default all)")
    p.add_argument("--recon-views", type=int, default=3, help="views per ellipsoid")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--epochs", type=int, help=f"epochs (default: {DEFAULT_EPOCHS} for cpu)")
    p.add_argument("--batch-size", type=int, help="override the preset's batch size")
    p.add_argument("--jitter", type=float, default=2.0, help="box corner noise σ (px)")
    p.add_argument("--miss", type=float, default=0.1, help="probability a detection is missed")
    p.add_argument("--fp", type=float, default=0.3, help="mean false positives per frame")
    p.add_argument("--min-visib", type=float, default=0.3, help="visible fraction detected")
    p.add_argument("--budget", type=int, default=1024, help="RANSAC minimal sets per frame")
    p.add_argument("--refine", action="store_true", help="refine the best pose (not in paper)")
    p.add_argument("--max-test", type=int, help="use at most this many test frames")
    p.add_argument("--out", type=Path, default=Path("results/full_pose"))
    p.add_argument("--seed", type=int, default=0, help="scene, detections, first training seed")
    p.add_argument("--seeds", type=int, default=1, help="sets of networks (training seeds)")
    p.add_argument("--tta", type=int, default=DEFAULT_TTA, help="test-time views per box")
    from jaxell.pipeline.distributed import add_arguments

    add_arguments(p)
    return p


def _check(args, p):
    bounds = (("images", 8, None), ("recon_views", 3, None), ("epochs", 1, None),
              ("batch_size", 1, None), ("jitter", 0, None), ("miss", 0, 1), ("fp", 0, None),
              ("min_visib", 0, 1), ("budget", 1, None), ("max_test", 1, None),
              ("seeds", 1, None), ("tta", 1, None))  # fmt: skip
    for name, lo, hi in bounds:
        v = getattr(args, name)
        if v is not None and not (v >= lo and (hi is None or v <= hi)):
            want = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            p.error(f"--{name.replace('_', '-')} must be {want}, got {v}")
    if not 0 < args.scale <= 2:
        p.error(f"--scale must be in (0, 2], got {args.scale}")
    if args.data is not None and (args.scene_model is None or args.detections is None):
        p.error(
            "--data (7-Scenes) needs --scene-model (the scene's ellipsoids, reference JSON) "
            "and --detections (a detector's boxes for the test frames)"
        )
    for flag, path in (("--detections", args.detections), ("--scene-model", args.scene_model)):
        if path is not None and not path.is_file():
            p.error(f"{flag}: file not found: {path}")


# ----------------------------------------------------------------------------- data


@dataclasses.dataclass(eq=False)
class Setup:
    """What localisation needs: the scene model, each object's training views (``ObjectView``),
    the test images (``CalibratedImage``) with their true visible objects (for simulated
    detections) and their group (``near``/``far``, or the 7-Scenes sequence)."""

    scene: object
    train: dict
    test: list
    test_views: list
    groups: list
    info: dict


def _room_split(im_ids) -> tuple[list[str], dict]:
    """Each view's role: ``"train"``, ``"in_distribution"`` or ``"far"`` (module docstring),
    and the trajectories of each role."""
    from jaxell.data.synth.scenes import room_trajectory

    traj = [room_trajectory(i) for i in im_ids]
    near = sorted({k for k, kind in traj if kind == "near"})
    if len({k for k, _ in traj}) < 2:
        half = len(im_ids) // 2
        roles = ["train" if n < half else "in_distribution" for n in range(len(im_ids))]
        return roles, {"train": [0], "in_distribution": [0], "far": []}
    test_near = near[-1] if len(near) > 1 else None
    roles = [
        "far" if kind == "far" else "in_distribution" if k == test_near else "train"
        for k, kind in traj
    ]
    ks = lambda role: sorted({k for (k, _), r in zip(traj, roles, strict=True) if r == role})
    return roles, {r: ks(r) for r in ("train", "in_distribution", "far")}


def _room_setup(args) -> Setup:
    from jaxell.data import BopDataset, frame_views
    from jaxell.data.synth.objects import by_id
    from jaxell.pipeline import scene_from_views

    frames = sorted(BopDataset(args.room, "test", scenes=[1]), key=lambda f: f.im_id)
    frames = [f for f in frames if f.im_id < args.images]
    roles, trajectories = _room_split([f.im_id for f in frames])
    train_frames = [f for f, r in zip(frames, roles, strict=True) if r == "train"]
    test = [(f, r) for f, r in zip(frames, roles, strict=True) if r != "train"]
    centres = np.stack([-f.R_w2c.T @ f.t_w2c for f in frames])
    dist = np.linalg.norm(centres[:, :2] - centres[:, :2].mean(0), axis=1)
    ids = sorted({o.gt_index for f in frames for o in f.objects})
    if args.objects is not None:
        unknown = set(args.objects) - set(ids)
        if unknown:
            raise SystemExit(f"--objects: unknown instance ids {sorted(unknown)}; known: {ids}")
        ids = [i for i in ids if i in set(args.objects)]
    train = {i: [] for i in ids}
    for f in train_frames:
        for v in frame_views(f, 0.5):
            if v.object_id in train:
                train[v.object_id].append(v)
    labels = {c: by_id(c) for c in {o.obj_id for f in frames for o in f.objects}}
    scene, _, skipped = scene_from_views(train, args.recon_views, labels, np.array([0.0, 0, 1]))
    if skipped:
        raise SystemExit(
            f"objects {skipped}: visible in too few training views for {args.recon_views} "
            "annotations (use more --images or drop them with --objects)"
        )
    role_of = np.array(roles)

    def span(role):
        d = dist[role_of == role]
        return [float(d.min()), float(d.max())] if len(d) else None

    info = {
        "data": f"synthetic room ({args.room}, seed {args.seed}, {len(frames)} views)",
        "train_views": len(train_frames),
        "trajectories": trajectories,
        "distance_m": {r: span(r) for r in ("train", "in_distribution", "far")},
    }
    return Setup(
        scene, train, [f.calibrated() for f, _ in test],
        [[v for v in frame_views(f, args.min_visib) if v.object_id in train] for f, _ in test],
        [r for _, r in test], info,
    )  # fmt: skip


def _sevenscenes_setup(args) -> Setup:
    """7-Scenes: the given scene model; training views labelled by projection (``annotate``)
    with the label's box clipped to the image as the crop box (``label_views``); test frames =
    the test split's frames (no true boxes: no simulation)."""
    from jaxell.data import SceneModel, SevenScenes, annotate
    from jaxell.data.views import label_views

    scene = SceneModel.load(args.scene_model)
    root, name = args.data.parent, args.data.name
    cams = SevenScenes(root, name, "train").calibrated_images()
    test = [f.calibrated() for f in SevenScenes(root, name, "test")]
    ids = list(scene.object_ids) if args.objects is None else list(args.objects)
    train = {int(i): [] for i in ids}
    for v in label_views(annotate(scene, cams), {c.name: c for c in cams}):
        if v.object_id in train:
            train[v.object_id].append(v)
    groups = [c.name.split("/")[0] for c in test]
    info = {"data": f"7-Scenes {args.data}", "train_views": len(cams)}
    return Setup(scene, train, test, [[] for _ in test], groups, info)


def _detections(setup: Setup, args):
    """The test frames' detections: read from ``--detections``, else simulated (and saved)."""
    from jaxell.detections import Detections, find_detections, load_detections, save_detections
    from jaxell.pipeline import simulate_detections

    if args.detections is not None:
        table = load_detections(args.detections, args.bbox_format)
        empty = Detections(np.zeros((0, 4)), [], [])
        found = [find_detections(table, c.name) for c in setup.test]
        dets = [empty if d is None else d for d in found]
        return dets, f"read from {args.detections}"
    cats = np.unique(setup.scene.category_ids)
    dets = []
    for c, views in zip(setup.test, setup.test_views, strict=True):
        rng = np.random.default_rng([args.seed, zlib.crc32(c.name.encode())])
        noise = {"jitter": args.jitter, "miss": args.miss, "fp": args.fp}
        dets.append(simulate_detections(views, c.width, c.height, cats, rng, **noise))
    from jaxell.pipeline.distributed import is_writer

    if is_writer():
        named = [(c.name, d) for c, d in zip(setup.test, dets, strict=True)]
        save_detections(args.out / "detections.json", named)
    return dets, (
        f"simulated: corner σ {args.jitter:g} px, miss {args.miss:g}, "
        f"{args.fp:g} false positives/frame, objects ≥ {args.min_visib:g} visible"
    )


# ----------------------------------------------------------------------------- localisation


def localize_method(setup: Setup, dets, nets, args, method: str) -> tuple[list[dict], dict]:
    """Per test frame: pose errors, validity and timings for one method (``predicted``: each
    detection's ellipses from its candidate instances' networks; ``inscribed``: the boxes')."""
    from tqdm import tqdm

    from jaxell.data import read_rgb
    from jaxell.metrics import position_error, rotation_error_deg
    from jaxell.pipeline import distributed as dist
    from jaxell.pipeline import localize_frames, with_predicted_ellipses
    from jaxell.pipeline.localization import merge_timings
    from jaxell.pose import LocalizeConfig

    # Frames are shared round-robin across the processes of a multi-process run: each reads
    # and localises its share, the rows are gathered in frame order.
    mine = dist.shard(len(setup.test))
    inputs, predict_ms = [], []
    for i in tqdm(mine, desc=method, unit="frame"):
        c, d = setup.test[i], dets[i]
        t0 = time.perf_counter()
        if method == "predicted" and len(d):
            d = with_predicted_ellipses(read_rgb(c.path), d, setup.scene, nets, args.tta)
        predict_ms.append(1000 * (time.perf_counter() - t0))
        inputs.append(d)
    config = LocalizeConfig(budget=args.budget, seed=args.seed, refine=args.refine)
    K = np.stack([setup.test[i].K for i in mine]).reshape(-1, 3, 3)
    locs, timing = localize_frames(inputs, setup.scene, K, config, warmup=True, distributed=False)
    rows = []
    for i, d, loc, pm, lm in zip(mine, inputs, locs, predict_ms, timing.pop("ms"), strict=True):
        c, g = setup.test[i], setup.groups[i]
        pe = float(position_error(loc.R, loc.t, c.R, c.t)) if loc.ok else None
        re = float(rotation_error_deg(loc.R, c.R)) if loc.ok else None
        rows.append({
            "name": c.name, "group": g, "detections": len(d), "ok": bool(loc.ok),
            "solver": loc.solver, "reason": loc.reason, "position_error_m": pe,
            "rotation_error_deg": re, "valid": bool(loc.ok and pe < VALID_M and re < VALID_DEG),
            "R": loc.R.tolist() if loc.ok else None, "t": loc.t.tolist() if loc.ok else None,
            "predict_ms": pm, "localize_ms": lm,
        })  # fmt: skip
    return dist.gather(rows, len(setup.test)), merge_timings(dist.allgather(timing))


#: The per-frame values behind each headline metric, and their statistic over frames.
_HEADLINE = (
    ("valid_20cm_20deg", "valid", "mean"),
    ("median_position_error_m", "position_error_m", "median"),
    ("median_rotation_error_deg", "rotation_error_deg", "median"),
)
_STATS = {"mean": lambda x: np.mean(x, axis=1), "median": lambda x: np.median(x, axis=1)}


def _frame_table(runs: list[list[dict]], key: str) -> np.ndarray:
    """``(seeds, frames)`` of one per-frame value (a failed frame: infinite error)."""
    conv = (lambda r: float(r["valid"])) if key == "valid" else (
        lambda r: np.inf if r[key] is None else r[key])  # fmt: skip
    return np.array([[conv(r) for r in rows] for rows in runs], np.float64)


def _replicates(runs: list[list[dict]]) -> tuple[dict, dict]:
    """Estimates and bootstrap replicates of the headline metrics over seeds × frames (the
    bootstrap's frame draws depend only on the frame count: methods on the same frames are
    paired)."""
    from jaxell.metrics import bootstrap

    est, rep = {}, {}
    for name, key, stat in _HEADLINE:
        table = _frame_table(runs, key)
        est[name] = float(_STATS[stat](table.reshape(1, -1))[0])
        rep[name] = bootstrap(table, _STATS[stat])
    return est, rep


def summarise(runs: list[list[dict]]) -> dict:
    """One method on one group of frames, ``runs``: the frames' rows of each training seed.
    Headline metrics (valid fraction, median errors; a failed frame counts as an infinite
    error) as ``{"mean", "lo", "hi"}`` (``mean``: the value over all seeds' frames; a median
    that is infinite, over half the frames failed, is None), fraction localised, timings."""
    from jaxell.metrics import interval

    rows = [r for rs in runs for r in rs]
    if not rows:
        return {"frames": 0}
    est, rep = _replicates(runs)
    fin = lambda v: float(v) if np.isfinite(v) else None
    out = {"frames": len(runs[0]), "seeds": len(runs),
           "localized": float(np.mean([r["ok"] for r in rows]))}  # fmt: skip
    for name, _, _ in _HEADLINE:
        out[name] = {k: fin(v) for k, v in interval(rep[name], est[name]).items()}
    out.update({
        # Batched frames share one timed call (compiled before); single frames include
        # their compilation, which the median mostly excludes.
        "localize_ms_median": float(np.median([r["localize_ms"] for r in rows])),
        "localize_ms_mean": float(np.mean([r["localize_ms"] for r in rows])),
        "predict_ms_median": float(np.median([r["predict_ms"] for r in rows])),
    })  # fmt: skip
    return out


def difference(runs_a: list[list[dict]], runs_b: list[list[dict]]) -> dict:
    """Paired difference a − b of the headline metrics on the same frames, ``{"mean", "lo",
    "hi"}`` each (None where a median is infinite), and the ratio of the median position
    errors (a / b, None if either is infinite)."""
    from jaxell.metrics import interval

    ea, ra = _replicates(runs_a)
    eb, rb = _replicates(runs_b)
    out = {}
    for name, _, _ in _HEADLINE:
        d, est = ra[name] - rb[name], ea[name] - eb[name]
        # A replicate where both medians are infinite has no difference: no interval then.
        out[name] = interval(d, est) if np.all(np.isfinite(d)) and np.isfinite(est) else None
    pa, pb = ea["median_position_error_m"], eb["median_position_error_m"]
    out["position_error_ratio"] = (
        float(pa / pb) if np.isfinite(pa) and np.isfinite(pb) and pb > 0 else None
    )
    return out


def _words(diff: dict) -> str:
    from jaxell.metrics import within_noise

    parts = []
    compared = (
        ("valid_20cm_20deg", "valid", True),
        ("median_position_error_m", "median position error", False),
    )
    for name, label, higher in compared:
        d = diff[name]
        if d is None:
            parts.append(f"{label}: no interval (a median is infinite)")
            continue
        if within_noise(d):
            verdict = "tie (within noise)"
        else:
            verdict = "predicted better" if (d["mean"] > 0) == higher else "inscribed better"
        parts.append(f"{label} {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]: {verdict}")
    r = diff["position_error_ratio"]
    if r is not None:
        parts.append(f"median position error ratio predicted / inscribed {r:.2f}")
    return "; ".join(parts)


def _distances(info: dict) -> list[str]:
    if "distance_m" not in info:
        return []
    d, t = info["distance_m"], info["trajectories"]
    part = lambda r: (f"{r.replace('_', '-')} trajectories {t[r]} at {d[r][0]:.2f}–{d[r][1]:.2f} m"
                      if d.get(r) else None)  # fmt: skip
    said = [p for p in map(part, ("train", "in_distribution", "far")) if p]
    return [
        "Split: " + "; ".join(said) + " (horizontal distance to the cameras' centroid).",
        "",
    ]


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


def _iv(v, spec):
    if v is None or v.get("mean") is None:
        return "—"
    lo, hi = (_fmt(v[k], spec) if v[k] is not None and np.isfinite(v[k]) else "∞"
              for k in ("lo", "hi"))  # fmt: skip
    return f"{format(v['mean'], spec)} [{lo}, {hi}]"


def _table(summary: dict) -> list[str]:
    lines = [
        "| group | method | frames | localised | median pos. err. (m) | median rot. err. (°) "
        "| valid (<20 cm, <20°) | localise ms/frame (median) | predict ms/frame (median) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for group, per in summary.items():
        for m, s in per.items():
            if not s.get("frames"):
                continue
            lines.append(
                f"| {group} | {m} | {s['frames']} | {s['localized']:.2f} "
                f"| {_iv(s['median_position_error_m'], '.3f')} "
                f"| {_iv(s['median_rotation_error_deg'], '.2f')} "
                f"| {_iv(s['valid_20cm_20deg'], '.2f')} | {s['localize_ms_median']:.1f} "
                f"| {s['predict_ms_median']:.1f} |"
            )
    return lines


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    _check(args, p)
    from jaxell.detections import detections_json
    from jaxell.nn.train import training_config
    from jaxell.pipeline import distributed as dist
    from jaxell.pipeline import train_networks
    from jaxell.viz import frame_error_plot

    try:
        dist.from_arguments(args)  # before any JAX computation
    except ValueError as e:
        p.error(str(e))
    t0 = time.perf_counter()
    out = args.out
    if dist.is_writer():
        out.mkdir(parents=True, exist_ok=True)
        if args.data is None:  # rendered by process 0 alone, read by all
            from jaxell.data.synth import generate

            generate("room", args.room, images=args.images, seed=args.seed, scale=args.scale)
    dist.barrier("full_pose.data")

    setup = _sevenscenes_setup(args) if args.data is not None else _room_setup(args)
    if args.max_test is not None:
        # Evenly spaced along the trajectory, so that a short run still sees near and far views.
        step = -(-len(setup.test) // args.max_test)
        setup.test, setup.test_views = setup.test[::step], setup.test_views[::step]
        setup.groups = setup.groups[::step]
    if dist.is_writer():
        setup.scene.save(out / "scene_model.json")
    dets, source = _detections(setup, args)
    t_train = time.perf_counter()
    epochs = args.epochs or (DEFAULT_EPOCHS if args.preset == "cpu" else None)
    seeds = [args.seed + k for k in range(args.seeds)]
    nets, records = {}, {}
    for k, seed in enumerate(seeds):
        cfg = training_config(args.preset, epochs=epochs, batch_size=args.batch_size, seed=seed)
        try:
            nets[seed], records[seed] = train_networks(
                setup.scene, setup.train, cfg, out / ("runs" if k == 0 else f"runs-seed{seed}"),
                seed=args.seed,
            )  # fmt: skip
        except ValueError as e:
            raise SystemExit(f"{e} (or drop the object with --objects)") from None
    t_train = time.perf_counter() - t_train
    key = {
        "detections": detections_json([(c.name, d) for c, d in zip(setup.test, dets, strict=True)]),
        "budget": args.budget,
        "refine": args.refine,
        "tta": args.tta,
    }
    # Rows per method and training seed (the inscribed ellipses need no network: one run).
    per_method, timings = {m: [] for m in METHODS}, {}
    for method in METHODS:
        for k, seed in enumerate(seeds if method == "predicted" else seeds[:1]):
            cache = out / (f"localization_{method}.json" if k == 0
                           else f"localization_{method}-seed{seed}.json")  # fmt: skip
            got = json.loads(cache.read_text()) if dist.is_writer() and cache.is_file() else {}
            got = dist.broadcast(got)
            if got.get("key") == key:
                per_method[method].append(got["frames"])
                timings.setdefault(method, got["timing"])
                continue
            rows, timing = localize_method(setup, dets, nets[seed], args, method)
            if dist.is_writer():
                write_json_atomic(cache, {"key": key, "frames": rows, "timing": timing})
            per_method[method].append(rows)
            timings.setdefault(method, timing)
    if not dist.is_writer():
        return {}
    groups = sorted(set(setup.groups))
    select = lambda runs, g: [[x for x in rows if g is None or x["group"] == g] for rows in runs]
    summary, differences = {}, {}
    for g in [None, *groups] if len(groups) > 1 else [None]:
        name = "all" if g is None else g
        summary[name] = {m: summarise(select(r, g)) for m, r in per_method.items()}
        if select(per_method["inscribed"], g)[0]:
            differences[name] = difference(
                select(per_method["predicted"], g), select(per_method["inscribed"], g)
            )
    records = records[seeds[0]]
    title = f"{setup.info['data']}; detections {source}"
    frame_error_plot(
        {m: r[0] for m, r in per_method.items()}, out / "frame_errors.png",
        textwrap.fill(title, 110), (VALID_M, VALID_DEG),
        shaded=[g == "far" for g in setup.groups],
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    train_s = sum(r["train_seconds"] for r in records.values())
    results = {
        "setup": setup.info,
        "objects": len(setup.scene),
        "networks": records,
        "detections": source,
        "summary": summary,
        "difference": differences,
        "seeds": args.seeds,
        "tta": args.tta,
        "localize_timing": timings,
        "train_seconds_total": train_s,
        "train_seconds_this_run": t_train,
        "seconds": seconds,
        "preset": args.preset,
        "epochs": next(iter(records.values()))["epochs"] if records else None,
    }
    write_json_atomic(out / "results.json", results)
    iou = [r["best_val_iou"] for r in records.values()]
    report = [
        "# 6-DoF localisation from several objects (the paper's virtual scene, Table 1)",
        "",
        f"Data: {setup.info['data']}; {len(setup.scene)} objects in the scene model; "
        f"{len(setup.test)} test frames; detections {source}; preset `{args.preset}`, "
        f"{results['epochs']} epochs; {seconds / 60:.1f} min.",
        "",
        f"Every interval: 95 % bootstrap over "
        f"{'training seeds × ' if args.seeds > 1 else ''}test frames"
        f"{'' if args.seeds > 1 else ' (one training seed)'}.",
        "",
        *_table(summary),
        "",
        "Predicted − inscribed (paired; a tie when the interval holds 0):",
        "",
        *(f"- **{g}**: {_words(d)}." for g, d in differences.items()),
        "",
        *_distances(setup.info),
        f"Training: {len(records)} networks, {train_s:.0f} s in all "
        f"(mean best validation IoU {np.mean(iou) if iou else float('nan'):.3f}).",
        "",
        *(
            f"Localisation ({m}): {t['batched_frames']} frames in one batched call, "
            f"{t['batch_call_s']:.2f} s ({t['batch_first_call_s']:.1f} s with compilation)."
            for m, t in timings.items()
        ),
        "",
        "![per-frame errors](frame_errors.png)",
        "",
    ]
    write_text_atomic(out / "report.md", "\n".join(report))
    print("\n".join(report[:-3]))
    print(f"wrote {out}/results.json, report.md and frame_errors.png in {seconds / 60:.1f} min")
    return results


if __name__ == "__main__":
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache()  # compiled programs reused by the next run (jaxell.cache)
    main()
