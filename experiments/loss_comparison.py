"""Multi-bin loss vs sampling loss (the paper's Sec. "Comparison with the previous multi-bin
loss" and its Table), on the synthetic LINEMOD-like data.

    python -m experiments.loss_comparison                          # default: driller and cat
    python -m experiments.loss_comparison --objects driller duck ape --epochs 150
    python -m experiments.loss_comparison --seeds 3                # intervals over seeds too
    python -m experiments.loss_comparison --data PATH/lm --objects 15 --preset paper

Per object, two regressors with the same network, data, augmentation, schedule and seed: one
with the multi-bin head and loss of the conference version (``jaxell.nn.losses.multibin_loss``:
8 orientation bins, cross-entropy + residual, L1 on centre and axes), one with the sampling
loss (``sampling_loss``, the paper's diag(α, β) embedding). The network of each (its ``best``
checkpoint: ``TrainConfig.select``, the last epoch for the ``cpu`` preset) is scored on the
test crops: mean IoU and fraction of IoU > 0.8, each with a 95 % bootstrap interval over
training seeds (``--seeds N``: seeds ``seed … seed+N−1``, default 1) × test crops, their mean
over objects, and the paired difference sampling − multi-bin (same crops) stated in words: a
tie when its interval holds 0. The training and
evaluation code is ``experiments._regressor``, shared with ``experiments.embedding_ablation``.

Default (by measurement, see ``docs/results/loss_comparison.md``): driller and cat, 160 synthetic
images each (80 train of which 13 validate, 80 test), the ``cpu`` preset's network at 60 epochs:
4 min 10 s wall on the 2-core CPU shared with other jobs. Writes ``results.json``,
``report.md`` and ``iou.png`` (cumulative 1 − IoU per object and loss). Resumable: finished
runs and units are reused.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from experiments import _regressor as reg
from jaxell.io import write_json_atomic, write_text_atomic

LOSSES = ("multibin", "sampling")
#: The paper's Table (7-Scenes objects, sequence 2): mean IoU with the multi-bin and with the
#: sampling loss, per object.
PAPER_TABLE = {
    "Tv (left)": (0.912, 0.96),
    "Tv (right)": (0.897, 0.936),
    "Xbox (left)": (0.869, 0.943),
    "Xbox (right)": (0.854, 0.952),
    "Chair (middle)": (0.906, 0.95),
    "Chair (left)": (0.888, 0.902),
    "Chair (right)": (0.847, 0.873),
    "Chess clock": (0.908, 0.936),
    "Video Games": (0.946, 0.945),
    "Interrupter": (0.918, 0.935),
    "Gamepad": (0.93, 0.941),
}


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.loss_comparison", description=__doc__.split("\n\n")[0]
    )
    reg.add_arguments(p, "results/loss_comparison")
    p.add_argument("--bins", type=int, default=8, help="orientation bins of the multi-bin head")
    return p


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    reg.check_arguments(p, args)
    if args.bins < 2:
        p.error(f"--bins must be >= 2, got {args.bins}")
    t0 = time.perf_counter()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    root, objects = reg.dataset_root(args)
    from tqdm import tqdm

    overrides = {"multibin": {"model": {"head": "multibin", "bins": args.bins}},
                 "sampling": {"form": "ab"}}  # fmt: skip
    configs = {loss: reg.train_config(args, **over) for loss, over in overrides.items()}
    # units[name][loss]: one unit per training seed.
    units: dict[str, dict[str, list[dict]]] = {}
    data = {}

    def loader(obj_id, name):
        if name not in data:
            data[name] = reg.object_data(root, args.split, obj_id, name, args.seed)
        return data[name]

    todo = [(o, loss) for o in objects for loss in LOSSES]
    for (obj_id, name), loss in tqdm(todo, desc="runs", unit="run", disable=args.no_progress):
        tag = f"{name}_{loss}" + (f"{args.bins}" if loss == "multibin" else "")
        units.setdefault(name, {})[loss] = reg.run_seeds(
            lambda o=obj_id, n=name: loader(o, n), overrides[loss], tag, out, args
        )
    from jaxell.viz import cumulative_plot

    names = [n for _, n in objects]
    cumulative_plot(
        {
            f"{n} {loss}": 1.0 - np.asarray(units[n][loss][0]["test_iou"])
            for n in names
            for loss in LOSSES
        },
        out / "iou.png",
        "1 − IoU with the projected ellipsoid",
        xmax=0.5,
        title="test crops: fraction with 1 − IoU below x",
    )
    table = reg.summarise(units, {n: i for i, n in objects}, [("sampling", "multibin")])
    mean, diff = table["mean"], table["difference"]
    beats = all(diff[n]["sampling-multibin"]["mean_iou"]["mean"] > 0 for n in names)
    beyond = all(diff[n]["sampling-multibin"]["mean_iou"]["lo"] > 0 for n in names)
    seconds = time.perf_counter() - t0
    unit_s = sum(u["seconds"] for n in names for loss in LOSSES for u in units[n][loss])
    per_seed = ("best_epoch", "best_val_iou", "train_s")  # lists, one per training seed
    results = {
        "objects": {
            n: {
                loss: {
                    **table["objects"][n][loss],
                    **{k: [u[k] for u in units[n][loss]] for k in per_seed},
                    "test_n": units[n][loss][0]["test_n"],
                }
                for loss in LOSSES
            }
            for n in names
        },
        "mean": mean,
        "difference": diff,
        "sampling_beats_multibin_on_every_object": beats,
        "sampling_beats_multibin_beyond_noise_on_every_object": beyond,
        "seeds": args.seeds,
        "bins": args.bins,
        "epochs": configs["sampling"].epochs,
        "preset": args.preset,
        "synthetic": args.data is None,
        "seconds": seconds,
        "unit_seconds": unit_s,
    }
    write_json_atomic(out / "results.json", results)
    head = [
        "object",
        "multi-bin mean IoU",
        "multi-bin IoU>0.8",
        "sampling mean IoU",
        "sampling IoU>0.8",
    ]
    stats = ("mean_iou", "frac_iou_gt_0.8")
    from jaxell.metrics import interval_text

    rows = [[n] + [interval_text(table["objects"][n][loss][k]) for loss in LOSSES for k in stats]
            for n in names]  # fmt: skip
    rows.append(["mean"] + [interval_text(mean[loss][k]) for loss in LOSSES for k in stats])
    paper = np.array(list(PAPER_TABLE.values()))
    u0 = units[names[0]]["sampling"][0]
    from jaxell.metrics import interval_scope

    report = [
        "# Multi-bin loss vs sampling loss (the paper's loss comparison)",
        "",
        f"Data: {'synthetic LINEMOD-like (jaxell.data.synth)' if args.data is None else root}; "
        f"per object {u0['fit_n']} training crops (+ {u0['val_n']} validation), "
        f"{u0['test_n']} test crops; preset `{args.preset}` for both losses: "
        f"{reg.describe(configs['sampling'])}; multi-bin with {args.bins} bins; "
        f"this invocation {seconds / 60:.1f} min, the training runs and their evaluation "
        f"{unit_s / 60:.1f} min (sum of the cached units).",
        "",
        reg.markdown_table(head, rows),
        "",
        f"Every cell: value [95 % bootstrap interval over "
        f"{interval_scope(args.seeds, 'test crops')}]; {args.seeds} training run(s) per cell.",
        "",
        "Sampling − multi-bin (paired, the same crops; a tie when the interval holds 0):",
        "",
        *reg.verdicts(diff, {"sampling": "sampling", "multibin": "multi-bin"}),
        "",
        f"Sampling loss ahead of multi-bin in mean IoU on every object: {'yes' if beats else 'no'}"
        f"; beyond noise on every object: {'yes' if beyond else 'no'}.",
        "",
        f"The paper's Table (7-Scenes, {len(paper)} objects, VGG-19 at 256 px): mean IoU over "
        f"its objects {paper[:, 0].mean():.3f} (multi-bin) vs {paper[:, 1].mean():.3f} "
        f"(sampling); sampling better on {int((paper[:, 1] > paper[:, 0]).sum())} of "
        f"{len(paper)} objects.",
        "",
        "![cumulative 1 − IoU](iou.png)",
        "",
    ]
    write_text_atomic(out / "report.md", "\n".join(report))
    print("\n".join(report[2:-3]))
    print(f"wrote {out}/results.json, report.md and iou.png in {seconds / 60:.1f} min")
    return results


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
