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
``--out/runs/<object>`` (``<object>-seed<k>``) with ``--preset`` (``cpu``: 180 epochs, ~2 min
per object here).
Default: objects driller and cat, 160 synthetic images each (measured: 5.1 min on the
2-core CPU shared with other jobs, the data already rendered; docs/results/detection_noise.md).
Writes ``results.json``, ``report.md`` and ``noise.png`` to ``--out``; resumable (finished
objects are cached in ``--out/objects``).
"""

from __future__ import annotations

import argparse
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
_COMPARED = (("median_position_error_m", "median error", False), ("add_10", "ADD-10 %", True),
             ("mean_iou", "mean IoU", True))  # fmt: skip


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.detection_noise", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--data", type=Path, help="BOP LINEMOD(-like) root (default: generate one)")
    p.add_argument("--synth", type=Path, default=DEFAULT_DATA,
                   help="where the synthetic dataset is written")  # fmt: skip
    p.add_argument("--split", default="test")
    p.add_argument("--objects", nargs="+", help=f"names (default {' '.join(DEFAULT_OBJECTS)})")
    p.add_argument("--images", type=int, default=DEFAULT_IMAGES, help="synthetic images/object")
    p.add_argument("--scale", type=float, default=1.0, help="synthetic image scale")
    p.add_argument("--noise", type=float, nargs="+", default=list(DEFAULT_NOISE),
                   help="half-ranges (px)")  # fmt: skip
    p.add_argument("--networks", type=Path, help="folder of trained runs <object>/best to reuse")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--batch-size", type=int, help="override the preset's batch size")
    p.add_argument("--noise-deg", type=float, default=2.0, help="orientation noise per Euler angle")
    p.add_argument("--out", type=Path, default=Path("results/detection_noise"))
    p.add_argument("--seed", type=int, default=0, help="split, noise and first training seed")
    p.add_argument("--seeds", type=int, default=1,
                   help="networks per object (training seeds; default 1)")  # fmt: skip
    return p


def _check(args, p):
    if any(h < 0 or not np.isfinite(h) for h in args.noise):
        p.error(f"--noise: half-ranges must be finite and >= 0, got {args.noise}")
    for flag, v, lo in (("--images", args.images, 10), ("--epochs", args.epochs, 1),
                        ("--batch-size", args.batch_size, 1),
                        ("--seeds", args.seeds, 1)):  # fmt: skip
        if v is not None and v < lo:
            p.error(f"{flag} must be >= {lo}, got {v}")
    if not 0 < args.scale <= 2:
        p.error(f"--scale must be in (0, 2], got {args.scale}")
    if args.noise_deg < 0:
        p.error(f"--noise-deg must be >= 0, got {args.noise_deg}")
    if args.networks is not None and not args.networks.is_dir():
        p.error(f"--networks: not a folder: {args.networks}")
    if args.data is not None and not args.data.is_dir():
        p.error(f"--data: not a folder: {args.data}")


def run_object(root: Path, split: str, obj_id: int, name: str, args, out: Path) -> dict:
    """One object at every noise level; cached in ``out/objects/<name>.json``."""
    from jaxell import pipeline as pl
    from jaxell.data import read_rgb
    from jaxell.geometry import ellipse_from_box
    from jaxell.metrics import difference_table

    cache = out / "objects" / f"{name}.json"
    # v3: every metric an interval, per-seed networks, the paired difference.
    key = {"v": 3, "args": pl.settings_key(args, ignore=("objects",))}  # every setting
    if (got := pl.cached_entry(cache, {"key": key})) is not None:
        return got
    t0 = time.perf_counter()
    # The procedure of experiments.linemod_position, step for step (same split, same
    # ellipsoid), so that its trained networks apply (--networks: its runs/<object>[-seed<s>]).
    try:
        o = pl.position_object(root, split, obj_id, args.seed, args.noise_deg)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    configs = pl.seed_configs(args.preset, args.seed, args.seeds, epochs=args.epochs,
                              batch_size=args.batch_size)  # fmt: skip
    try:  # the preset's network (cpu: the last epoch, every view training), as linemod_position
        nets = pl.train_seeds(o.train, o.train_labels, configs, out / "runs", name,
                              seed=args.seed, reuse=args.networks)  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"object {name}: {e}") from None
    t_net = time.perf_counter() - t0
    images = [read_rgb(v.image_path) for v in o.test]
    h, w = images[0].shape[:2]
    boxes = o.boxes
    unit = np.random.default_rng([args.seed, obj_id, 7]).uniform(-1.0, 1.0, boxes.shape)
    metrics = (*METRICS, "p1e_solved")  # the statistic over frames of each: position_intervals
    levels = []
    for half in args.noise:
        noisy = pl.perturb_boxes(boxes, unit, half, w, h)
        ells = {"predicted": [pl.predict_boxes(n.network, images, noisy) for n in nets],
                "inscribed": [ellipse_from_box(noisy)]}  # the baseline needs no seeds  # fmt: skip
        # One bootstrap seed per object: both methods get the same frames (paired).
        got = {m: o.intervals(runs, metrics) for m, runs in ells.items()}
        # Strict JSON: a median that is infinite (P1E failed on over half the frames) is null.
        row = {"half_range_px": half, "mean_box_shift_px": float(np.abs(noisy - boxes).mean())}
        row.update({m: pl.interval_table(g) for m, g in got.items()})
        row["difference"] = difference_table(got["predicted"], got["inscribed"])
        levels.append(row)
    entry = {"key": key, "obj_id": obj_id, "name": name, "test_images": len(o.test),
             "diameter_m": o.diameter, "test_images_files": [v.image_path.name for v in o.test],
             "ellipsoid": pl.ellipsoid_json(o.ellipsoid),
             "networks": [str(n.checkpoint) for n in nets], "network_seconds": t_net,
             "levels": levels, "seconds": time.perf_counter() - t0}  # fmt: skip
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
            for ax, y in zip(axs, (pe, ad, ok), strict=True):
                ax.plot(x, y, **kw)
    ylabels = ("median position error (cm)", "ADD-10 % (% of test images)",
               "P1E solved (% of test images)")  # fmt: skip
    for ax, y in zip(axs, ylabels, strict=True):
        ax.set_ylabel(y)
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
    per_obj = {name: run_object(root, args.split, obj_id, name, args, out)
               for obj_id, name in tqdm(objects, desc="objects", unit="obj")}  # fmt: skip
    title = f"P1E, ±{args.noise_deg:g}° orientation noise, box corners shifted by U(−h, h)"
    noise_plot(per_obj, out / "noise.png", title)
    seconds = time.perf_counter() - t0
    results = {"objects": per_obj, "noise_half_ranges_px": list(args.noise), "seconds": seconds,
               "preset": args.preset, "seeds": args.seeds, "synthetic": synthetic}  # fmt: skip
    write_json_atomic(out / "results.json", results)
    from jaxell.metrics import interval_scope, interval_text
    from jaxell.pipeline import verdict_line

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
    words = []
    for name, e in per_obj.items():
        for lv in e["levels"]:
            pr, ins, h = lv["predicted"], lv["inscribed"], lv["half_range_px"]
            cells = [interval_text(x[k]) for k in (*METRICS, "p1e_solved") for x in (pr, ins)]
            lines.append(f"| {name} | {h:g} | " + " | ".join(cells) + " |")
            words.append(verdict_line(f"{name}, h = {h:g} px", lv["difference"], _COMPARED,
                                      "predicted", "inscribed"))  # fmt: skip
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
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
