"""Smoke test of ``python -m experiments.embedding_ablation`` on a tiny synthetic dataset."""

import json

import numpy as np
import pytest

from experiments.embedding_ablation import main
from jaxell.pipeline import crop_ellipse_pairs
from jaxell.testing import polygon_iou
from tests.experiments._tiny import DRILLER, tiny_linemod


def _ranks(x):
    r = np.empty(len(x))
    r[np.argsort(x)] = np.arange(len(x))
    return r


def _quadratic_ab_loss(gt, other):
    """The sampling loss with M = diag(α, β), from explicit matrices over the 25×25 grid."""
    g = np.linspace(-0.2, 1.2, 25)
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)

    def phi(c, ax, th):
        R = np.stack([np.cos(th), -np.sin(th), np.sin(th), np.cos(th)], -1).reshape(-1, 2, 2)
        M = R @ (ax[:, :, None] * np.eye(2)) @ R.transpose(0, 2, 1)
        d = pts[None] - c[:, None]
        return np.einsum("npi,nij,npj->np", d, M, d)

    return ((phi(*other) - phi(*gt)) ** 2).sum(-1)


def test_runs_writes_its_files_and_ranks_pairs_as_an_independent_computation(tmp_path):
    out = tmp_path / "abl"
    argv = ["--data", str(tiny_linemod()), "--objects", str(DRILLER), "--epochs", "1"]
    argv += ["--forms", "ab", "inv_ab2", "--pairs", "400", "--out", str(out), "--no-progress"]
    res = main(argv)
    for f in ("results.json", "report.md", "gradients.png", "pairs.png"):
        assert (out / f).is_file(), f
    saved = json.loads((out / "results.json").read_text())
    assert saved["mean"] == res["mean"]
    assert set(saved["objects"]["obj_08"]) == {"ab", "inv_ab2"}
    assert saved["paper_order_worst_to_best"] == ["inv_ab2", "ab"]
    assert isinstance(saved["paper_order_holds"], bool)
    assert sorted(saved["order_worst_to_best"]) == ["ab", "inv_ab2"]
    report = (out / "report.md").read_text()
    assert "diag(α, β)" in report and "does" in report
    assert "test crops (one training seed)" in report
    # Intervals: the estimate is the units' own value, inside its interval; the difference
    # against the reference form ab is the difference of the two estimates.
    assert saved["reference_form"] == "ab" and saved["seeds"] == 1
    o = saved["objects"]["obj_08"]
    for f in ("ab", "inv_ab2"):
        iou = np.asarray(json.loads((out / "units" / f"obj_08_{f}.json").read_text())["test_iou"])
        for k, want in (("mean_iou", iou.mean()), ("frac_iou_gt_0.8", np.mean(iou > 0.8))):
            assert o[f][k]["lo"] <= o[f][k]["mean"] <= o[f][k]["hi"]
            assert o[f][k]["mean"] == pytest.approx(want)
    d = saved["difference"]["obj_08"]["inv_ab2-ab"]["mean_iou"]
    assert d["mean"] == pytest.approx(
        o["inv_ab2"]["mean_iou"]["mean"] - o["ab"]["mean_iou"]["mean"]
    )
    assert d["lo"] <= d["mean"] <= d["hi"]
    assert "diag(1/α², 1/β²) − diag(α, β)" in report
    # (b): every step of the run has finite, positive gradient norms.
    unit = json.loads((out / "units" / "obj_08_inv_ab2.json").read_text())
    steps = unit["epochs"] * unit["steps_per_epoch"]
    for k in ("step_loss", "step_grad_norm", "step_out_grad_norm"):
        v = np.asarray(unit[k])
        assert v.shape == (steps,) and np.all(np.isfinite(v)) and np.all(v > 0), k
    assert saved["gradients"]["inv_ab2"]["out_grad_max"] == pytest.approx(
        max(unit["step_out_grad_norm"])
    )

    # (c) against an independent computation: polygon IoU, the loss from explicit matrices,
    # Spearman as the correlation of ranks.
    gt, other, kind = crop_ellipse_pairs(np.random.default_rng([0, 7]), 400)
    iou = polygon_iou(gt, other)
    loss = _quadratic_ab_loss(gt, other)
    for name, sel in (("all", slice(None)), ("near", kind == "near")):
        want = np.corrcoef(_ranks(loss[sel]), _ranks(iou[sel]))[0, 1]
        assert saved["pairs"]["spearman"]["ab"][name] == pytest.approx(want, abs=5e-3), name
    assert saved["pairs"]["spearman"]["ab"]["all"] < 0  # a larger loss, a smaller IoU

    # Resumable: nothing retrains, same numbers.
    assert main(argv)["objects"] == res["objects"]


def test_bad_arguments_name_the_argument(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--forms", "ab", "sdf", "--out", str(tmp_path)])
    assert "--forms" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--pairs", "3", "--out", str(tmp_path)])
    assert "--pairs" in capsys.readouterr().err
