"""Robustness to detection noise (the paper's Sec. 5.6 figure): camera position from one object
with noisy boxes, predicted vs inscribed ellipses.

    python -m experiments.detection_noise                       # synthetic LINEMOD-like default
    python -m experiments.detection_noise --data data/synth_linemod \\
        --networks results/linemod_position/runs               # reuse trained networks
    python -m experiments.detection_noise --noise 0 5 10 20 --objects driller cat duck
    python -m experiments.detection_noise --seeds 3             # intervals over seeds too

The single-object setting of ``experiments.linemod_position`` (same frames, same 50/50 split,
same ellipsoid reconstruction from 3 spread training views, same networks): on the test images
each box corner coordinate is shifted by U(−h, h) px, the half-range ``h`` of the paper's
figure, for each ``h`` of ``--noise`` (the same unit draws scaled by ``h``, so the levels are
nested); the ellipse is predicted from the crop of the *perturbed* box, or inscribed in it,
and the camera position computed by P1E from the true orientation perturbed by U(−2°, 2°) per
Euler angle (the same rotations at every level). Reported per object and level: median
position error (a frame where P1E has no solution counts as infinite), ADD-10 %, the mean IoU
of the ellipse with the projected ellipsoid, and the fraction of frames P1E solved, each as
``{"mean", "lo", "hi"}``: the value and its 95 % bootstrap interval over training seeds
(``--seeds N``: networks of seeds ``seed … seed+N−1``, default 1) × test frames
(``jaxell.metrics``; None where a median is infinite), and ``difference``, the paired
predicted − inscribed on the same frames, put in words in the report (a tie when its interval
holds 0).

Networks: ``--networks DIR`` reuses ``DIR/<object>/best`` where present (and
``DIR/<object>-seed<k>/best`` for the further seeds: e.g. the runs of
``experiments.linemod_position``; they are only valid with the data they were trained on, so
pass that data with ``--data``); otherwise each object's network is trained into
``--out/runs/<object>`` (``<object>-seed<k>``) with ``--preset`` (``cpu``: 150 epochs, ~1 min
per object here).
Default: objects driller and cat, 160 synthetic images each (measured: ≤ 10 min on the
2-core CPU from a fresh clone, rendering and training included). Writes ``results.json``,
``report.md`` and ``noise.png`` to ``--out``; resumable (finished objects are cached in
``--out/objects``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic, write_text_atomic

DEFAULT_OBJECTS = ("driller", "cat")
DEFAULT_DATA = Path("data/synth_linemod")
DEFAULT_IMAGES = 160
DEFAULT_NOISE = (0.0, 2.0, 4.0, 8.0, 16.0)
METRICS = ("median_position_error_m", "add_10", "mean_iou")
METHODS = ("predicted", "inscribed")
#: The differences the report puts in words (metric, name, higher is better).
_COMPARED = (
    ("median_position_error_m", "median error", False),
    ("add_10", "ADD-10 %", True),
    ("mean_iou", "mean IoU", True),
)


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.detection_noise", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, help="BOP LINEMOD(-like) root (default: generate one)")
    p.add_argument(
        "--synth", type=Path, default=DEFAULT_DATA, help="where the synthetic dataset is written"
    )
    p.add_argument("--split", default="test")
    p.add_argument("--objects", nargs="+", help=f"names (default {' '.join(DEFAULT_OBJECTS)})")
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="synthetic images/object")
    p.add_argument("--scale", type=float, default=1.0, help="synthetic image scale")
    p.add_argument(
        "--noise", type=float, nargs="+", default=list(DEFAULT_NOISE), help="half-ranges (px)"
    )
    p.add_argument("--networks", type=Path, help="folder of trained runs <object>/best to reuse")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--batch-size", type=int, help="override the preset's batch size")
    p.add_argument("--noise-deg", type=float, default=2.0, help="orientation noise per Euler angle")
    p.add_argument("--out", type=Path, default=Path("results/detection_noise"))
    p.add_argument("--seed", type=int, default=0, help="split, noise and first training seed")
    p.add_argument(
        "--seeds", type=int, default=1, help="networks per object (training seeds; default 1)"
    )
    return p


def _check(args, p):
    if any(h < 0 or not np.isfinite(h) for h in args.noise):
        p.error(f"--noise: half-ranges must be finite and >= 0, got {args.noise}")
    if args.images < 10:
        p.error(f"--images must be >= 10, got {args.images}")
    if not 0 < args.scale <= 2:
        p.error(f"--scale must be in (0, 2], got {args.scale}")
    if args.epochs is not None and args.epochs < 1:
        p.error(f"--epochs must be >= 1, got {args.epochs}")
    if args.batch_size is not None and args.batch_size < 1:
        p.error(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.noise_deg < 0:
        p.error(f"--noise-deg must be >= 0, got {args.noise_deg}")
    if args.networks is not None and not args.networks.is_dir():
        p.error(f"--networks: not a folder: {args.networks}")
    if args.data is not None and not args.data.is_dir():
        p.error(f"--data: not a folder: {args.data}")


def _network(name, args, out, train_v, labels_tr, k: int):
    """The object's network of training seed ``args.seed + k``: reused from ``--networks``
    when there, else trained (cached); the first seed's run is ``<object>``, the others'
    ``<object>-seed<s>`` (as ``experiments.linemod_position`` names them)."""
    from jaxell.nn.predict import load_network
    from jaxell.nn.train import training_config
    from jaxell.pipeline import train_object

    seed = args.seed + k
    run_name = name if k == 0 else f"{name}-seed{seed}"
    given = None if args.networks is None else args.networks / run_name / "best"
    if given is not None and (given / "train.json").is_file():
        return load_network(given), str(given)
    run = out / "runs" / run_name
    cfg = training_config(args.preset, epochs=args.epochs, batch_size=args.batch_size, seed=seed)
    # A sixth of the training images validates (best checkpoint), as linemod_position does.
    try:
        net = train_object(train_v, labels_tr, cfg, run, seed=args.seed).network
    except ValueError as e:
        raise SystemExit(f"object {name}: {e}") from None
    return net, str(run / "best")


def run_object(root: Path, split: str, obj_id: int, name: str, args, out: Path) -> dict:
    """One object at every noise level; cached in ``out/objects/<name>.json``."""
    from jaxell.data import read_rgb
    from jaxell.geometry import ellipse_from_box
    from jaxell.metrics import paired_difference, position_frames, strict, with_interval
    from jaxell.pipeline import (
        evaluate_positions,
        labelled,
        model_sample,
        noisy_orientations,
        perturb_boxes,
        predict_boxes,
        split_object,
    )

    cache = out / "objects" / f"{name}.json"
    # v3: every metric an interval, per-seed networks, the paired difference.
    key = {"noise": list(args.noise), "networks": str(args.networks), "seed": args.seed,
           "seeds": args.seeds, "v": 3}  # fmt: skip
    if cache.is_file():
        got = json.loads(cache.read_text())
        if got.get("key") == key:
            return got
    t0 = time.perf_counter()
    # The procedure of experiments.linemod_position, step for step (same split, same
    # ellipsoid), so that its trained networks apply.
    try:
        obj = split_object(root, split, obj_id, args.seed)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    ellipsoid = obj.ellipsoid
    train_v, labels_tr = labelled(ellipsoid, obj.train)
    test_v, labels_te = labelled(ellipsoid, obj.test)
    nets = [_network(name, args, out, train_v, labels_tr, k) for k in range(args.seeds)]
    t_net = time.perf_counter() - t0
    images = [read_rgb(v.image_path) for v in test_v]
    h, w = images[0].shape[:2]
    boxes = np.stack([v.box for v in test_v])
    rng = np.random.default_rng([args.seed, obj_id, 7])
    unit = rng.uniform(-1.0, 1.0, boxes.shape)
    R_noisy = noisy_orientations(test_v, [args.seed, obj_id], args.noise_deg)
    pts, diameter = model_sample(root, obj_id)

    def frames(r):  # per metric: per-frame values (N,) and the statistic over frames
        f = position_frames(r, diameter)
        return {**{k: f[k] for k in METRICS}, "p1e_solved": (r.valid.astype(np.float64), "mean")}

    levels = []
    for half in args.noise:
        noisy = perturb_boxes(boxes, unit, half, w, h)
        ells = {
            "predicted": [predict_boxes(net, images, noisy) for net, _ in nets],
            "inscribed": [ellipse_from_box(noisy)],
        }  # the baseline needs no seeds
        row = {"half_range_px": half, "mean_box_shift_px": float(np.abs(noisy - boxes).mean())}
        got = {}
        for method, per_seed in ells.items():
            runs = [frames(evaluate_positions(e, ellipsoid, test_v, R_noisy, pts, labels_te))
                    for e in per_seed]  # fmt: skip
            for k, (_, stat) in runs[0].items():
                table = np.stack([r[k][0] for r in runs])  # (seeds, frames)
                # One bootstrap seed per object: both methods get the same frames (paired).
                got[method, k] = with_interval(table, stat, seed=obj_id)
            # Strict JSON: a median that is infinite (P1E failed on over half the frames) is null.
            row[method] = {k: strict(got[method, k][0]) for k in runs[0]}
        row["difference"] = {
            k: strict(paired_difference(got["predicted", k], got["inscribed", k]))
            for k in row["inscribed"]
        }
        levels.append(row)
    entry = {
        "key": key,
        "obj_id": obj_id,
        "name": name,
        "test_images": len(test_v),
        "diameter_m": diameter,
        "test_images_files": [v.image_path.name for v in test_v],
        "ellipsoid": {
            "center": np.asarray(ellipsoid.center).tolist(),
            "axes": np.asarray(ellipsoid.axes).tolist(),
            "rotation": np.asarray(ellipsoid.rotation).tolist(),
        },
        "networks": [path for _, path in nets],
        "network_seconds": t_net,
        "levels": levels,
        "seconds": time.perf_counter() - t0,
    }
    write_json_atomic(cache, entry)
    return entry


def noise_plot(per_obj: dict, path: Path, title: str) -> None:
    """Median position error and ADD-10 % against the noise half-range, per object × method."""
    from jaxell.viz import pyplot, save_figure

    fig, axs = pyplot().subplots(1, 3, figsize=(11.0, 3.4), dpi=100)
    styles = {"predicted": "-", "inscribed": "--"}
    for k, (name, e) in enumerate(per_obj.items()):
        x = [lv["half_range_px"] for lv in e["levels"]]
        for m in METHODS:
            med = [lv[m]["median_position_error_m"]["mean"] for lv in e["levels"]]
            # An infinite median (P1E failed on over half the frames) is left out of the curve.
            pe = [np.nan if v is None else 100 * v for v in med]
            ad = [100 * lv[m]["add_10"]["mean"] for lv in e["levels"]]
            ok = [100 * lv[m]["p1e_solved"]["mean"] for lv in e["levels"]]
            label = f"{name}, {m}" + (" (median ∞ at some h)" if None in med else "")
            kw = dict(ls=styles[m], marker="o", ms=3, color=f"C{k}", label=label)
            axs[0].plot(x, pe, **kw)
            axs[1].plot(x, ad, **kw)
            axs[2].plot(x, ok, **kw)
    axs[0].set_ylabel("median position error (cm)")
    axs[1].set_ylabel("ADD-10 % (% of test images)")
    axs[2].set_ylabel("P1E solved (% of test images)")
    for ax in axs:
        ax.set_xlabel("box corner shift half-range (px)")
        ax.grid(alpha=0.3)
    axs[1].set_ylim(0, 100)
    axs[2].set_ylim(0, 105)
    axs[2].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    _check(args, p)
    t0 = time.perf_counter()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    from jaxell.pipeline import linemod_dataset

    try:
        root, objects, synthetic = linemod_dataset(
            args.data, args.objects, synthetic_root=args.synth, default=DEFAULT_OBJECTS,
            images=args.images, seed=args.seed, split=args.split, scale=args.scale,
        )  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"--objects: {e}") from None
    per_obj = {}
    for obj_id, name in tqdm(objects, desc="objects", unit="obj"):
        per_obj[name] = run_object(root, args.split, obj_id, name, args, out)
    noise_plot(
        per_obj,
        out / "noise.png",
        f"P1E, ±{args.noise_deg:g}° orientation noise, box corners shifted by U(−h, h)",
    )
    seconds = time.perf_counter() - t0
    results = {
        "objects": per_obj,
        "noise_half_ranges_px": list(args.noise),
        "seconds": seconds,
        "preset": args.preset,
        "seeds": args.seeds,
        "synthetic": synthetic,
    }
    write_json_atomic(out / "results.json", results)
    from jaxell.metrics import interval_scope, verdict

    lines = [
        "# Robustness to detection noise (camera position from one object)",
        "",
        f"Data: {'synthetic LINEMOD-like (jaxell.data.synth)' if synthetic else root}; "
        f"box corners shifted by U(−h, h) px; P1E with U(−{args.noise_deg:g}°, "
        f"{args.noise_deg:g}°) orientation noise; {args.seeds} network(s) per object; "
        f"{seconds / 60:.1f} min. Every cell: value [95 % bootstrap interval over "
        f"{interval_scope(args.seeds)}].",
        "",
        "| object | h (px) | pred. median pos. err. (m) | insc. median pos. err. (m) "
        "| pred. ADD-10 % | insc. ADD-10 % | pred. IoU | insc. IoU | pred. P1E solved "
        "| insc. P1E solved |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    num = lambda v: "∞" if v is None else f"{v:.3f}"
    cell = lambda d: f"{num(d['mean'])} [{num(d['lo'])}, {num(d['hi'])}]"
    words = []
    for name, e in per_obj.items():
        for lv in e["levels"]:
            pr, ins = lv["predicted"], lv["inscribed"]
            cells = [cell(x[k]) for k in (*METRICS, "p1e_solved") for x in (pr, ins)]
            lines.append(f"| {name} | {lv['half_range_px']:g} | " + " | ".join(cells) + " |")
            d = lv["difference"]
            words.append(f"- **{name}, h = {lv['half_range_px']:g} px**: " + "; ".join(
                verdict(label, d[k], "predicted", "inscribed", higher)
                for k, label, higher in _COMPARED) + ".")  # fmt: skip
    lines += [
        "",
        "A frame where P1E finds no position counts as an infinite error; ∞: it failed on more "
        "than half of the test images.",
        "",
        "Predicted − inscribed (paired, the same frames; a tie when the interval holds 0):",
        "",
        *words,
    ]
    lines += ["", "Networks: " + "; ".join(f"{n}: {', '.join(e['networks'])}"
                                           for n, e in per_obj.items())]  # fmt: skip
    lines += ["", "![error vs noise](noise.png)", ""]
    write_text_atomic(out / "report.md", "\n".join(lines))
    print("\n".join(lines[:-3]))
    print(f"wrote {out}/results.json, report.md and noise.png in {seconds / 60:.1f} min")
    return results


if __name__ == "__main__":
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache()  # compiled programs reused by the next run (jaxell.cache)
    main()
