"""The paper's deployment procedure in a new environment, end to end, on a synthetic room.

    python -m experiments.new_scene                       # 1024×768 room, SfM, training
    python -m experiments.new_scene --no-train            # inscribed ellipses only
    python -m experiments.new_scene --cameras truth       # skip SfM (renderer's cameras)

What a user does (the paper's Sec. 4.1 and 5.4): take images of the room; calibrate them by
structure from motion (pycolmap, ``jaxell.data.colmap.run_sfm``, on the *training* images
only); draw a box around every object in 3 images (here the renderer's visible boxes of 3
well-spread training views stand in for a person's clicks); reconstruct one ellipsoid per
object in the SfM frame (``build_scene_model``); label every training image by projecting
the ellipsoids (``annotate``); train one ellipse regressor per object instance; then localise
new (test) images from their detections (the renderer's visible boxes stand in for a detector)
with ``jaxell.pose.ransac.localize`` (P3P in RANSAC over ellipse–ellipsoid associations).

Evaluation, in the renderer's (metric) frame: the SfM frame is aligned to it by the
least-squares similarity of the registered training cameras' centres (``workflow.umeyama``).
Reported: the SfM registration rate, the alignment residual and the scale error; per object
the distance of the ellipsoid's centre, its axis error and the IoU of its projections into
the test views against the same boxes reconstructed with the true cameras; and the test
poses (median position and orientation error, fraction within 20 cm and 20°), with the
predicted ellipses and with the ellipses inscribed in the boxes (no training needed).

Images: ``--images`` views of the room's camera loop (default 60: half of the loop, 2–6 m
from the objects); every 4th is a test image, the others train. Default run (measured, see
docs/results/new_scene.md, on the 2-core CPU shared with other jobs): 5.4 min in all —
rendering 24 s, SfM 22 s, the 8 networks of the room (the ``cpu`` preset's model, ``--epochs
100`` at the preset's initial rate on ``--samples 64`` crops each, resampled so that every
network shares one compilation) 253 s, localisation 16 s. 100 epochs rather than the
preset's 150 keep the default run within 10 minutes even under the heavier load seen during
development (the same training took 326 s then, rendering 90 s and SfM 97 s). Writes
``results.json``, ``report.md``, ``position_error.png`` and ``localisation.png`` into
``--out``; resumable (SfM, scene models, training runs and the localisation are cached there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic

DEFAULT_IMAGES = 60
DEFAULT_SCALE = 1.6  # 1024×768: pycolmap's SfM registers the room at this size
DEFAULT_EPOCHS = 100
DEFAULT_SAMPLES = 64
#: A detection (test) or a training crop needs this much of the object visible.
MIN_VISIB = 0.3
#: Annotated views: the object at least this visible and its box clear of the image border.
ANNOTATE_VISIB = 0.9


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.new_scene", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, help="where the synthetic room is rendered")
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="views of the room")
    p.add_argument("--scale", type=float, default=DEFAULT_SCALE, help="resolution / 640×480")
    p.add_argument("--test-every", type=int, default=4, help="every k-th image is a test image")
    p.add_argument("--cameras", choices=["sfm", "truth"], default="sfm")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--epochs", type=int, help=f"override the preset's (cpu: {DEFAULT_EPOCHS})")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="crops per network")
    p.add_argument("--no-train", action="store_true", help="inscribed ellipses only")
    p.add_argument("--out", type=Path, default=Path("results/new_scene"))
    p.add_argument("--seed", type=int, default=0)
    return p


def _check(args):
    if args.images < 8:
        raise SystemExit(f"--images must be >= 8, got {args.images}")
    if not 0.25 <= args.scale <= 4:
        raise SystemExit(f"--scale must be in [0.25, 4], got {args.scale}")
    if not 2 <= args.test_every <= args.images // 2:
        raise SystemExit(f"--test-every must be in [2, images/2], got {args.test_every}")
    if args.epochs is not None and args.epochs < 1:
        raise SystemExit(f"--epochs must be >= 1, got {args.epochs}")
    if args.samples < 16:
        raise SystemExit(f"--samples must be >= 16 (one batch), got {args.samples}")


# ---------------------------------------------------------------------- frames and cameras


def _truth_camera(f):
    """The renderer's camera of a frame, named by its file (as SfM names it)."""
    from jaxell.data.types import CalibratedImage

    return CalibratedImage(
        f.image_path.name, f.K, f.R_w2c, f.t_w2c, f.width, f.height, f.image_path
    )


