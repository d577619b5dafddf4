"""The paper's study of the sampling loss's embeddings (its Sec. "Comparison of different
embedding functions").

(b) The gradients during training: ``gradient_stats`` summarises a run's per-step gradient
norms (the ``diagnostics`` of ``jaxell.nn.train.TrainResult``).
(c) Does a loss rank predictions as the IoU does? Over random pairs of crop-normalised
ellipses (``crop_ellipse_pairs``: half small perturbations of a label, the regime of a trained
network, half independent pairs), the loss of each embedding form (``pair_losses``) and the
Spearman rank correlation between the loss and the IoU (``pair_study``; kept in a file and
reused by ``cached_pair_study``).
(d) Does the paper's ordering of the four quadratic forms hold? ``paper_ordering`` ranks the
forms run by their mean IoU beside ``PAPER_FORM_ORDER``. ``FORM_LABELS`` names every form as
the paper writes it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxell.io import write_json_atomic

__all__ = [
    "FORM_LABELS",
    "PAPER_FORM_ORDER",
    "cached_pair_study",
    "crop_ellipse_pairs",
    "gradient_stats",
    "pair_losses",
    "pair_study",
    "paper_ordering",
]

#: The paper's order of the quadratic embedding forms (``jaxell.nn.losses.sampling_loss``), from
#: the one it found worst to the one it found best by mean IoU (its Table).
PAPER_FORM_ORDER = ("inv_ab2", "inv_ab", "ab2", "ab")
#: Each form of ``jaxell.nn.losses.SAMPLING_FORMS`` as the paper writes it (the matrix M of the
#: embedding, or the radial distance), for reports and figures.
FORM_LABELS = {
    "inv_ab2": "diag(1/α², 1/β²)",
    "inv_ab": "diag(1/α, 1/β)",
    "ab2": "diag(α², β²)",
    "ab": "diag(α, β)",
    "distance": "radial distance",
}


def gradient_stats(out_grad_norm: Sequence[float], grad_norm: Sequence[float]) -> dict:
    """The gradient norms of a training run's steps (``out_grad_norm`` and ``grad_norm`` of
    the ``diagnostics`` of ``jaxell.nn.train.TrainResult``, one value per step) in four numbers:
    ``{"out_grad_median", "out_grad_max", "weight_grad_median", "weight_grad_max_over_median"}``
    (floats); ``{}`` when no step was recorded."""
    g = np.asarray(out_grad_norm, np.float64)
    w = np.asarray(grad_norm, np.float64)
    if not len(g):
        return {}
    return {
        "out_grad_median": float(np.median(g)),
        "out_grad_max": float(g.max()),
        "weight_grad_median": float(np.median(w)),
        "weight_grad_max_over_median": float(w.max() / np.median(w)),
    }


def crop_ellipse_pairs(rng: np.random.Generator, n: int):
    """``n`` pairs (gt, other) of crop-normalised ellipses, as float64 arrays.

    The gt looks like a label (centre near the crop's, major semi-axis 15–50 % of the crop,
    aspect 0.2–1). The first half of the others perturb it (centre by N(0, σα), axes by
    exp N(0, σ), angle by N(0, σ) rad, σ ~ U(0, 0.4) per pair): a trained network's errors.
    The second half are independent ellipses of the same distribution.
    **Returns:** ``((c, axes, angle) of gt, (c, axes, angle) of other, kind (n,))`` with
    ``kind`` ``"near"`` or ``"independent"``.
    """

    def draw(k):
        a = rng.uniform(0.15, 0.5, k)
        axes = np.stack([a, a * rng.uniform(0.2, 1.0, k)], -1)
        return rng.uniform(0.35, 0.65, (k, 2)), axes, rng.uniform(-np.pi / 2, np.pi / 2, k)

    c, ax, th = draw(n)
    near = n // 2
    s = rng.uniform(0.0, 0.4, near)
    c2, ax2, th2 = draw(n)
    c2[:near] = c[:near] + rng.normal(size=(near, 2)) * (s * ax[:near, 0])[:, None]
    ax2[:near] = ax[:near] * np.exp(rng.normal(size=(near, 2)) * s[:, None])
    th2[:near] = th[:near] + rng.normal(size=near) * s
    kind = np.array(["near"] * near + ["independent"] * (n - near))
    return (c, ax, th), (c2, ax2, th2), kind


def pair_losses(forms, n: int, seed: int):
    """The ``n`` pairs of ``crop_ellipse_pairs`` (seeded by ``[seed, 7]``) scored in float32:
    ``(iou (n,), {form: sampling loss (n,)}, kind (n,))``, float64 arrays."""
    import jax

    from jaxell.geometry import Ellipse, ellipse_iou
    from jaxell.nn.losses import sampling_loss

    gt, other, kind = crop_ellipse_pairs(np.random.default_rng([seed, 7]), n)
    g = Ellipse.create(*gt, dtype=np.float32)
    o = Ellipse.create(*other, dtype=np.float32)
    iou = np.asarray(ellipse_iou(o, g), np.float64)
    loss_fn = jax.jit(sampling_loss, static_argnames="form")
    losses = {f: np.asarray(loss_fn(o, g, form=f), np.float64) for f in forms}
    return iou, losses, kind


def pair_study(forms, n: int, seed: int) -> dict:
    """Per form: Spearman ρ between the loss and the IoU over all pairs, the perturbed
    (``near``) ones, the perturbed ones with IoU > 0.5 and the independent ones; and the mean
    IoU of each kind. ``{"n", "iou_mean": {kind}, "spearman": {form: {...}}}``."""
    from scipy.stats import spearmanr

    iou, losses, kind = pair_losses(forms, n, seed)
    out = {"n": n, "iou_mean": {}, "spearman": {}}
    for k in ("near", "independent"):
        out["iou_mean"][k] = float(iou[kind == k].mean())
    for form in forms:
        loss = losses[form]
        rho = {}
        for name, sel in (("all", slice(None)), ("near", kind == "near")):
            rho[name] = float(spearmanr(loss[sel], iou[sel]).statistic)
        sel = kind == "near"
        hi = iou[sel] > 0.5  # the regime that decides IoU > 0.8
        rho["near_iou_gt_0.5"] = float(spearmanr(loss[sel][hi], iou[sel][hi]).statistic)
        rho["independent"] = float(
            spearmanr(loss[kind == "independent"], iou[kind == "independent"]).statistic
        )
        out["spearman"][form] = rho
    return out


def cached_pair_study(path: str | Path, forms, n: int, seed: int) -> dict:
    """``pair_study(forms, n, seed)`` with its ``seed``, kept in the JSON file ``path``: the
    file is reused when it holds the same ``n``, ``seed`` and set of forms, else the study is
    run and written (atomically)."""
    path = Path(path)
    if path.is_file():
        study = json.loads(path.read_text())
        same = (study.get("n"), study.get("seed"), set(study.get("spearman", ())))
        if same == (n, seed, set(forms)):
            return study
    study = {**pair_study(forms, n, seed), "seed": seed}
    write_json_atomic(path, study)
    return study


def paper_ordering(mean_iou: Mapping[str, float]) -> tuple[list[str], list[str]]:
    """The forms of ``PAPER_FORM_ORDER`` that ``mean_iou`` (``{form: mean IoU}``) scores, worst
    to best: in the paper's order and by ``mean_iou`` (a tie keeps the paper's order). The
    paper's ordering holds where the two lists are equal."""
    paper = [f for f in PAPER_FORM_ORDER if f in mean_iou]
    return paper, sorted(paper, key=lambda f: mean_iou[f])
