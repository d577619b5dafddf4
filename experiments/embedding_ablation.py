"""Embedding functions of the sampling loss (the paper's Sec. "Comparison of different embedding
functions", its Table and gradient figure), on the synthetic LINEMOD-like data.

    python -m experiments.embedding_ablation                      # default: 2 objects, 5 forms
    python -m experiments.embedding_ablation --forms ab inv_ab2 --epochs 150
    python -m experiments.embedding_ablation --seeds 3            # intervals over seeds too
    python -m experiments.embedding_ablation --data PATH/lm --objects 15 --preset paper

(a) Per object and form, a regressor is trained with the sampling loss whose embedding is
Φ(x) = (x−c)ᵀ R M Rᵀ (x−c) with M = diag(1/α², 1/β²) (``inv_ab2``, the ellipse's own
quadratic form), diag(1/α, 1/β), diag(α², β²), diag(α, β) (``ab``, the paper's), or the
signed-distance approximation ``jaxell.geometry.radial_distance`` (``distance``); the best
checkpoint (validation mean IoU) is scored on the test crops: mean IoU and fraction of IoU > 0.8,
each with a 95 % bootstrap interval over training seeds (``--seeds N``: seeds ``seed …
seed+N−1``, default 1) × test crops, and the paired difference of every form against ``ab``
(the paper's choice; the first form if ``ab`` is not run) on the same crops, in words (a tie
when the interval holds 0). (b) Every run records per-step losses and gradient norms
(``jaxell.nn.train`` diagnostics, summarised by ``jaxell.pipeline.gradient_stats``):
``gradients.png`` plots them for the first object and seed (the paper's figure, inv_ab2 vs ab).
(c) Over random pairs of crop ellipses (``--pairs``; ``jaxell.pipeline.pair_study``), the
Spearman rank correlation between each form's loss and the IoU: how faithfully a form ranks
predictions by what the task scores. (d) The report says whether the paper's ordering of the
four forms holds (by the estimates, ``jaxell.pipeline.paper_ordering``; the differences say
which steps of it are beyond noise).

Default (by measurement, see ``docs/results/embedding_ablation.md``): driller and cat, 160
synthetic images each (80 train of which 13 validate, 80 test), the ``cpu`` preset's network at
60 epochs (``experiments._regressor.DEFAULT_CPU_EPOCHS``), 4000 pairs: 8 min 35 s wall on the
2-core CPU shared with other jobs (load average 7–10), data already generated. Resumable:
finished runs (``runs/``), units (``units/``) and the pair study are reused.
"""

from __future__ import annotations

import argparse
import functools
import time

from experiments import _regressor as reg
from jaxell.io import write_json_atomic, write_text_atomic
from jaxell.pipeline.losses import (
    FORM_LABELS,
    PAPER_FORM_ORDER,
    cached_pair_study,
    gradient_stats,
    pair_losses,
    paper_ordering,
)
from jaxell.viz import scatter_panels, step_curves

#: The paper's Table (mean IoU, fraction of IoU > 0.8): synthetic driller, LINEMOD driller.
PAPER_TABLE = {
    "inv_ab2": (0.873, 0.86, 0.866, 0.90),
    "inv_ab": (0.910, 0.97, 0.903, 0.98),
    "ab2": (0.919, 0.98, 0.903, 0.97),
    "ab": (0.921, 0.98, 0.930, 0.99),
}
DEFAULT_PAIRS = 4000
#: The columns of table (b): a key of ``jaxell.pipeline.gradient_stats`` and its heading.
GRAD_COLUMNS = {"out_grad_median": "median ‖∂ℓ/∂out‖", "out_grad_max": "max ‖∂ℓ/∂out‖",
                "weight_grad_median": "median ‖∂L/∂w‖",
                "weight_grad_max_over_median": "max/median ‖∂L/∂w‖"}  # fmt: skip
#: The columns of table (c): a key of a Spearman ρ of ``jaxell.pipeline.pair_study``, its heading.
PAIR_COLUMNS = {"all": "all pairs", "near": "perturbed", "near_iou_gt_0.5": "perturbed, IoU > 0.5",
                "independent": "independent"}  # fmt: skip


def _parser():
    from jaxell.nn.losses import SAMPLING_FORMS

    p = argparse.ArgumentParser(
        prog="python -m experiments.embedding_ablation", description=__doc__.split("\n\n")[0]
    )
    reg.add_arguments(p, "results/embedding_ablation")
    p.add_argument(
        "--forms",
        nargs="+",
        default=list(PAPER_FORM_ORDER) + ["distance"],
        help=f"sampling-loss forms, among {' '.join(SAMPLING_FORMS)} (default: all)",
    )
    p.add_argument(
        "--pairs", type=int, default=DEFAULT_PAIRS, help="random ellipse pairs of study (c)"
    )
    return p


