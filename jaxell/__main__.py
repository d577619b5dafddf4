"""``python -m jaxell`` (or ``jaxell``): camera poses from objects in one's own images.

The paper's deployment procedure (its Sec. 4.1), one command per step:

    jaxell sfm IMAGES --out sfm/                                # 1. calibrate the images
    jaxell scene --cameras sfm/sparse/0 --boxes boxes.json --out scene.json
                                                                # 2. ≥ 3 boxes per object
    jaxell label --scene scene.json --cameras sfm/sparse/0 --out labels.json
                                                                # 3. project the ellipsoids
    jaxell train --scene scene.json --labels labels.json --cameras sfm/sparse/0 \\
        --images IMAGES --out networks/                         # 4. one network per object
    jaxell localize --scene scene.json --networks networks/ --detections dets.json \\
        --images QUERIES --cameras sfm/sparse/0 --out poses/    # 5. poses of new images

``--cameras`` takes a COLMAP model folder or a BOP scene folder. Each command has ``--help``;
a bad input stops it with a message naming the argument and the value or file.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import sys
from pathlib import Path

_STACK = ("jax", "flax", "optax", "optimistix", "numpy", "opencv-python-headless", "pycolmap")


def _versions() -> None:
    import jax

    import jaxell

    print(f"jaxell {jaxell.__version__}")
    for dist in _STACK:
        try:
            print(f"  {dist} {importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:
            print(f"  {dist} (not installed)")
    print(f"  devices: {', '.join(str(d) for d in jax.devices())}")


def _parser() -> argparse.ArgumentParser:
    from jaxell.pipeline.distributed import add_arguments

    p = argparse.ArgumentParser(
        prog="jaxell",
        description=__doc__.split("\n\n")[0].split(": ", 1)[1],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="store_true", help="print versions and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("sfm", help="1. calibrate images by structure from motion (pycolmap)")
    s.add_argument("images", type=Path, help="folder of images")
    s.add_argument("--out", type=Path, required=True, help="SfM folder (database, sparse/)")
    s.add_argument("--camera-model", choices=("PINHOLE", "SIMPLE_PINHOLE"), default="PINHOLE")
    s.add_argument("--threads", type=int, default=2, help="CPU threads of pycolmap")

    s = sub.add_parser("scene", help="2. one ellipsoid per object from its boxes in >= 3 images")
    s.add_argument("--cameras", type=Path, required=True, help="COLMAP model or BOP scene folder")
    s.add_argument("--boxes", type=Path, required=True, help="box annotations JSON")
    s.add_argument("--out", type=Path, required=True, help="scene model JSON to write")
    s.add_argument(
        "--up", default="auto", help="world up: 'auto' (from the cameras), 'none', x,y,z"
    )
    s.add_argument("--world-obj", type=int, help="BOP: the obj_id whose frame is the world")
    s.add_argument("--min-iou", type=float, default=None,
                   help="refuse an ellipsoid whose projections overlap its boxes less (mean IoU; "
                        "default jaxell.data.scene.DEFAULT_MIN_FIT_IOU)")  # fmt: skip
    s.add_argument("--min-spread", type=float, default=None,
                   help="refuse an ellipsoid whose views are less spread (degrees; default "
                        "jaxell.data.scene.DEFAULT_MIN_SPREAD_DEG)")  # fmt: skip

    s = sub.add_parser("label", help="3. project the scene model into every calibrated image")
    s.add_argument("--scene", type=Path, required=True, help="scene model JSON")
    s.add_argument("--cameras", type=Path, required=True, help="COLMAP model or BOP scene folder")
    s.add_argument("--out", type=Path, required=True, help="labels JSON to write")
    s.add_argument("--min-inside", type=float, default=0.5, help="ellipse area inside the image")
    s.add_argument("--world-obj", type=int, help="BOP: the obj_id whose frame is the world")

    s = sub.add_parser("train", help="4. train one ellipse regressor per object instance")
    s.add_argument("--scene", type=Path, required=True, help="scene model JSON")
    s.add_argument("--labels", type=Path, required=True, help="labels JSON (jaxell label)")
    s.add_argument("--cameras", type=Path, required=True, help="COLMAP model or BOP scene folder")
    s.add_argument("--images", type=Path, help="the COLMAP model's image folder")
    s.add_argument("--out", type=Path, required=True, help="networks folder (obj_<id>/ runs)")
    s.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    s.add_argument("--epochs", type=int, help="override the preset's (lr halvings scaled)")
    s.add_argument("--batch-size", type=int, help="override the preset's batch size")
    s.add_argument("--samples", type=int, help="resample each object's crops to this many")
    s.add_argument("--objects", type=int, nargs="+", help="object ids to train (default all)")
    s.add_argument("--world-obj", type=int, help="BOP: the obj_id whose frame is the world")
    s.add_argument("--seed", type=int, default=0)
    add_arguments(s)

    s = sub.add_parser("localize", help="5. camera poses of new images from their detections")
    s.add_argument("--scene", type=Path, required=True, help="scene model JSON")
    s.add_argument("--detections", type=Path, required=True, help="detections JSON")
    s.add_argument("--bbox-format", choices=("xywh", "xyxy"), default="xywh")
    s.add_argument("--images", type=Path, required=True, help="folder of the detections' images")
    s.add_argument("--networks", type=Path, help="networks folder (default: inscribed ellipses)")
    k = s.add_mutually_exclusive_group(required=True)
    k.add_argument("--cameras", type=Path, help="intrinsics from a COLMAP model or BOP scene")
    k.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   help="pixels, origin at the centre of the top-left pixel")  # fmt: skip
    s.add_argument("--out", type=Path, required=True, help="folder for poses.json and overlays/")
    s.add_argument("--budget", type=int, default=1024, help="RANSAC minimal sets per image")
    s.add_argument("--refine", action="store_true", help="refine the best pose on its inliers")
    s.add_argument("--no-overlays", action="store_true", help="write poses.json only")
    s.add_argument("--seed", type=int, default=0)
    add_arguments(s)
    return p


def _positive(name: str, value) -> None:
    if value is not None and not value >= 1:
        raise ValueError(f"--{name} must be >= 1, got {value}")


def _sfm(args) -> None:
    import threading
    import time

    from tqdm import tqdm

    from jaxell.data.colmap import load_cameras, run_sfm

    _positive("threads", args.threads)
    result: dict = {}

    def work():
        try:
            result["model"] = run_sfm(
                args.images, args.out, args.camera_model, num_threads=args.threads
            )
        except BaseException as e:  # handed to the main thread
            result["error"] = e

    # pycolmap reports no progress: an elapsed-time bar while it works.
    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    with tqdm(desc="sfm (features, matching, mapping)", bar_format="{desc}: {elapsed}") as bar:
        while thread.is_alive():
            thread.join(0.5)
            bar.refresh()
            time.sleep(0)
    if "error" in result:
        raise result["error"]
    model = result["model"]
    n = len(load_cameras(model))
    print(f"wrote {model}: {n} registered images (use it as --cameras)")


def _scene(args) -> None:
    from jaxell.data.scene import (
        DEFAULT_MIN_FIT_IOU,
        DEFAULT_MIN_SPREAD_DEG,
        build_scene_model,
        load_box_annotations,
        load_calibrated_images,
        parse_up,
    )

    images = load_calibrated_images(args.cameras, args.world_obj)
    boxes, labels = load_box_annotations(args.boxes)
    iou = DEFAULT_MIN_FIT_IOU if args.min_iou is None else args.min_iou
    spread = DEFAULT_MIN_SPREAD_DEG if args.min_spread is None else args.min_spread
    model = build_scene_model(images, boxes, labels, parse_up(args.up, images), iou, spread)
    model.save(args.out)
    print(f"wrote {args.out}: {len(model)} objects from {len(boxes)} boxes")


def _label(args) -> None:
    from jaxell.data.scene import SceneModel, annotate, load_calibrated_images, save_labels

    if not 0 <= args.min_inside <= 1:
        raise ValueError(f"--min-inside must be in [0, 1], got {args.min_inside}")
    model = SceneModel.load(args.scene)
    images = load_calibrated_images(args.cameras, args.world_obj)
    labels = annotate(model, images, args.min_inside)
    save_labels(args.out, labels, args.min_inside)
    print(f"wrote {args.out}: {len(labels)} labels in {len(images)} images")


def _train(args) -> None:
    from jaxell.data.scene import SceneModel, load_calibrated_images, load_labels
    from jaxell.nn.train import training_config
    from jaxell.pipeline import distributed, train_scene, validation_text

    distributed.from_arguments(args)  # one process unless asked (objects are shared out)

    for name in ("epochs", "batch_size", "samples"):
        _positive(name.replace("_", "-"), getattr(args, name))
    model = SceneModel.load(args.scene)
    cams = load_calibrated_images(args.cameras, args.world_obj, image_dir=args.images)
    labels = load_labels(args.labels)
    cfg = training_config(
        args.preset, epochs=args.epochs, batch_size=args.batch_size, seed=args.seed
    )
    nets, records = train_scene(
        model, labels, cams, cfg, args.out, objects=args.objects, seed=args.seed,
        samples=args.samples,
    )  # fmt: skip
    if not distributed.is_writer():
        return
    for oid, r in records.items():
        if r["trained"]:
            iou = validation_text([r["best_val_iou"]])
            print(f"object {oid}: {r['train_crops']} crops, validation IoU {iou}")
        else:
            print(f"object {oid}: not trained ({r['views']} labelled views)")
    print(f"wrote {len(nets)} networks to {args.out}")


def _intrinsics(args, names: list[str]):
    """``{image name: K}`` from ``--intrinsics`` or ``--cameras``."""
    import numpy as np

    if args.intrinsics is not None:
        fx, fy, cx, cy = args.intrinsics
        if not (fx > 0 and fy > 0):
            raise ValueError(f"--intrinsics: fx and fy must be positive, got {fx}, {fy}")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return dict.fromkeys(names, K)
    from jaxell.data.scene import load_calibrated_images

    cams = {c.name: c.K for c in load_calibrated_images(args.cameras)}
    shared = {tuple(K.ravel()) for K in cams.values()}
    out = {}
    for n in names:
        K = cams.get(n, cams.get(Path(n).name))
        if K is None:
            if len(shared) != 1:
                raise ValueError(
                    f"--cameras {args.cameras}: no camera for image {n!r} and the model's "
                    f"{len(shared)} cameras differ (give --intrinsics)"
                )
            K = next(iter(cams.values()))
        out[n] = K
    return out


def _localize(args) -> None:
    from tqdm import tqdm

    from jaxell.data import read_rgb
    from jaxell.data.scene import SceneModel
    from jaxell.detections import load_detections
    from jaxell.io import write_json_atomic
    from jaxell.pipeline import QueryImage, distributed, load_networks, localize_images, pose_record
    from jaxell.pose import LocalizeConfig
    from jaxell.viz import localization_overlay, save_png

    distributed.from_arguments(args)  # one process unless asked (images are shared out)
    _positive("budget", args.budget)
    if not args.images.is_dir():
        raise FileNotFoundError(f"--images: folder not found: {args.images}")
    scene = SceneModel.load(args.scene)
    table = load_detections(args.detections, args.bbox_format)
    missing = [n for n in table if not (args.images / n).is_file()]
    if missing:
        raise FileNotFoundError(
            f"--images {args.images}: no file for {len(missing)} detections entries, e.g. "
            f"{missing[0]!r}"
        )
    Ks = _intrinsics(args, list(table))
    nets = load_networks(args.networks, scene) if args.networks is not None else None
    images = [QueryImage(n, args.images / n, Ks[n]) for n in table]
    config = LocalizeConfig(budget=args.budget, refine=args.refine, seed=args.seed)
    locs, dets, _ = localize_images(images, table, scene, nets, config)
    if not distributed.is_writer():
        return
    records = []
    for im, d, loc in zip(images, dets, locs, strict=True):
        records.append({"image": im.name, "detections": len(d), **pose_record(loc)})
    write_json_atomic(
        args.out / "poses.json",
        {"scene": str(args.scene), "networks": str(args.networks), "images": records},
    )
    if not args.no_overlays:
        for im, d, loc in tqdm(list(zip(images, dets, locs, strict=True)), desc="overlays",
                               unit="image"):  # fmt: skip
            own = None
            if d.ellipses is not None and loc.ok:
                # Each detection's ellipse from the network of the instance RANSAC matched it to.
                cols = _matched_columns(scene, d, loc)
                own = d.ellipses[cols[:, 0], cols[:, 1]] if len(cols) else None
            R, t = (loc.R, loc.t) if loc.ok else (None, None)
            canvas = localization_overlay(read_rgb(im.path), scene, im.K, R, t, own, None)
            save_png(
                args.out / "overlays" / (Path(im.name).with_suffix("").as_posix() + ".png"), canvas
            )
    ok = sum(loc.ok for loc in locs)
    print(f"wrote {args.out / 'poses.json'}: {ok}/{len(locs)} images localised")


def _matched_columns(scene, detections, loc):
    """``(n, 2)`` (detection, candidate column) of the detections RANSAC matched to an object."""
    import numpy as np

    from jaxell.pipeline import candidate_column

    out = []
    for d, oid in enumerate(loc.inliers):
        if oid >= 0:
            out.append((d, candidate_column(scene, int(detections.categories[d]), int(oid))))
    return np.asarray(out, int).reshape(-1, 2)


_COMMANDS = {"sfm": _sfm, "scene": _scene, "label": _label, "train": _train, "localize": _localize}


def main(argv=None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    if args.version:
        _versions()
        return 0
    if args.command is None:
        p.print_help()
        return 0
    try:
        _COMMANDS[args.command](args)
    except (ValueError, FileNotFoundError) as e:
        print(f"jaxell {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


def cli() -> int:
    """The ``jaxell`` command: ``main`` after the process setup of every jaxell command-line
    program (``jaxell.runtime.configure_cli``: one XLA device per core, compiled programs
    cached)."""
    from jaxell.runtime import configure_cli

    configure_cli()
    return main()


if __name__ == "__main__":
    raise SystemExit(cli())