def _sfm_cameras(train, out: Path, mode: str) -> tuple[dict, dict]:
    """Calibrated training images ``{name: CalibratedImage}`` and SfM facts (cached)."""
    from jaxell.data.colmap import load_cameras, run_sfm

    if mode == "truth":
        return {f.image_path.name: _truth_camera(f) for f in train}, {"mode": "truth"}
    sfm = out / "sfm"
    done = sfm / "done.json"
    if done.is_file():
        info = json.loads(done.read_text())
    else:
        images = sfm / "images"
        images.mkdir(parents=True, exist_ok=True)
        for f in train:
            link = images / f.image_path.name
            if not link.exists():
                os.symlink(f.image_path.absolute(), link)
        t0 = time.perf_counter()
        model = run_sfm(images, sfm)
        info = {"mode": "sfm", "model": str(model.relative_to(sfm)), "seconds": 0.0}
        info["seconds"] = time.perf_counter() - t0
        write_json_atomic(done, info)
    cams = load_cameras(sfm / info["model"], image_dir=sfm / "images")
    return {c.name: c for c in cams}, info


def _alignment(cams: dict, truth: dict) -> tuple[tuple, dict]:
    """Similarity SfM → truth from the camera centres, and how well it fits."""
    from jaxell.metrics import rotation_error_deg
    from jaxell.workflow import umeyama

    names = sorted(cams)
    A = np.stack([cams[n].center for n in names])
    B = np.stack([truth[n].center for n in names])
    s, Ra, b = umeyama(A, B)
    res = np.linalg.norm(s * A @ Ra.T + b - B, axis=1)
    i, j = np.triu_indices(len(names), 1)
    d_s = np.linalg.norm(A[i] - A[j], axis=1)
    d_t = np.linalg.norm(B[i] - B[j], axis=1)
    keep = d_t > 0.1  # pairs too close give noisy ratios
    scale_err = np.abs(s * d_s[keep] / d_t[keep] - 1)
    R_al = np.stack([cams[n].R @ Ra.T for n in names])
    R_tr = np.stack([truth[n].R for n in names])
    rot = np.asarray(rotation_error_deg(R_al, R_tr))
    K_err = np.abs(np.stack([cams[n].K - truth[n].K for n in names])).max()
    stats = {
        "scale_sfm_to_m": float(s),
        "centre_residual_rms_m": float(np.sqrt(np.mean(res**2))),
        "centre_residual_max_m": float(res.max()),
        "scale_error_median": float(np.median(scale_err)) if keep.any() else 0.0,
        "scale_error_max": float(scale_err.max()) if keep.any() else 0.0,
        "rotation_residual_median_deg": float(np.median(rot)),
        "intrinsics_error_max_px": float(K_err),
    }
    return (s, Ra, b), stats


def _to_truth(q, sim):
    """An `Ellipsoid` (N,) moved by the similarity ``X ↦ s R X + b``."""
    from jaxell.geometry import Ellipsoid

    s, Ra, b = sim
    return Ellipsoid(
        np.asarray(q.center) @ (s * Ra).T + b,
        s * np.asarray(q.axes),
        np.einsum("ij,njk->nik", Ra, np.asarray(q.rotation)),
    )


# ---------------------------------------------------------------------- annotation


def _pick_views(frames_with_obj, cams, k=3) -> list:
    """``k`` annotated views of one object: clearly visible, spread along the trajectory
    (farthest point on the SfM camera centres, from the most visible view)."""
    ok = [(f, o) for f, o in frames_with_obj if f.image_path.name in cams]
    good = [
        (f, o)
        for f, o in ok
        if o.visib_fract >= ANNOTATE_VISIB
        and o.bbox_visib[0] > 1
        and o.bbox_visib[1] > 1
        and o.bbox_visib[2] < f.width - 2
        and o.bbox_visib[3] < f.height - 2
    ]
    if len(good) < k:
        good = sorted(ok, key=lambda fo: -fo[1].visib_fract)[: max(k, len(good))]
    if len(good) < k:
        return []
    C = np.stack([cams[f.image_path.name].center for f, _ in good])
    chosen = [int(np.argmax([o.visib_fract for _, o in good]))]
    while len(chosen) < k:
        d = np.linalg.norm(C[:, None] - C[chosen][None], axis=-1).min(axis=1)
        chosen.append(int(np.argmax(d)))
    return [good[i] for i in chosen]


