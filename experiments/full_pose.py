"""6-DoF camera pose from several objects (the paper's virtual scene, Table 1): predicted vs
inscribed ellipses inside the same RANSAC.

    python -m experiments.full_pose                         # synthetic room, simulated detections
    python -m experiments.full_pose --detections dets.json  # the room with a detector's output
    python -m experiments.full_pose --data 7scenes/chess --scene-model chess.json \\
        --detections dets.json                              # 7-Scenes (train / test splits)

**Data (default).** One synthetic ``room`` scene (``jaxell.data.synth``, seed ``--seed``):
8–12 objects, categories repeating (three chairs), cameras on a loop of ``ROOM_LOOP`` = 120
views at 3.65–4.85 m from the scene centre, the loop repeating with fresh jitter; ``--images``
= 360 views are three loops. The generator has no separate trajectories, so the split is by
loop and by distance: the last loop (the last ``min(120, images // 2)`` views) is the test
trajectory, the loops before it (two, like the paper's three training trajectories) the
training ones, of which only the *nearer* half is used (horizontal distance to the cameras'
centroid ≤ its median; 120 views). Test frames are reported as ``near`` (≤ that median) and
``far`` (farther than every training view; default scene: training views at 3.06–3.92 m, test
views at 3.03–4.77 m, as the report prints). The room's walls bound the distance: the paper's
test 3 went to 8 m, this one to < 5 m.

**Scene model.** One ellipsoid per object instance, reconstructed (``build_scene_model``) from
the ellipses inscribed in its visible boxes in ``--recon-views`` = 3 training views (the most
spread camera centres among views where ≥ 90 % of it is visible, or among the most visible
quarter of its views if it is never seen whole).

**Networks.** One regressor per instance (the paper's choice; each of the three chairs has its
own), trained on its training crops (visible ≥ 50 %) labelled by projecting its ellipsoid,
preset ``--preset``; the default ``cpu`` preset's 150 epochs are reduced to ``--epochs`` = 40
(its learning-rate halvings moved in proportion) so that the 8 networks of the default scene
train in a few minutes on the 2-core CPU: the whole default run, rendering included, took
375 s on the shared CPU (``docs/results/full_pose.md``).

**Detections.** Simulated per test frame (seeded by frame) from the true visible boxes of the
instances ≥ ``--min-visib`` visible: each box corner coordinate moves by N(0, ``--jitter``²) px,
each true detection is dropped with probability ``--miss``, and Poisson(``--fp``) false
positives per frame are added (uniform centre in the image, side 20–150 px, a random category
of the scene, score 0.5). They are written to ``detections.json`` (the ``load_detections``
format, xyxy), and ``--detections PATH`` reads such a file instead (``--bbox-format``).

**Localisation.** ``jaxell.pose.ransac`` (RANSAC over P3P hypotheses, ``--budget`` minimal
sets; no refinement, as in the paper, unless ``--refine``): frames with ≥ 3 detections in one
``localize_batch`` call (run twice, the second timed: compilation excluded), the others with
``localize`` (P2E for two detections). (a) With the ellipses predicted by every candidate
instance's network from the detection's crop, (b) with the ellipses inscribed in the boxes.
Reported: median position / orientation errors, the fraction valid (< 20 cm and < 20°; a frame
without a pose counts as invalid and as an infinite error), per group, ms per frame
(prediction and localisation separately), training time.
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
DEFAULT_IMAGES = 360
DEFAULT_EPOCHS = 40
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
    p.add_argument("--seed", type=int, default=0)
    return p


def _check(args, p):
    if args.images < 8:
        p.error(f"--images must be >= 8, got {args.images}")
    if not 0 < args.scale <= 2:
        p.error(f"--scale must be in (0, 2], got {args.scale}")
    if args.recon_views < 3:
        p.error(f"--recon-views must be >= 3, got {args.recon_views}")
    if args.epochs is not None and args.epochs < 1:
        p.error(f"--epochs must be >= 1, got {args.epochs}")
    if args.batch_size is not None and args.batch_size < 1:
        p.error(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.jitter < 0:
        p.error(f"--jitter must be >= 0, got {args.jitter}")
    if not 0 <= args.miss <= 1:
        p.error(f"--miss must be in [0, 1], got {args.miss}")
    if args.fp < 0:
        p.error(f"--fp must be >= 0, got {args.fp}")
    if not 0 <= args.min_visib <= 1:
        p.error(f"--min-visib must be in [0, 1], got {args.min_visib}")
    if args.budget < 1:
        p.error(f"--budget must be >= 1, got {args.budget}")
    if args.max_test is not None and args.max_test < 1:
        p.error(f"--max-test must be >= 1, got {args.max_test}")
    if args.data is not None and (args.scene_model is None or args.detections is None):
        p.error(
            "--data (7-Scenes) needs --scene-model (the scene's ellipsoids, reference JSON) "
            "and --detections (a detector's boxes for the test frames)"
        )
    if args.detections is not None and not args.detections.is_file():
        p.error(f"--detections: file not found: {args.detections}")
    if args.scene_model is not None and not args.scene_model.is_file():
        p.error(f"--scene-model: file not found: {args.scene_model}")


# ----------------------------------------------------------------------------- data


@dataclasses.dataclass(eq=False)
class TestFrame:
    """A test image, its true world→camera pose and the true visible boxes (for simulation)."""

    name: str
    image_path: Path
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    group: str
    boxes: np.ndarray  # (n, 4) xyxy
    object_ids: np.ndarray  # (n,)
    categories: np.ndarray  # (n,)
    visib: np.ndarray  # (n,)


@dataclasses.dataclass(eq=False)
class Setup:
    """What localisation needs: the scene model, per-object training frames, test frames."""

    scene: object
    train: dict  # object id → list[ObjectFrame]
    test: list
    info: dict


def _farthest(centres: np.ndarray, first: int, k: int) -> list[int]:
    """``k`` indices of well-spread points (greedy farthest point from ``first``)."""
    chosen = [first]
    while len(chosen) < min(k, len(centres)):
        d = np.linalg.norm(centres[:, None] - centres[chosen][None], axis=-1).min(axis=1)
        chosen.append(int(np.argmax(d)))
    return chosen


def _room_setup(args, out: Path) -> Setup:
    from jaxell.data import BopDataset
    from jaxell.data.scene import BoxAnnotation, build_scene_model
    from jaxell.data.synth import generate
    from jaxell.data.synth.objects import by_id
    from jaxell.data.synth.scenes import ROOM_LOOP
    from jaxell.workflow import ObjectFrame

    generate("room", args.room, images=args.images, seed=args.seed, scale=args.scale)
    frames = sorted(BopDataset(args.room, "test", scenes=[1]), key=lambda f: f.im_id)
    frames = [f for f in frames if f.im_id < args.images]
    # The last loop is the test trajectory, the loops before it the training trajectories.
    n_traj = len(frames) - min(ROOM_LOOP, len(frames) // 2)
    centres = np.stack([-f.R_w2c.T @ f.t_w2c for f in frames])
    dist = np.linalg.norm(centres[:, :2] - centres[:, :2].mean(0), axis=1)
    threshold = float(np.median(dist[:n_traj]))
    train_frames = [
        f for f, d in zip(frames[:n_traj], dist[:n_traj], strict=True) if d <= threshold
    ]
    wanted = None if args.objects is None else set(args.objects)
    ids = sorted({o.gt_index for f in frames for o in f.objects})
    if wanted is not None:
        unknown = wanted - set(ids)
        if unknown:
            raise SystemExit(f"--objects: unknown instance ids {sorted(unknown)}; known: {ids}")
        ids = [i for i in ids if i in wanted]
    category = {o.gt_index: o.obj_id for f in frames for o in f.objects}

    def visible(f, o, v):
        return o.gt_index in ids and o.bbox_visib is not None and (o.visib_fract or 0.0) >= v

    train: dict[int, list] = {i: [] for i in ids}
    recon: list[BoxAnnotation] = []
    for i in ids:
        hits = [(f, o) for f in train_frames for o in f.objects if o.gt_index == i]
        hits = [(f, o) for f, o in hits if visible(f, o, 0.5)]
        train[i] = [
            ObjectFrame(
                f.image_path, f.K, f.R_w2c, f.t_w2c, np.asarray(o.bbox_visib, float),
                o.mask_visib_path, float(o.visib_fract),
            )
            for f, o in hits
        ]  # fmt: skip
        # Reconstruction views: well-spread cameras among those that see ≥ 90 % of the object.
        full = [(f, o) for f, o in hits if o.visib_fract >= 0.9]
        if len(full) < 3:  # never seen whole: the most visible quarter of its views
            full = sorted(hits, key=lambda h: -h[1].visib_fract)[: max(3, len(hits) // 4)]
        if len(full) < 3:
            raise SystemExit(
                f"object {i} ({by_id(category[i])}): visible in {len(hits)} training views, "
                "needs 3 (use more --images or drop it with --objects)"
            )
        c = np.stack([-f.R_w2c.T @ f.t_w2c for f, _ in full])
        first = int(np.argmax([o.visib_fract for _, o in full]))
        for k in _farthest(c, first, args.recon_views):
            f, o = full[k]
            recon.append(BoxAnnotation(f.name, i, o.obj_id, tuple(o.bbox_visib.tolist())))
    images = {f.name: f.calibrated() for f in train_frames}
    labels = {c: by_id(c) for c in set(category.values())}
    scene = build_scene_model(images, recon, labels, up=np.array([0.0, 0.0, 1.0]))
    test = []
    for f, d in zip(frames[n_traj:], dist[n_traj:], strict=True):
        vis = [o for o in f.objects if visible(f, o, args.min_visib)]
        test.append(
            TestFrame(
                f.name, f.image_path, f.K, f.R_w2c, f.t_w2c, "far" if d > threshold else "near",
                np.array([o.bbox_visib for o in vis], float).reshape(-1, 4),
                np.array([o.gt_index for o in vis], int),
                np.array([o.obj_id for o in vis], int),
                np.array([o.visib_fract for o in vis], float),
            )
        )  # fmt: skip
    info = {
        "data": f"synthetic room ({args.room}, seed {args.seed}, {len(frames)} views)",
        "train_views": len(train_frames),
        "distance_threshold_m": threshold,
        "train_distance_m": [float(dist[:n_traj].min()), threshold],
        "test_distance_m": [float(dist[n_traj:].min()), float(dist[n_traj:].max())]
        if len(frames) > n_traj
        else None,
    }
    return Setup(scene, train, test, info)


def _sevenscenes_setup(args, out: Path) -> Setup:
    """7-Scenes: the given scene model; training frames labelled by projection (``annotate``)
    with the ellipse's box clipped to the image as the crop box; test frames = the test split
    frames that have an entry in ``--detections`` (no true boxes: no simulation)."""
    from jaxell.data.scene import SceneModel, annotate
    from jaxell.data.sevenscenes import SevenScenes
    from jaxell.workflow import ObjectFrame

    scene = SceneModel.load(args.scene_model)
    root, name = args.data.parent, args.data.name
    train_ds = SevenScenes(root, name, "train")
    test_ds = SevenScenes(root, name, "test")
    by_name = {f.name: f for f in train_ds}
    ids = list(scene.object_ids) if args.objects is None else list(args.objects)
    train: dict[int, list] = {int(i): [] for i in ids}
    for lab in annotate(scene, train_ds.calibrated_images()):
        if lab.object_id not in train:
            continue
        f = by_name[lab.image]
        b = np.clip(lab.bbox, [0, 0, 0, 0], [f.width - 1, f.height - 1] * 2)
        if b[2] - b[0] < 4 or b[3] - b[1] < 4:
            continue
        train[lab.object_id].append(
            ObjectFrame(f.image_path, f.K, f.R, f.t, b, None, lab.inside_fraction)
        )
    test = [
        TestFrame(
            f.name, f.image_path, f.K, f.R, f.t, f"seq-{f.sequence:02d}", np.zeros((0, 4)),
            np.zeros(0, int), np.zeros(0, int), np.zeros(0),
        )
        for f in test_ds
    ]  # fmt: skip
    info = {"data": f"7-Scenes {args.data}", "train_views": len(train_ds)}
    return Setup(scene, train, test, info)


# ----------------------------------------------------------------------------- detections


def simulate_detections(frame: TestFrame, categories, args, seed: int):
    """Noisy boxes of the visible objects, misses and false positives (module docstring)."""
    from jaxell.data._files import read_image
    from jaxell.detections import Detections

    rng = np.random.default_rng([seed, zlib.crc32(frame.name.encode())])
    keep = rng.uniform(size=len(frame.boxes)) >= args.miss
    boxes = frame.boxes[keep] + rng.normal(0.0, args.jitter, (int(keep.sum()), 4))
    cats = frame.categories[keep]
    h, w = read_image(frame.image_path).shape[:2]
    n_fp = int(rng.poisson(args.fp))
    c = rng.uniform([0, 0], [w, h], (n_fp, 2))
    s = rng.uniform(20, 150, (n_fp, 2))
    fp = np.concatenate([c - s / 2, c + s / 2], axis=1)
    boxes = np.concatenate([boxes, fp])
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], -0.5, w - 0.5)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], -0.5, h - 0.5)
    cats = np.concatenate([cats, rng.choice(categories, n_fp)]).astype(int)
    ok = (boxes[:, 2] - boxes[:, 0] > 2) & (boxes[:, 3] - boxes[:, 1] > 2)
    scores = np.concatenate([np.ones(int(keep.sum())), np.full(n_fp, 0.5)])
    return Detections(boxes[ok], cats[ok], scores[ok])


def _detections_json(frames, dets) -> list:
    return [
        {
            "file_name": f.name,
            "detections": [
                {"category_id": int(c), "score": float(s), "bbox": [float(v) for v in b]}
                for b, c, s in zip(d.boxes, d.categories, d.scores, strict=True)
            ],
        }
        for f, d in zip(frames, dets, strict=True)
    ]


def _load_detections(path, fmt, frames):
    from jaxell.detections import Detections, load_detections

    table = load_detections(path, fmt)
    out = []
    for f in frames:
        d = table.get(f.name, table.get(f.image_path.name))
        out.append(d if d is not None else Detections(np.zeros((0, 4)), [], []))
    return out


# ----------------------------------------------------------------------------- networks


def train_networks(setup: Setup, args, out: Path) -> dict:
    """One network per object (cached: ``out/objects/<id>.json`` + ``out/runs/obj_<id>``)."""
    from tqdm import tqdm

    from jaxell.geometry import Ellipsoid
    from jaxell.nn.predict import load_network
    from jaxell.nn.train import TRAIN_PRESETS, train
    from jaxell.workflow import ellipse_data, project_labels

    cfg = dataclasses.replace(TRAIN_PRESETS[args.preset], seed=args.seed)
    epochs = args.epochs or (DEFAULT_EPOCHS if args.preset == "cpu" else cfg.epochs)
    if epochs != cfg.epochs and cfg.lr_halve_at is not None:
        # The preset's learning-rate schedule, compressed to the reduced epochs.
        at = np.atleast_1d(cfg.lr_halve_at) * epochs / cfg.epochs
        cfg = dataclasses.replace(cfg, lr_halve_at=tuple(sorted({max(1, int(a)) for a in at})))
    cfg = dataclasses.replace(cfg, epochs=epochs)
    if args.batch_size:
        cfg = dataclasses.replace(cfg, batch_size=args.batch_size)
    nets, records = {}, {}
    q = setup.scene.ellipsoids
    for i, oid in enumerate(tqdm(setup.scene.object_ids, desc="networks", unit="obj")):
        oid = int(oid)
        if oid not in setup.train:
            continue
        run = out / "runs" / f"obj_{oid}"
        cache = out / "objects" / f"{oid}.json"
        if cache.is_file():
            records[oid] = json.loads(cache.read_text())
        else:
            t0 = time.perf_counter()
            frames = setup.train[oid]
            ell = Ellipsoid(q.center[i], q.axes[i], q.rotation[i])
            labels, ok = project_labels(ell, frames)
            frames = [f for f, k in zip(frames, ok, strict=True) if k]
            data = ellipse_data(frames, labels[ok])
            rng = np.random.default_rng([args.seed, oid])
            val = np.sort(rng.permutation(len(data))[: max(2, len(data) // 6)])
            fit = np.setdiff1d(np.arange(len(data)), val)
            if len(fit) < cfg.batch_size:
                raise SystemExit(
                    f"object {oid}: {len(fit)} training crops < batch size {cfg.batch_size}; "
                    "use more --images or drop it with --objects"
                )
            res = train(data.subset(fit), data.subset(val), cfg, run, progress=False)
            records[oid] = {
                "object_id": oid,
                "category_id": int(setup.scene.category_ids[i]),
                "train_crops": len(fit),
                "val_crops": len(val),
                "epochs": epochs,
                "best_val_iou": float(res.best_iou),
                "train_seconds": time.perf_counter() - t0,
            }
            write_json_atomic(cache, records[oid])
        nets[oid] = load_network(run / "best")
    return nets, records


def predicted_ellipses(image, dets, scene, nets):
    """``Ellipse (D, H)``: detection ``d`` through the network of each candidate instance of its
    category (scene order); padding columns (and instances without a network) hold the
    inscribed ellipse."""
    from jaxell.geometry import Ellipse, ellipse_from_box
    from jaxell.nn.predict import predict_ellipses

    D = len(dets)
    per_cat = {
        int(c): [
            int(o) for o, k in zip(scene.object_ids, scene.category_ids, strict=True) if k == c
        ]
        for c in np.unique(scene.category_ids)
    }
    H = max(len(v) for v in per_cat.values())
    ins = ellipse_from_box(dets.boxes)
    center = np.repeat(np.asarray(ins.center)[:, None], H, 1)
    axes = np.repeat(np.asarray(ins.axes)[:, None], H, 1)
    angle = np.repeat(np.asarray(ins.angle)[:, None], H, 1)
    for c in np.unique(dets.categories):
        rows = np.flatnonzero(dets.categories == c)
        cols = [(h, nets[o]) for h, o in enumerate(per_cat.get(int(c), [])) if o in nets]
        if not cols or D == 0:
            continue
        e = predict_ellipses(image, dets.boxes[rows], [n for _, n in cols])
        for j, (h, _) in enumerate(cols):
            center[rows, h] = e.center[:, j]
            axes[rows, h] = e.axes[:, j]
            angle[rows, h] = e.angle[:, j]
    return Ellipse(center, axes, angle)


# ----------------------------------------------------------------------------- localisation


def localize_frames(setup: Setup, dets, nets, args, method: str) -> tuple[list[dict], dict]:
    """Per test frame: pose errors, validity and timings for one method.

    Frames with ≥ 3 usable detections (and the same K) are localised in one ``localize_batch``
    call, run twice: the first compiles, the second is timed (its time shared by the frames);
    the others one by one with ``localize``.
    """
    from tqdm import tqdm

    from jaxell.data._files import read_image
    from jaxell.detections import Detections
    from jaxell.metrics import position_error, rotation_error_deg
    from jaxell.pose.ransac import LocalizeConfig, localize, localize_batch

    config = LocalizeConfig(budget=args.budget, seed=args.seed, refine=args.refine)
    inputs, predict_ms = [], []
    for f, d in tqdm(list(zip(setup.test, dets, strict=True)), desc=method, unit="frame"):
        t0 = time.perf_counter()
        if method == "predicted" and len(d):
            im = read_image(f.image_path)
            im = np.repeat(im[..., None], 3, -1) if im.ndim == 2 else im[..., :3]
            d = Detections(
                d.boxes, d.categories, d.scores, predicted_ellipses(im, d, setup.scene, nets)
            )
        predict_ms.append(1000 * (time.perf_counter() - t0))
        inputs.append(d)
    n = len(inputs)
    K0 = setup.test[0].K if n else None
    batched = [
        i
        for i, d in enumerate(inputs)
        if np.isin(d.categories, setup.scene.category_ids).sum() >= 3
        and np.array_equal(setup.test[i].K, K0)
    ]
    locs, loc_ms = [None] * n, [0.0] * n
    timing = {"batched_frames": len(batched), "batch_first_call_s": 0.0, "batch_call_s": 0.0}
    if batched:
        frames = [inputs[i] for i in batched]
        t0 = time.perf_counter()
        localize_batch(frames, setup.scene, K0, config=config)
        t1 = time.perf_counter()
        out = localize_batch(frames, setup.scene, K0, config=config)
        t2 = time.perf_counter()
        timing.update(batch_first_call_s=t1 - t0, batch_call_s=t2 - t1)
        for i, loc in zip(batched, out, strict=True):
            locs[i], loc_ms[i] = loc, 1000 * (t2 - t1) / len(batched)
    for i in range(n):
        if locs[i] is None:
            t0 = time.perf_counter()
            locs[i] = localize(inputs[i], setup.scene, setup.test[i].K, config=config)
            loc_ms[i] = 1000 * (time.perf_counter() - t0)
    rows = []
    for f, d, loc, pm, lm in zip(setup.test, inputs, locs, predict_ms, loc_ms, strict=True):
        pe = float(position_error(loc.R, loc.t, f.R, f.t)) if loc.ok else None
        re = float(rotation_error_deg(loc.R, f.R)) if loc.ok else None
        rows.append(
            {
                "name": f.name,
                "group": f.group,
                "detections": len(d),
                "ok": bool(loc.ok),
                "solver": loc.solver,
                "reason": loc.reason,
                "position_error_m": pe,
                "rotation_error_deg": re,
                "valid": bool(loc.ok and pe < VALID_M and re < VALID_DEG),
                "R": loc.R.tolist() if loc.ok else None,
                "t": loc.t.tolist() if loc.ok else None,
                "predict_ms": pm,
                "localize_ms": lm,
            }
        )
    return rows, timing


def summarise(rows: list[dict]) -> dict:
    """Medians (a failed frame counts as an infinite error), fraction valid, timings."""
    if not rows:
        return {"frames": 0}
    inf = lambda v: np.inf if v is None else v
    pe = np.array([inf(r["position_error_m"]) for r in rows])
    re = np.array([inf(r["rotation_error_deg"]) for r in rows])
    med = lambda x: float(np.median(x)) if np.isfinite(np.median(x)) else None
    return {
        "frames": len(rows),
        "localized": float(np.mean([r["ok"] for r in rows])),
        "median_position_error_m": med(pe),
        "median_rotation_error_deg": med(re),
        "valid_20cm_20deg": float(np.mean([r["valid"] for r in rows])),
        # Batched frames share one timed call (compiled before); single frames include
        # their compilation, which the median mostly excludes.
        "localize_ms_median": float(np.median([r["localize_ms"] for r in rows])),
        "localize_ms_mean": float(np.mean([r["localize_ms"] for r in rows])),
        "predict_ms_median": float(np.median([r["predict_ms"] for r in rows])),
    }


def error_plot(per_method: dict, path: Path, title: str) -> None:
    """Per-frame position and orientation errors (log scale; failures drawn at the top)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxell.io import write_bytes_atomic

    fig, axs = plt.subplots(2, 1, figsize=(7.0, 5.0), dpi=100, sharex=True)
    keys = (("position_error_m", "position error (m)", VALID_M),
            ("rotation_error_deg", "orientation error (°)", VALID_DEG))  # fmt: skip
    for ax, (key, label, limit) in zip(axs, keys, strict=True):
        top = 1.0
        for rows in per_method.values():
            v = np.array([np.nan if r[key] is None else r[key] for r in rows])
            if np.isfinite(v).any():
                top = max(top, float(np.nanmax(v)) * 2)
        for method, rows in per_method.items():
            v = np.array([top if r[key] is None else max(r[key], 1e-4) for r in rows])
            ax.plot(np.arange(len(v)), v, ".-", ms=3, lw=0.6, label=method)
        rows = next(iter(per_method.values()))
        far = np.array([r["group"] == "far" for r in rows])
        for k in np.flatnonzero(far):
            ax.axvspan(k - 0.5, k + 0.5, color="0.9", lw=0)
        ax.axhline(limit, color="k", lw=0.6, ls="--")
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[1].set_xlabel("test frame (grey: far group; failures at the top)")
    axs[0].set_title(title, fontsize=8)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())


