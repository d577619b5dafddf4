"""The paper's deployment procedure in a new environment, end to end, on a synthetic room.

    python -m experiments.new_scene                       # 1024×768 room, SfM, training
    python -m experiments.new_scene --no-train            # inscribed ellipses only
    python -m experiments.new_scene --cameras truth       # skip SfM (renderer's cameras)

What a user does (the paper's Sec. 4.1 and 5.4), as the steps of ``python -m jaxell`` (README,
"Your own scene"), each the library function that command calls:

1. ``jaxell sfm``: calibrate the *training* images by structure from motion (pycolmap,
   ``jaxell.data.colmap.run_sfm``);
2. ``jaxell scene``: draw a box around every object in 3 images (here the renderer's visible
   boxes of 3 well-spread training views, ``jaxell.pipeline.annotation_views``, stand in for a
   person's clicks) and reconstruct one ellipsoid per object in the SfM frame
   (``build_scene_model``);
3. ``jaxell label``: label every training image by projecting the ellipsoids (``annotate``);
4. ``jaxell train``: train one ellipse regressor per object instance on its labelled crops
   (``jaxell.pipeline.train_scene``);
5. ``jaxell localize``: localise new (test) images from their detections (the renderer's
   visible boxes stand in for a detector) with the predicted ellipses
   (``jaxell.pipeline.localize_images``: P3P in RANSAC over ellipse–ellipsoid associations).

Evaluation, in the renderer's (metric) frame: the SfM frame is aligned to it by the
least-squares similarity of the registered training cameras' centres
(``jaxell.geometry.umeyama``). Reported: the SfM registration rate, the alignment residual and
the scale error; per object the distance of the ellipsoid's centre, its axis error and the IoU
of its projections into the test views against the same boxes reconstructed with the true
cameras; and the test poses (median position and orientation error, fraction within 20 cm and
20°), with the predicted ellipses and with the ellipses inscribed in the boxes (no training
needed), and the IoU of each detection's ellipse with its instance's projected ellipsoid.
Every headline is ``{"mean", "lo", "hi"}``: the value and its 95 % bootstrap interval over the
test frames (the IoUs: over the detections) of one training seed (``jaxell.metrics``; None
where a median is infinite): a scene's networks take most of the run's time, so there is no
``--seeds`` here. ``difference`` is the paired predicted − inscribed on the same frames (and
detections), which the report puts in words (a tie when its interval holds 0).

Images: ``--images`` views of the room's camera loop (default 60: half of the loop, 2–6 m
from the objects); every 4th is a test image, the others train. Training: the ``cpu``
preset's model, ``--epochs 100`` (learning-rate halvings moved in proportion) on ``--samples
64`` crops per network, resampled so that every network shares one compilation; a network's
crop box is its label's box (the reference's choice) and a sixth of its views validates.
Writes ``results.json``, ``report.md``, ``position_error.png`` and ``localisation.png`` into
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


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.new_scene", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, help="where the synthetic room is rendered")
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="views of the room")
    p.add_argument(
        "--min-spread", type=float, default=None,
        help="scene step: refuse an ellipsoid whose 3 views are less spread (degrees; default "
        "jaxell.data.scene.DEFAULT_MIN_SPREAD_DEG)",
    )  # fmt: skip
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
    from jaxell.geometry import umeyama
    from jaxell.metrics import rotation_error_deg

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


# ---------------------------------------------------------------------- localisation


def _test_detections(test, scene):
    """The test frames' visible boxes of the scene's categories (a detector's output), keyed
    by file name, and the views they come from (for the instance of each detection)."""
    from jaxell.data import frame_views
    from jaxell.pipeline import true_detections

    cats = {int(c) for c in scene.category_ids}
    views = {f.image_path.name: [v for v in frame_views(f, MIN_VISIB) if v.category_id in cats]
             for f in test}  # fmt: skip
    return {n: true_detections(vs) for n, vs in views.items()}, views


def _localise(test, scene, K, sim, nets, cached: dict):
    """Step 5 on the test frames (``localize_images``), the poses moved to the truth frame and
    scored (``cached[method]``'s rows when there); also the detections with their ellipses."""
    from jaxell.data import read_rgb
    from jaxell.geometry import similarity_camera
    from jaxell.metrics import rotation_error_deg
    from jaxell.pipeline import QueryImage, localize_images, with_predicted_ellipses
    from jaxell.pose import LocalizeConfig

    dets, _ = _test_detections(test, scene)
    rows = cached.get("inscribed" if nets is None else "predicted")
    if rows:
        if nets is None:
            return rows, [dets[f.image_path.name] for f in test]
        return rows, [with_predicted_ellipses(read_rgb(f.image_path), dets[f.image_path.name],
                                              scene, nets) for f in test]  # fmt: skip
    images = [QueryImage(f.image_path.name, f.image_path, K) for f in test]
    locs, used, _ = localize_images(images, dets, scene, nets, LocalizeConfig(seed=0))
    rows = []
    for f, d, loc in zip(test, used, locs, strict=True):
        row = {"image": f.image_path.name, "detections": len(d), "ok": bool(loc.ok)}
        if loc.ok:
            R, C = similarity_camera(loc.R, loc.t, *sim)
            C_true = -f.R_w2c.T @ f.t_w2c
            row["position_error_m"] = float(np.linalg.norm(C - C_true))
            row["orientation_error_deg"] = float(rotation_error_deg(R, f.R_w2c))
            row["R"], row["t"] = loc.R.tolist(), loc.t.tolist()
            row["inliers"] = int(np.sum(loc.inliers >= 0))
        rows.append(row)
    return rows, used


def _ellipse_ious(test, scene, q_t, used, views) -> list[float]:
    """IoU of the ellipse each detection gets for its own instance (predicted by that
    instance's network, or inscribed in the box) with the projection of the instance's aligned
    ellipsoid ``q_t`` (truth frame) by the true camera: the quality of the regressor's input to
    the pose."""
    from jaxell.geometry import Ellipse, ellipse_from_box, ellipse_iou, project_ellipsoid
    from jaxell.pipeline import candidate_column

    ious = []
    index = {int(o): n for n, o in enumerate(scene.object_ids)}
    for f, det in zip(test, used, strict=True):
        P = _truth_camera(f).P
        for d, v in enumerate(views[f.image_path.name]):
            n = index.get(v.object_id)
            if n is None:
                continue
            if det.ellipses is None:
                e = ellipse_from_box(det.boxes[d])
            else:
                e = det.ellipses[d, candidate_column(scene, v.category_id, v.object_id)]
            lab, ok = project_ellipsoid(q_t[n], P)
            if bool(ok):
                e = Ellipse(*(np.asarray(x) for x in (e.center, e.axes, e.angle)))
                ious.append(float(ellipse_iou(e, lab)))
    return ious


#: The headline of the test poses (metric, name in words, higher is better).
_HEADLINE = (
    ("median_position_error_m", "median position error", False),
    ("median_orientation_error_deg", "median orientation error", False),
    ("within_20cm_20deg", "< 20 cm & 20°", True),
    ("within_10cm_10deg", "< 10 cm & 10°", True),
    ("ellipse_iou_mean", "ellipse IoU", True),
    ("ellipse_iou_gt_0.8", "IoU > 0.8", True),
)


def _intervals(rows: list[dict], ious: list[float]) -> dict:
    """``with_interval`` of each ``_HEADLINE`` metric: over the test frames ``rows`` (a frame
    without a pose: infinite errors) and over the detections' ellipse ``ious``."""
    from jaxell.metrics import with_interval

    pe = np.array([r.get("position_error_m", np.inf) for r in rows])
    oe = np.array([r.get("orientation_error_deg", np.inf) for r in rows])
    iou = np.asarray(ious, np.float64)
    per = {
        "median_position_error_m": (pe, "median", 0),
        "median_orientation_error_deg": (oe, "median", 0),
        "within_20cm_20deg": (((pe < 0.2) & (oe < 20.0)).astype(np.float64), "mean", 0),
        "within_10cm_10deg": (((pe < 0.1) & (oe < 10.0)).astype(np.float64), "mean", 0),
        # Bootstrap seed 1 over the detections, 0 over the frames: methods are paired.
        "ellipse_iou_mean": (iou, "mean", 1),
        "ellipse_iou_gt_0.8": ((iou > 0.8).astype(np.float64), "mean", 1),
    }
    return {k: with_interval(v, stat, seed=b) for k, (v, stat, b) in per.items() if len(v)}


def _summary(rows: list[dict], got: dict) -> dict:
    from jaxell.metrics import strict

    return {
        "images": len(rows),
        "localised": int(sum(r["ok"] for r in rows)),
        **{k: strict(got[k][0]) if k in got else None for k, _, _ in _HEADLINE},
    }


def _figure(f, scene, K, rows, used, views, path: Path):
    """A test image: each detection's ellipse from its own instance's network (green) and the
    scene's ellipsoids at the estimated pose (red)."""
    from jaxell.data import read_rgb
    from jaxell.pipeline import candidate_column
    from jaxell.viz import localization_overlay, save_png

    det = used[0]
    own = None
    if det.ellipses is not None:
        cols = []
        for v in views[f.image_path.name]:
            try:
                cols.append(candidate_column(scene, v.category_id, v.object_id))
            except KeyError:  # an instance left out of the scene model
                cols.append(0)
        own = det.ellipses[np.arange(len(det)), np.asarray(cols, int)]
    row = next(r for r in rows if r["image"] == f.image_path.name)
    R, t = (np.array(row["R"]), np.array(row["t"])) if row["ok"] else (None, None)
    save_png(path, localization_overlay(read_rgb(f.image_path), scene, K, R, t, own))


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
    from jaxell.data import BopDataset, frame_views
    from jaxell.data.scene import SceneModel, annotate, build_scene_model, estimate_up
    from jaxell.data.synth import generate
    from jaxell.data.synth.objects import by_id
    from jaxell.geometry import similarity_ellipsoid
    from jaxell.pipeline import scene_from_views

    root = args.data or Path(f"data/synth_room_s{args.scale:g}_seed{args.seed}")
    generate("room", root, images=args.images, seed=args.seed, scale=args.scale)
    frames = sorted(BopDataset(root, "test"), key=lambda f: f.im_id)[: args.images]
    test = [f for f in frames if f.im_id % args.test_every == args.test_every - 1]
    train = [f for f in frames if f.im_id % args.test_every != args.test_every - 1]
    truth = {f.image_path.name: _truth_camera(f) for f in frames}
    lap("render")

    # 1. sfm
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

    # 2. scene: 3 boxes per object (the renderer's, in well-spread registered views).
    views: dict[int, list] = {}
    for f in train:
        if f.image_path.name in cams:
            for v in frame_views(f, camera=cams[f.image_path.name]):
                if v.visib_fract > 0:
                    views.setdefault(v.object_id, []).append(v)
    up = estimate_up(cams.values())
    scene, boxes, skipped = scene_from_views(views, 3, None, up, args.min_spread)
    names = {int(b.category_id): by_id(int(b.category_id)) for b in boxes}
    scene_path = out / "scene_model.json"
    if scene_path.is_file():
        scene = SceneModel.load(scene_path)
    else:
        scene.category_id_to_label = names
        scene.save(scene_path)
    truth_scene = build_scene_model(truth, boxes, names, None, None, None)  # the truth: no checks
    q_sfm_t = similarity_ellipsoid(scene.ellipsoids, *sim)
    recon = _reconstruction_errors(q_sfm_t, truth_scene.ellipsoids, scene, test, names)

    # 3. label
    labels = annotate(scene, cams.values())
    lap("scene model")
    K = np.mean([c.K for c in cams.values()], axis=0)
    methods, used, records = {}, {}, {}
    loc_path = out / "localisation.json"
    cached = json.loads(loc_path.read_text()) if loc_path.is_file() else {}
    # Predicted poses depend on the networks: reuse them only for the same training settings.
    train_key = {"preset": args.preset, "epochs": args.epochs, "samples": args.samples}
    if cached.pop("training", None) != train_key:
        cached.pop("predicted", None)
    # 5. localize, with the inscribed ellipses
    methods["inscribed"], used["inscribed"] = _localise(test, scene, K, sim, None, cached)
    lap("localise (inscribed)")
    if not args.no_train:
        from jaxell.nn.train import TRAIN_PRESETS, training_config
        from jaxell.pipeline import train_scene

        # 4. train
        epochs = args.epochs or (DEFAULT_EPOCHS if args.preset == "cpu" else None)
        cfg = training_config(args.preset, epochs=epochs or TRAIN_PRESETS[args.preset].epochs,
                              seed=args.seed)  # fmt: skip
        nets, records = train_scene(
            scene, labels, cams.values(), cfg, out / "runs", seed=args.seed, samples=args.samples
        )
        lap("training")
        # 5. localize, with the predicted ellipses
        methods["predicted"], used["predicted"] = _localise(test, scene, K, sim, nets, cached)
        lap("localise (predicted)")
    write_json_atomic(loc_path, {**methods, "training": train_key})
    _, test_views = _test_detections(test, scene)
    from jaxell.metrics import paired_difference, strict

    got = {m: _intervals(rows, _ellipse_ious(test, scene, q_sfm_t, used[m], test_views))
           for m, rows in methods.items()}  # fmt: skip
    summary = {m: _summary(rows, got[m]) for m, rows in methods.items()}
    difference = None
    if "predicted" in got:
        a, b = got["predicted"], got["inscribed"]
        difference = {k: strict(paired_difference(a[k], b[k])) if k in a and k in b else None
                      for k, _, _ in _HEADLINE}  # fmt: skip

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
    _figure(test[0], scene, K, methods[best], used[best], test_views, out / "localisation.png")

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
        "networks": {str(k): v for k, v in records.items()},
        "localisation": summary,
        "difference": difference,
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
    from jaxell.metrics import verdict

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
                  "| object | crops (fit + validation) | val IoU |", "|---|---|---|"]  # fmt: skip
        for oid, n in r["networks"].items():
            iou = f"{n['best_val_iou']:.3f}" if n["trained"] else "not trained"
            crops = f"{n['train_crops']} + {n['val_crops']}" if n["trained"] else n["views"]
            lines.append(f"| {oid} | {crops} | {iou} |")
    lines += [
        "",
        "## Test poses (truth frame)",
        "",
        "| ellipses | localised | median position (m) | median orientation (°) "
        "| < 20 cm & 20° | < 10 cm & 10° | ellipse IoU mean | IoU > 0.8 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    num = lambda x: "∞" if x is None else f"{x:.3f}"
    cell = lambda d: "–" if d is None else f"{num(d['mean'])} [{num(d['lo'])}, {num(d['hi'])}]"
    for m, v in r["localisation"].items():
        cells = " | ".join(cell(v[k]) for k, _, _ in _HEADLINE)
        lines.append(f"| {m} | {v['localised']}/{v['images']} | {cells} |")
    lines += ["", "Every cell: value [95 % bootstrap interval over the test frames (the IoUs: "
              "over the detections), one training seed]."]  # fmt: skip
    if r["difference"] is not None:
        lines += ["", "Predicted − inscribed (paired; a tie when the interval holds 0): "
                  + "; ".join(verdict(label, r["difference"][k], "predicted", "inscribed", hi)
                              for k, label, hi in _HEADLINE) + "."]  # fmt: skip
    lines += ["", "Wall time per stage (s): " + ", ".join(
        f"{k} {v:.0f}" for k, v in r["stages_s"].items()) + "."]  # fmt: skip
    lines += ["", "![position error](position_error.png)", "", "![a test image](localisation.png)",
              ""]  # fmt: skip
    return "\n".join(lines)


if __name__ == "__main__":
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache()  # compiled programs reused by the next run (jaxell.cache)
    main()