def _annotate_boxes(train, cams) -> tuple[list, list[int]]:
    """Box annotations (3 per object instance) and the instances left out (too few views)."""
    from jaxell.data.scene import BoxAnnotation

    per_obj: dict[int, list] = {}
    for f in train:
        for o in f.objects:
            if o.bbox_visib is not None and (o.visib_fract or 0) > 0:
                per_obj.setdefault(o.gt_index, []).append((f, o))
    boxes, skipped = [], []
    for g in sorted(per_obj):
        views = _pick_views(per_obj[g], cams)
        if not views:
            skipped.append(g)
        for f, o in views:
            boxes.append(
                BoxAnnotation(f.image_path.name, g, o.obj_id, tuple(o.bbox_visib.tolist()))
            )
    return boxes, skipped


# ---------------------------------------------------------------------- reconstruction


def _repeat(q, n: int):
    """An unbatched `Ellipsoid` repeated ``n`` times (strict rank promotion: no broadcasting)."""
    from jaxell.geometry import Ellipsoid

    fields = (q.center, q.axes, q.rotation)
    return Ellipsoid(*(np.broadcast_to(np.asarray(x), (n, *np.shape(x))) for x in fields))


def _reconstruction_errors(q_sfm, q_truth, scene, test, names) -> dict:
    """Per object: centre distance (m), axis error (m, sorted semi-axes), and mean IoU of the
    projections into the test views (true cameras) against the truth-frame reconstruction."""
    from jaxell.geometry import ellipse_iou, project_ellipsoid

    out = {}
    P = np.stack([_truth_camera(f).P for f in test])
    for n, oid in enumerate(scene.object_ids):
        a = np.sort(np.asarray(q_sfm.axes[n]))
        b = np.sort(np.asarray(q_truth.axes[n]))
        e1, ok1 = project_ellipsoid(_repeat(q_sfm[n], len(P)), P)
        e2, ok2 = project_ellipsoid(_repeat(q_truth[n], len(P)), P)
        vis = np.array(
            [any(o.gt_index == oid and (o.visib_fract or 0) >= MIN_VISIB for o in f.objects)
             for f in test]
        )  # fmt: skip
        sel = np.asarray(ok1) & np.asarray(ok2) & vis
        iou = np.asarray(ellipse_iou(e1, e2))[sel]
        out[str(int(oid))] = {
            "name": names[int(scene.category_ids[n])],
            "centre_error_m": float(np.linalg.norm(q_sfm.center[n] - q_truth.center[n])),
            "axis_error_m": float(np.abs(a - b).max()),
            "axis_error_rel": float(np.abs(a / b - 1).max()),
            "axes_truth_m": b.tolist(),
            "projection_iou_mean": float(iou.mean()) if len(iou) else float("nan"),
            "test_views": int(sel.sum()),
        }
    return out


# ---------------------------------------------------------------------- training


def _object_data(train, cams, labels, oid: int):
    """Crops of one instance: frames where SfM registered it, it is visible and labelled."""
    from jaxell.data._files import read_image
    from jaxell.geometry import Ellipse
    from jaxell.nn.augment import EllipseData

    lab = {lb.image: lb.ellipse for lb in labels if lb.object_id == oid}
    ims, boxes, ells, masks = [], [], [], []
    for f in train:
        name = f.image_path.name
        o = next((o for o in f.objects if o.gt_index == oid), None)
        if name not in cams or name not in lab or o is None or o.bbox_visib is None:
            continue
        if (o.visib_fract or 0) < MIN_VISIB:
            continue
        ims.append(read_image(f.image_path)[..., :3])
        boxes.append(o.bbox_visib)
        ells.append(lab[name])
        masks.append(read_image(o.mask_visib_path) > 0)
    if not ims:
        return None
    e = Ellipse(*(np.stack([getattr(x, k) for x in ells]) for k in ("center", "axes", "angle")))
    return EllipseData(ims, np.stack(boxes), e, masks)


