"""The paper's deployment procedure in a new environment, end to end, on a synthetic room.

    python -m experiments.new_scene                       # 1024×768 room, SfM, training
    python -m experiments.new_scene --no-train            # inscribed ellipses only
    python -m experiments.new_scene --cameras truth       # skip SfM (renderer's cameras)

What a user does (the paper's Sec. 4.1 and 5.4), as the steps of ``python -m jaxell`` (README,
"Your own scene"), each the library function that command calls:

1. ``jaxell sfm``: calibrate the *training* images by structure from motion (pycolmap,
   ``jaxell.data.colmap.run_sfm``; cached: ``jaxell.pipeline.sfm_cameras``);
2. ``jaxell scene``: a box around every object in 3 images (the renderer's visible boxes of 3
   well-spread training views, ``jaxell.pipeline.annotation_views``, stand in for a person's
   clicks) → one ellipsoid per object in the SfM frame (``build_scene_model``);
3. ``jaxell label``: label every training image by projecting the ellipsoids (``annotate``);
4. ``jaxell train``: one ellipse regressor per object instance (``jaxell.pipeline.train_scene``);
5. ``jaxell localize``: localise the test images from their detections (the renderer's visible
   boxes stand in for a detector) with the predicted ellipses (``localize_images``).

Evaluation, in the renderer's (metric) frame, to which the SfM frame is aligned by its cameras'
centres (``jaxell.pipeline.align_cameras``): per object, the ellipsoid against the same boxes
with the true cameras (``reconstruction_errors``); the test poses with the predicted and with
the inscribed ellipses (no training needed; ``localize_in_truth``) and the IoU of each
detection's ellipse with its instance's projected ellipsoid (``ellipse_ious``). Every headline
is ``{"mean", "lo", "hi"}``: the value and its 95 % bootstrap interval over the test frames (the
IoUs: over the detections) of one training seed (``truth_pose_intervals``; None where a median is
infinite): a scene's networks take most of the run's time, so there is no ``--seeds`` here.
``difference``: the paired predicted − inscribed, in words in the report (a tie when its
interval holds 0).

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
    p.add_argument("--min-spread", type=float, default=None, help="scene step: refuse an "
                   "ellipsoid whose 3 views are less spread (degrees; default "
                   "jaxell.data.scene.DEFAULT_MIN_SPREAD_DEG)")  # fmt: skip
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
    from jaxell.geometry import similarity_ellipsoid
    from jaxell.metrics import difference_table
    from jaxell.pipeline import (
        TRUTH_POSE_HEADLINE,
        align_cameras,
        ellipse_ious,
        frame_detections,
        localization_figure,
        localize_in_truth,
        reconstruction_errors,
        registered_views,
        scene_from_views,
        sfm_cameras,
        truth_cameras,
        truth_pose_intervals,
        truth_pose_summary,
    )  # fmt: skip
    from jaxell.viz import cumulative_plot

    root = args.data or Path(f"data/synth_room_s{args.scale:g}_seed{args.seed}")
    generate("room", root, images=args.images, seed=args.seed, scale=args.scale)
    frames = sorted(BopDataset(root, "test"), key=lambda f: f.im_id)[: args.images]
    test = [f for f in frames if f.im_id % args.test_every == args.test_every - 1]
    train = [f for f in frames if f.im_id % args.test_every != args.test_every - 1]
    truth = truth_cameras(frames)
    lap("render")

    # 1. sfm (cached in out/sfm), aligned to the truth by the camera centres
    if args.cameras == "truth":
        cams, sfm = truth_cameras(train), {"mode": "truth"}
    else:
        cams, info = sfm_cameras([f.image_path for f in train], out / "sfm")
        sfm = {"mode": "sfm", **info}
    sim, align = align_cameras(cams, truth)
    sfm.update(train_images=len(train), registered=len(cams),
               registration_rate=len(cams) / len(train), **align)  # fmt: skip
    lap("sfm")

    # 2. scene: 3 boxes per object (the renderer's, in well-spread registered views).
    up = estimate_up(cams.values())
    scene, boxes, skipped = scene_from_views(registered_views(train, cams), 3, None, up,
                                             args.min_spread)  # fmt: skip
    names = {int(b.category_id): by_id(int(b.category_id)) for b in boxes}
    scene_path = out / "scene_model.json"
    if scene_path.is_file():
        scene = SceneModel.load(scene_path)
    else:
        scene.category_id_to_label = names
        scene.save(scene_path)
    truth_scene = build_scene_model(truth, boxes, names, None, None, None)  # the truth: no checks
    q_sfm_t = similarity_ellipsoid(scene.ellipsoids, *sim)
    recon = reconstruction_errors(q_sfm_t, truth_scene.ellipsoids, scene, test, names, MIN_VISIB)

    # 3. label
    labels = annotate(scene, cams.values())
    lap("scene model")
    K = np.mean([c.K for c in cams.values()], axis=0)
    loc_path = out / "localisation.json"
    cached = json.loads(loc_path.read_text()) if loc_path.is_file() else {}
    # Predicted poses depend on the networks: reuse them only for the same training settings.
    train_key = {"preset": args.preset, "epochs": args.epochs, "samples": args.samples}
    if cached.pop("training", None) != train_key:
        cached.pop("predicted", None)
    dets, test_views = frame_detections(test, scene, MIN_VISIB)  # the renderer's boxes
    methods, used, records = {}, {}, {}

    def localise(m, nets):  # 5. localize, with the inscribed (nets None) or predicted ellipses
        methods[m], used[m] = localize_in_truth(test, dets, scene, K, sim, nets, cached.get(m))
        lap(f"localise ({m})")

    localise("inscribed", None)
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
        localise("predicted", nets)
    write_json_atomic(loc_path, {**methods, "training": train_key})
    got = {m: truth_pose_intervals(rows, ellipse_ious(test, scene, q_sfm_t, used[m], test_views))
           for m, rows in methods.items()}  # fmt: skip
    summary = {m: truth_pose_summary(rows, got[m]) for m, rows in methods.items()}
    difference = None
    if "predicted" in got:
        metrics = [k for k, _, _ in TRUTH_POSE_HEADLINE]
        difference = difference_table(got["predicted"], got["inscribed"], metrics)

    errors_cm = {f"{m} ellipses": 100 * np.array([r.get("position_error_m", np.inf) for r in rows])
                 for m, rows in methods.items()}  # fmt: skip
    cumulative_plot(errors_cm, out / "position_error.png", "camera position error (cm)", xmax=100.0,
                    title="test images of the new room (P3P-RANSAC, truth frame)")  # fmt: skip
    best = "predicted" if "predicted" in methods else "inscribed"
    localization_figure(test[0], scene, K, methods[best], used[best][0],
                        test_views[test[0].image_path.name], out / "localisation.png")  # fmt: skip
    lap("figures")
    seconds = time.perf_counter() - t0
    results = {
        "data": str(root), "image_size": [frames[0].width, frames[0].height],
        "train_images": len(train), "test_images": len(test), "sfm": sfm,
        "annotations": [dataclasses.asdict(b) for b in boxes], "skipped_objects": skipped,
        "reconstruction": recon, "networks": {str(k): v for k, v in records.items()},
        "localisation": summary, "difference": difference, "preset": args.preset,
        "stages_s": stages, "seconds": seconds,
    }  # fmt: skip
    write_json_atomic(out / "results.json", results)
    report = _report(results, args)
    write_text_atomic(out / "report.md", report)
    print(report)
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


def _report(r: dict, args) -> str:
    from jaxell.metrics import verdicts
    from jaxell.pipeline import (
        TRUTH_POSE_HEADLINE,
        alignment_table,
        reconstruction_table,
        training_table,
        truth_pose_table,
    )

    (w, h), mode = r["image_size"], r["sfm"]["mode"]
    lines = [
        "# A new scene end to end: SfM, 3 boxes per object, training, localisation", "",
        f"Synthetic room (jaxell.data.synth, seed {args.seed}), {w}×{h}; {r['train_images']} "
        f"training and {r['test_images']} test images; cameras: "
        f"{'pycolmap SfM' if mode == 'sfm' else 'the renderer (no SfM)'}; preset "
        f"`{r['preset']}`; {r['seconds'] / 60:.1f} min.", "",
        "## Structure from motion", "", *alignment_table(r["sfm"]), "",
        "## Scene model (SfM frame, aligned) vs the same boxes with the true cameras", "",
        *reconstruction_table(r["reconstruction"]),
    ]  # fmt: skip
    if r["skipped_objects"]:
        lines += ["", f"Left out (fewer than 3 usable views): {r['skipped_objects']}."]
    if r["networks"]:
        lines += ["", "## Networks (best validation mean IoU)", "", *training_table(r["networks"])]
    lines += ["", "## Test poses (truth frame)", "", *truth_pose_table(r["localisation"]), "",
              "Every cell: value [95 % bootstrap interval over the test frames (the IoUs: "
              "over the detections), one training seed]."]  # fmt: skip
    if r["difference"] is not None:
        words = verdicts(r["difference"], TRUTH_POSE_HEADLINE, "predicted", "inscribed")
        lines += ["", f"Predicted − inscribed (paired; a tie when the interval holds 0): {words}."]
    stages = ", ".join(f"{k} {v:.0f}" for k, v in r["stages_s"].items())
    figures = ["![position error](position_error.png)", "", "![a test image](localisation.png)"]
    lines += ["", f"Wall time per stage (s): {stages}.", "", *figures, ""]
    return "\n".join(lines)


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