def main(argv=None) -> dict:
    from jaxell.nn.losses import SAMPLING_FORMS

    p = _parser()
    args = p.parse_args(argv)
    reg.check_arguments(p, args)
    bad = [f for f in args.forms if f not in SAMPLING_FORMS]
    if bad or len(set(args.forms)) != len(args.forms):
        p.error(f"--forms must be distinct, among {' '.join(SAMPLING_FORMS)}; got {args.forms}")
    if args.pairs < 20:
        p.error(f"--pairs must be >= 20, got {args.pairs}")
    t0 = time.perf_counter()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    root, objects = reg.dataset_root(args)
    from tqdm import tqdm

    # An object's data is made once, when a unit of it must be trained.
    load = functools.cache(lambda o, n: reg.object_data(root, args.split, o, n, args.seed))
    units: dict[str, dict[str, list[dict]]] = {}  # units[name][form]: one per training seed
    todo = [(o, f) for o in objects for f in args.forms]
    for (obj_id, name), form in tqdm(todo, desc="runs", unit="run", disable=args.no_progress):
        units.setdefault(name, {})[form] = reg.run_seeds(
            lambda o=obj_id, n=name: load(o, n), {"form": form}, f"{name}_{form}", out, args
        )
    pairs = cached_pair_study(out / "pairs.json", args.forms, args.pairs, args.seed)
    first = objects[0][1]
    run0 = {f: units[first][f][0] for f in args.forms}  # the first object's (first seed's) runs
    # The paper's gradient figure compares the ellipse's own quadratic form with its choice.
    shown = [f for f in ("inv_ab2", "ab") if f in args.forms]
    shown = shown if len(shown) == 2 else list(args.forms)[:2]
    step_curves(
        {FORM_LABELS[f]: run0[f] for f in shown},
        (("step_out_grad_norm", "‖∂ℓ/∂ellipse outputs‖ (mean over batch)"),
         ("step_grad_norm", "‖∂L/∂weights‖"), ("step_loss", "loss")),
        out / "gradients.png", f"training of {first}: gradient norms and loss per step (log scale)",
    )  # fmt: skip
    iou, losses, kind = pair_losses(args.forms, args.pairs, args.seed)
    scatter_panels(
        iou, {FORM_LABELS[f]: losses[f] for f in args.forms}, kind,
        {"independent": "tab:orange", "near": "tab:blue"}, out / "pairs.png", "IoU", "loss",
    )  # fmt: skip

    names = [n for _, n in objects]
    reference = "ab" if "ab" in args.forms else args.forms[0]
    compared = [(f, reference) for f in args.forms if f != reference]
    table = reg.summarise(units, {n: i for i, n in objects}, compared)
    mean = table["mean"]
    grads = {f: gradient_stats(u.get("step_out_grad_norm", []), u.get("step_grad_norm", []))
             for f, u in run0.items()}  # fmt: skip
    iou_of = lambda by_form: {f: by_form[f]["mean_iou"]["mean"] for f in args.forms}
    paper_forms, ours = paper_ordering(iou_of(mean))
    per_object_order = {n: paper_ordering(iou_of(table["objects"][n]))[1] for n in names}
    holds = ours == paper_forms
    seconds = time.perf_counter() - t0
    unit_s = sum(u["seconds"] for n in names for f in args.forms for u in units[n][f])
    per_seed = ("best_epoch", "best_val_iou", "train_s")  # lists, one per training seed
    runs = lambda us: {"test_n": us[0]["test_n"], **{k: [u[k] for u in us] for k in per_seed}}
    results = {
        "objects": {
            n: {f: {**table["objects"][n][f], **runs(units[n][f])} for f in args.forms}
            for n in names
        },
        "mean": mean,
        "difference": table["difference"],
        "reference_form": reference,
        "seeds": args.seeds,
        "gradients": {"object": first, **grads},
        "pairs": pairs,
        "order_worst_to_best": ours,
        "order_per_object": per_object_order,
        "paper_order_worst_to_best": paper_forms,
        "paper_order_holds": holds,
        "epochs": run0[args.forms[0]]["epochs"],
        "preset": args.preset,
        "synthetic": args.data is None,
        "seconds": seconds,
        "unit_seconds": unit_s,
    }
    write_json_atomic(out / "results.json", results)

    stats = {"mean_iou": "mean IoU", "frac_iou_gt_0.8": "IoU>0.8"}
    head = ["form", *(f"{n} {s}" for n in names for s in stats.values()), *stats.values()]
    by = [*(table["objects"][n] for n in names), mean]  # the column groups: objects, then mean
    from jaxell.metrics import interval_text

    cells = lambda f: [interval_text(t[f][k]) for t in by for k in stats]
    rows = [[FORM_LABELS[f], *cells(f)] for f in args.forms]
    grad_rows = [
        [FORM_LABELS[f], *(grads[f].get(k, "–") for k in GRAD_COLUMNS)] for f in args.forms
    ]
    rho = pairs["spearman"]
    pair_rows = [[FORM_LABELS[f], *(-rho[f][k] for k in PAIR_COLUMNS)] for f in args.forms]
    by_rho = sorted(args.forms, key=lambda f: -rho[f]["near_iou_gt_0.5"], reverse=True)
    u0 = run0[args.forms[0]]
    order = lambda forms: " < ".join(FORM_LABELS[f] for f in forms)
    from jaxell.metrics import interval_scope

    report = [
        "# Embedding functions of the sampling loss (the paper's embedding ablation)",
        "",
        f"Data: {'synthetic LINEMOD-like (jaxell.data.synth)' if args.data is None else root}, "
        f"objects {', '.join(names)}; per object {u0['fit_n']} training crops "
        f"(+ {u0['val_n']} validation), {u0['test_n']} test crops; preset `{args.preset}`: "
        f"{reg.describe(reg.train_config(args))}; this invocation {seconds / 60:.1f} min, "
        f"the training runs and their evaluation {unit_s / 60:.1f} min (sum of the cached units).",
        "",
        "## (a) Test IoU of the best checkpoint per form",
        "",
        reg.markdown_table(head, rows),
        "",
        f"Every cell: value [95 % bootstrap interval over "
        f"{interval_scope(args.seeds, 'test crops')}]; {args.seeds} training run(s) per cell.",
        "",
        f"Each form − {FORM_LABELS[reference]} (paired, the same crops; a tie when "
        "the interval holds 0):",
        "",
        *reg.verdicts(table["difference"], FORM_LABELS),
        "",
        "The paper's Table, for reference (synthetic driller, LINEMOD driller; VGG-19 at 256 px,"
        " 100 epochs):",
        "",
        reg.markdown_table(
            ["form", "synth. mean IoU", "synth. IoU>0.8", "LINEMOD mean IoU", "LINEMOD IoU>0.8"],
            [[FORM_LABELS[f], *PAPER_TABLE[f]] for f in PAPER_FORM_ORDER],
        ),
        "",
        f"## (b) Gradients during training ({first})",
        "",
        "Per step: ‖∂ℓ/∂outputs‖ is the mean over the batch of the norm of each sample's loss "
        "gradient with respect to its 5 network outputs (the ellipse parameters); ‖∂L/∂weights‖"
        " the global norm of the batch loss's gradient over the weights.",
        "",
        reg.markdown_table(["form", *GRAD_COLUMNS.values()], grad_rows),
        "",
        "![gradient norms and loss per step](gradients.png)",
        "",
        "## (c) Does the loss rank predictions as the IoU does?",
        "",
        f"{pairs['n']} pairs of crop ellipses: half perturbations of a label (mean IoU "
        f"{pairs['iou_mean']['near']:.3f}), half independent (mean IoU "
        f"{pairs['iou_mean']['independent']:.3f}). −Spearman ρ(loss, IoU): 1 means the loss "
        "orders the pairs exactly as the IoU does (in reverse).",
        "",
        reg.markdown_table(["form", *PAIR_COLUMNS.values()], pair_rows),
        "",
        "Best agreement with the IoU where it matters (perturbed, IoU > 0.5), best first: "
        + ", ".join(f"{FORM_LABELS[f]} ({-rho[f]['near_iou_gt_0.5']:.3f})" for f in by_rho)
        + ".",
        "",
        "![loss against IoU](pairs.png)",
        "",
        "## (d) The paper's ordering",
        "",
        f"Paper, worst to best by mean IoU: {order(paper_forms)}. Here (mean over objects): "
        f"{order(ours)}. The paper's ordering {'holds' if holds else 'does not hold'} here.",
        "",
        *(f"- {n}: {order(per_object_order[n])}" for n in names),
        "",
    ]
    write_text_atomic(out / "report.md", "\n".join(report))
    print("\n".join(report[2:]))
    print(f"wrote {out}/results.json, report.md and figures in {seconds / 60:.1f} min")
    return results


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