def _train_networks(train, cams, scene, labels, args, out: Path) -> dict:
    """One network per instance (``out/runs/obj_<id>``); returns ``{object_id: info}``."""
    from tqdm import tqdm

    from jaxell.nn.train import TRAIN_PRESETS
    from jaxell.nn.train import train as train_net

    cfg = dataclasses.replace(TRAIN_PRESETS[args.preset], seed=args.seed)
    epochs = args.epochs or (DEFAULT_EPOCHS if args.preset == "cpu" else cfg.epochs)
    cfg = dataclasses.replace(cfg, epochs=epochs, eval_every=min(cfg.eval_every, epochs))
    info = {}
    for oid in tqdm([int(o) for o in scene.object_ids], desc="networks", unit="net"):
        data = _object_data(train, cams, labels, oid)
        if data is None or len(data) < 4:
            info[oid] = {"trained": False, "frames": 0 if data is None else len(data)}
            continue
        rng = np.random.default_rng([args.seed, oid])
        n = len(data)
        val = np.arange(n)[:: max(2, n // max(2, n // 6))][: max(2, n // 6)]
        fit = np.setdiff1d(np.arange(n), val)
        # A fixed sample count: every network has the same steps per epoch, one compilation.
        fit = rng.choice(fit, args.samples, replace=len(fit) < args.samples)
        run = out / "runs" / f"obj_{oid}"
        res = train_net(data.subset(fit), data.subset(val), cfg, run, progress=False)
        info[oid] = {
            "trained": True,
            "frames": n,
            "val_frames": len(val),
            "best_val_iou": float(res.best_iou),
            "run": str(run),
        }
    return info


# ---------------------------------------------------------------------- localisation


def _detections(f, scene, nets=None, image=None):
    """The frame's visible boxes of the scene's categories (a detector's output), with the
    ellipses predicted by every candidate instance's network when ``nets`` is given."""
    from jaxell.detections import Detections
    from jaxell.geometry import Ellipse, ellipse_from_box
    from jaxell.nn.predict import predict_ellipses

    cats = set(int(c) for c in scene.category_ids)
    objs = [
        o
        for o in f.objects
        if o.obj_id in cats and o.bbox_visib is not None and (o.visib_fract or 0) >= MIN_VISIB
    ]
    if not objs:
        return Detections(np.zeros((0, 4)), np.zeros(0, int), np.zeros(0)), []
    boxes = np.stack([o.bbox_visib for o in objs])
    cat = np.array([o.obj_id for o in objs])
    ell = None
    if nets is not None:
        M = max(int((scene.category_ids == c).sum()) for c in cats)
        center = np.zeros((len(objs), M, 2))
        axes = np.ones((len(objs), M, 2))
        angle = np.zeros((len(objs), M))
        for c in np.unique(cat):
            rows = np.flatnonzero(cat == c)
            oids = scene.object_ids[scene.category_ids == c]
            cand = [nets.get(int(o)) for o in oids]
            have = [h for h, n in enumerate(cand) if n is not None]
            ins = ellipse_from_box(boxes[rows])
            for h in range(len(oids)):  # an instance without a network: its inscribed ellipse
                center[rows, h], axes[rows, h] = np.asarray(ins.center), np.asarray(ins.axes)
                angle[rows, h] = np.asarray(ins.angle)
            if have:
                p = predict_ellipses(image, boxes[rows], [cand[h] for h in have])
                for j, h in enumerate(have):
                    center[rows, h] = p.center[:, j]
                    axes[rows, h] = p.axes[:, j]
                    angle[rows, h] = p.angle[:, j]
        ell = Ellipse(center, axes, angle)
    return Detections(boxes, cat, np.ones(len(objs)), ell), objs


def _localise(test, scene, K, sim, nets) -> list[dict]:
    """Every test frame localised; poses moved to the truth frame and scored. Frames with ≥ 3
    usable detections go through one batched RANSAC (one compilation), the others alone."""
    from jaxell.data._files import read_image
    from jaxell.metrics import rotation_error_deg
    from jaxell.pose.ransac import LocalizeConfig, localize, localize_batch

    s, Ra, b = sim
    config = LocalizeConfig(seed=0)
    dets = []
    for f in test:
        image = read_image(f.image_path)[..., :3] if nets is not None else None
        dets.append(_detections(f, scene, nets, image)[0])
    batch = [i for i, d in enumerate(dets) if len(d) >= 3]
    locs = {}
    if batch:
        found = localize_batch([dets[i] for i in batch], scene, K, config=config)
        locs = dict(zip(batch, found, strict=True))
    for i, d in enumerate(dets):
        if i not in locs:
            locs[i] = localize(d, scene, K, config=config)
    rows = []
    for i, f in enumerate(test):
        loc = locs[i]
        row = {"image": f.image_path.name, "detections": len(dets[i]), "ok": bool(loc.ok)}
        if loc.ok:
            C = s * Ra @ (-loc.R.T @ loc.t) + b
            R = loc.R @ Ra.T
            C_true = -f.R_w2c.T @ f.t_w2c
            row["position_error_m"] = float(np.linalg.norm(C - C_true))
            row["orientation_error_deg"] = float(rotation_error_deg(R, f.R_w2c))
            row["R"], row["t"] = loc.R.tolist(), loc.t.tolist()
            row["inliers"] = int(np.sum(loc.inliers >= 0))
        rows.append(row)
    return rows


def _ellipse_ious(test, scene, q_t, nets) -> list[float]:
    """IoU of the ellipse each detection gets for its own instance (predicted by that
    instance's network, or inscribed in the box) with the projection of the instance's aligned
    ellipsoid ``q_t`` (truth frame) by the true camera: the quality of the regressor's input to
    the pose."""
    from jaxell.data._files import read_image
    from jaxell.geometry import Ellipse, ellipse_from_box, ellipse_iou, project_ellipsoid

    ious = []
    index = {int(o): n for n, o in enumerate(scene.object_ids)}
    for f in test:
        image = read_image(f.image_path)[..., :3] if nets is not None else None
        det, objs = _detections(f, scene, nets, image)
        P = _truth_camera(f).P
        for d, o in enumerate(objs):
            n = index.get(o.gt_index)
            if n is None:
                continue
            if det.ellipses is None:
                e = ellipse_from_box(det.boxes[d])
            else:
                same = scene.object_ids[scene.category_ids == scene.category_ids[n]]
                e = det.ellipses[d, int(np.flatnonzero(same == o.gt_index)[0])]
            lab, ok = project_ellipsoid(q_t[n], P)
            if bool(ok):
                e = Ellipse(*(np.asarray(x) for x in (e.center, e.axes, e.angle)))
                ious.append(float(ellipse_iou(e, lab)))
    return ious


def _summary(rows: list[dict]) -> dict:
    pe = np.array([r.get("position_error_m", np.inf) for r in rows])
    oe = np.array([r.get("orientation_error_deg", np.inf) for r in rows])
    return {
        "images": len(rows),
        "localised": int(sum(r["ok"] for r in rows)),
        "median_position_error_m": float(np.median(pe)),
        "median_orientation_error_deg": float(np.median(oe)),
        "within_20cm_20deg": float(np.mean((pe < 0.2) & (oe < 20))),
        "within_10cm_10deg": float(np.mean((pe < 0.1) & (oe < 10))),
    }


def _figure(f, scene, K, rows, nets, out: Path):
    """A test image: boxes' predicted (green) ellipses, scene ellipsoids at the estimated pose
    (red)."""
    from jaxell.data._files import read_image
    from jaxell.geometry import project_ellipsoid, projection_matrix
    from jaxell.viz import GREEN, RED, draw_ellipse, save_png

    image = read_image(f.image_path)[..., :3]
    det, objs = _detections(f, scene, nets, image if nets else None)
    canvas = image.copy()
    if det.ellipses is not None:
        for d, o in enumerate(objs):  # the ellipse of the box's own instance's network
            same = scene.object_ids[scene.category_ids == o.obj_id]
            h = int(np.flatnonzero(same == o.gt_index)[0]) if o.gt_index in same else 0
            canvas = draw_ellipse(canvas, det.ellipses[d, h], GREEN)
    row = next(r for r in rows if r["image"] == f.image_path.name)
    if row["ok"]:
        P = np.asarray(projection_matrix(K, np.array(row["R"]), np.array(row["t"])))
        n = len(scene)
        e, ok = project_ellipsoid(scene.ellipsoids, np.broadcast_to(P, (n, 3, 4)))
        for n in np.flatnonzero(np.asarray(ok)):
            canvas = draw_ellipse(canvas, e[n], RED)
    if canvas.shape[1] > 512:  # keep the figure small (a report's image, not a dataset's)
        import cv2

        f = 512 / canvas.shape[1]
        canvas = cv2.resize(canvas, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    save_png(out, canvas)


# ---------------------------------------------------------------------- main


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    _check(args)
    t0 = time.perf_counter()
    stages: dict[str, float] = {}

    def lap(name):  # wall time of each stage, for the report
        stages[name] = time.perf_counter() - t0 - sum(stages.values())

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    from jaxell.data import BopDataset
    from jaxell.data.scene import SceneModel, annotate, build_scene_model, estimate_up
    from jaxell.data.synth import generate
    from jaxell.data.synth.objects import by_id

    root = args.data or Path(f"data/synth_room_s{args.scale:g}_seed{args.seed}")
    generate("room", root, images=args.images, seed=args.seed, scale=args.scale)
    frames = sorted(BopDataset(root, "test"), key=lambda f: f.im_id)[: args.images]
    test = [f for f in frames if f.im_id % args.test_every == args.test_every - 1]
    train = [f for f in frames if f.im_id % args.test_every != args.test_every - 1]
    truth = {f.image_path.name: _truth_camera(f) for f in frames}
    lap("render")

    cams, sfm_info = _sfm_cameras(train, out, args.cameras)
    sim, align = _alignment(cams, truth)
    sfm = {
        **sfm_info,
        "train_images": len(train),
        "registered": len(cams),
        "registration_rate": len(cams) / len(train),
        **align,
    }
    lap("sfm")

    boxes, skipped = _annotate_boxes(train, cams)
    names = {int(b.category_id): by_id(int(b.category_id)) for b in boxes}
    scene_path = out / "scene_model.json"
    if scene_path.is_file():
        scene = SceneModel.load(scene_path)
    else:
        scene = build_scene_model(cams, boxes, names, up=estimate_up(cams.values()))
        scene.save(scene_path)
    truth_scene = build_scene_model(truth, boxes, names)
    q_sfm_t = _to_truth(scene.ellipsoids, sim)
    recon = _reconstruction_errors(q_sfm_t, truth_scene.ellipsoids, scene, test, names)

    labels = annotate(scene, cams.values())
    lap("scene model")
    K = np.mean([c.K for c in cams.values()], axis=0)
    methods = {}
    nets_info = {}
    loc_path = out / "localisation.json"
    cached = json.loads(loc_path.read_text()) if loc_path.is_file() else {}
    # Predicted poses depend on the networks: reuse them only for the same training settings.
    train_key = {"preset": args.preset, "epochs": args.epochs, "samples": args.samples}
    if cached.pop("training", None) != train_key:
        cached.pop("predicted", None)
    methods["inscribed"] = cached.get("inscribed") or _localise(test, scene, K, sim, None)
    lap("localise (inscribed)")
    nets = None
    if not args.no_train:
        from jaxell.nn.predict import load_network

        nets_info = _train_networks(train, cams, scene, labels, args, out)
        nets = {
            o: load_network(Path(i["run"]) / "best") for o, i in nets_info.items() if i["trained"]
        }
        lap("training")
        methods["predicted"] = cached.get("predicted") or _localise(test, scene, K, sim, nets)
        lap("localise (predicted)")
    write_json_atomic(loc_path, {**methods, "training": train_key})
    summary = {m: _summary(r) for m, r in methods.items()}
    for m in summary:
        iou = np.array(_ellipse_ious(test, scene, q_sfm_t, nets if m == "predicted" else None))
        summary[m]["ellipse_iou_mean"] = float(iou.mean()) if len(iou) else float("nan")
        summary[m]["ellipse_iou_gt_0.8"] = float(np.mean(iou > 0.8)) if len(iou) else float("nan")

    from jaxell.viz import cumulative_plot

    cumulative_plot(
        {f"{m} ellipses": 100 * np.array([r.get("position_error_m", np.inf) for r in rows])
         for m, rows in methods.items()},
        out / "position_error.png",
        "camera position error (cm)",
        xmax=100.0,
        title="test images of the new room (P3P-RANSAC, truth frame)",
    )  # fmt: skip
    best = "predicted" if "predicted" in methods else "inscribed"
    _figure(test[0], scene, K, methods[best], nets, out / "localisation.png")

    lap("figures")
    seconds = time.perf_counter() - t0
    results = {
        "data": str(root),
        "image_size": [frames[0].width, frames[0].height],
        "train_images": len(train),
        "test_images": len(test),
        "sfm": sfm,
        "annotations": [dataclasses.asdict(b) for b in boxes],
        "skipped_objects": skipped,
        "reconstruction": recon,
        "networks": {str(k): v for k, v in nets_info.items()},
        "localisation": summary,
        "preset": args.preset,
        "stages_s": stages,
        "seconds": seconds,
    }
    write_json_atomic(out / "results.json", results)
    report = _report(results, args)
    write_text_atomic(out / "report.md", report)
    print(report)
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


def _report(r: dict, args) -> str:
    s = r["sfm"]
    w, h = r["image_size"]
    lines = [
        "# A new scene end to end: SfM, 3 boxes per object, training, localisation",
        "",
        f"Synthetic room (jaxell.data.synth, seed {args.seed}), {w}×{h}; "
        f"{r['train_images']} training and {r['test_images']} test images; "
        f"cameras: {'pycolmap SfM' if s['mode'] == 'sfm' else 'the renderer (no SfM)'}; "
        f"preset `{r['preset']}`; {r['seconds'] / 60:.1f} min.",
        "",
        "## Structure from motion",
        "",
        "| registered | rate | scale (m per SfM unit) | scale error median / max "
        "| centre residual RMS / max (m) | rotation residual median (°) | max \\|ΔK\\| (px) |",
        "|---|---|---|---|---|---|---|",
        f"| {s['registered']}/{s['train_images']} | {s['registration_rate']:.2f} "
        f"| {s['scale_sfm_to_m']:.4f} | {s['scale_error_median']:.2e} / {s['scale_error_max']:.2e}"
        f" | {s['centre_residual_rms_m']:.4f} / {s['centre_residual_max_m']:.4f} "
        f"| {s['rotation_residual_median_deg']:.3f} | {s['intrinsics_error_max_px']:.2f} |",
        "",
        "## Scene model (SfM frame, aligned) vs the same boxes with the true cameras",
        "",
        "| object | name | centre error (m) | axis error (m) | axis error (rel.) "
        "| projection IoU (test views) | views |",
        "|---|---|---|---|---|---|---|",
    ]
    for oid, e in r["reconstruction"].items():
        lines.append(
            f"| {oid} | {e['name']} | {e['centre_error_m']:.4f} | {e['axis_error_m']:.4f} "
            f"| {e['axis_error_rel']:.4f} | {e['projection_iou_mean']:.4f} | {e['test_views']} |"
        )
    if r["skipped_objects"]:
        lines += ["", f"Left out (fewer than 3 usable views): {r['skipped_objects']}."]
    if r["networks"]:
        lines += ["", "## Networks (best validation mean IoU)", "",
                  "| object | frames | val IoU |", "|---|---|---|"]  # fmt: skip
        for oid, n in r["networks"].items():
            iou = f"{n['best_val_iou']:.3f}" if n["trained"] else "not trained"
            lines.append(f"| {oid} | {n['frames']} | {iou} |")
    lines += [
        "",
        "## Test poses (truth frame)",
        "",
        "| ellipses | localised | median position (m) | median orientation (°) "
        "| < 20 cm & 20° | < 10 cm & 10° | ellipse IoU mean | IoU > 0.8 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, v in r["localisation"].items():
        lines.append(
            f"| {m} | {v['localised']}/{v['images']} | {v['median_position_error_m']:.3f} "
            f"| {v['median_orientation_error_deg']:.2f} | {v['within_20cm_20deg']:.2f} "
            f"| {v['within_10cm_10deg']:.2f} | {v['ellipse_iou_mean']:.3f} "
            f"| {v['ellipse_iou_gt_0.8']:.2f} |"
        )
    lines += ["", "Wall time per stage (s): " + ", ".join(
        f"{k} {v:.0f}" for k, v in r["stages_s"].items()) + "."]  # fmt: skip
    lines += ["", "![position error](position_error.png)", "", "![a test image](localisation.png)",
              ""]  # fmt: skip
    return "\n".join(lines)


if __name__ == "__main__":
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache()  # compiled programs reused by the next run (jaxell.cache)
    main()