def _distances(info: dict) -> list[str]:
    if "distance_threshold_m" not in info:
        return []
    a, b = info["train_distance_m"]
    test = info.get("test_distance_m") or [float("nan")] * 2
    return [
        f"Split: {info['train_views']} training views at {a:.2f}–{b:.2f} m, test views at "
        f"{test[0]:.2f}–{test[1]:.2f} m (horizontal distance to the cameras' centroid; "
        f"far: > {info['distance_threshold_m']:.2f} m, beyond every training view).",
        "",
    ]


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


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
                f"| {_fmt(s['median_position_error_m'], '.3f')} "
                f"| {_fmt(s['median_rotation_error_deg'], '.2f')} "
                f"| {s['valid_20cm_20deg']:.2f} | {s['localize_ms_median']:.1f} "
                f"| {s['predict_ms_median']:.1f} |"
            )
    return lines


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    _check(args, p)
    t0 = time.perf_counter()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    setup = _sevenscenes_setup(args, out) if args.data is not None else _room_setup(args, out)
    if args.max_test is not None:
        # Evenly spaced along the trajectory, so that a short run still sees near and far views.
        step = -(-len(setup.test) // args.max_test)
        setup.test = setup.test[::step]
    setup.scene.save(out / "scene_model.json")
    if args.detections is not None:
        dets = _load_detections(args.detections, args.bbox_format, setup.test)
        source = f"read from {args.detections}"
    else:
        cats = np.unique(setup.scene.category_ids)
        dets = [simulate_detections(f, cats, args, args.seed) for f in setup.test]
        write_json_atomic(out / "detections.json", _detections_json(setup.test, dets))
        source = (
            f"simulated: corner σ {args.jitter:g} px, miss {args.miss:g}, "
            f"{args.fp:g} false positives/frame, objects ≥ {args.min_visib:g} visible"
        )
    t_train = time.perf_counter()
    nets, records = train_networks(setup, args, out)
    t_train = time.perf_counter() - t_train
    per_method, timings = {}, {}
    for method in METHODS:
        cache = out / f"localization_{method}.json"
        key = {
            "detections": _detections_json(setup.test, dets),
            "budget": args.budget,
            "refine": args.refine,
        }
        if cache.is_file():
            got = json.loads(cache.read_text())
            if got.get("key") == key:
                per_method[method], timings[method] = got["frames"], got["timing"]
                continue
        per_method[method], timings[method] = localize_frames(setup, dets, nets, args, method)
        write_json_atomic(
            cache, {"key": key, "frames": per_method[method], "timing": timings[method]}
        )
    groups = sorted({f.group for f in setup.test})
    summary = {"all": {m: summarise(r) for m, r in per_method.items()}}
    if len(groups) > 1:
        for g in groups:
            summary[g] = {
                m: summarise([x for x in r if x["group"] == g]) for m, r in per_method.items()
            }
    title = f"{setup.info['data']}; detections {source}"
    error_plot(per_method, out / "frame_errors.png", textwrap.fill(title, 110))
    seconds = time.perf_counter() - t0
    train_s = sum(r["train_seconds"] for r in records.values())
    results = {
        "setup": setup.info,
        "objects": len(setup.scene),
        "networks": records,
        "detections": source,
        "summary": summary,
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
        *_table(summary),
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
