"""Smoke test of ``python -m experiments.loss_comparison`` on a tiny synthetic dataset."""

import json

import numpy as np
import pytest

from experiments import _regressor as reg
from experiments.loss_comparison import main
from tests.experiments._tiny import DRILLER, tiny_linemod

KEYS = ("center", "axes", "angle")


@pytest.fixture
def tiny_root():
    return tiny_linemod()


def test_runs_writes_its_files_and_scores_as_the_image_pipeline(tiny_root, tmp_path):
    from jaxell.geometry import Ellipse, ellipse_iou
    from jaxell.nn.predict import load_network, predict_ellipses

    out = tmp_path / "lc"
    argv = ["--data", str(tiny_root), "--objects", str(DRILLER), "--epochs", "1", "--out", str(out)]
    argv += ["--seeds", "2"]
    res = main(argv + ["--no-progress"])
    for f in ("results.json", "report.md", "iou.png"):
        assert (out / f).is_file(), f
    saved = json.loads((out / "results.json").read_text())
    assert saved["mean"] == res["mean"] and saved["epochs"] == 1
    assert set(saved["objects"]) == {"obj_08"}
    # Intervals over 2 training seeds × 20 test crops: the estimate is the value over all of
    # them (recomputed from the units), inside its interval; the difference is paired.
    for loss, tag in (("multibin", "obj_08_multibin8"), ("sampling", "obj_08_sampling")):
        m = saved["objects"]["obj_08"][loss]
        iou = [json.loads((out / "units" / f"{t}.json").read_text())["test_iou"]
               for t in (tag, f"{tag}-seed1")]  # fmt: skip
        assert np.shape(iou) == (2, 20) and m["test_n"] == 20 and len(m["best_val_iou"]) == 2
        for k, want in (
            ("mean_iou", np.mean(iou)),
            ("frac_iou_gt_0.8", np.mean(np.array(iou) > 0.8)),
        ):
            assert 0 <= m[k]["lo"] <= m[k]["mean"] <= m[k]["hi"] <= 1
            assert m[k]["mean"] == pytest.approx(want)
            assert saved["mean"][loss][k]["mean"] == pytest.approx(want)  # one object
    for k in ("mean_iou", "frac_iou_gt_0.8"):
        d = saved["difference"]["obj_08"]["sampling-multibin"][k]
        o = saved["objects"]["obj_08"]
        assert d["mean"] == pytest.approx(o["sampling"][k]["mean"] - o["multibin"][k]["mean"])
        assert d["lo"] <= d["mean"] <= d["hi"]
    report = (out / "report.md").read_text()
    assert "| obj_08 |" in report and "training seeds × test crops" in report
    assert "sampling − multi-bin" in report and (
        "tie (within noise)" in report or " better" in report
    )

    # Independent truth: the best multi-bin checkpoint's ellipses predicted from the whole test
    # images (jaxell.nn.predict, image pixels) have the IoUs the experiment scored on crops.
    obj = reg.object_data(tiny_root, "test", DRILLER, "obj_08", 0)
    unit = json.loads((out / "units" / "obj_08_multibin8.json").read_text())
    net = load_network(out / "runs" / "obj_08_multibin8" / "best")
    pred = [
        predict_ellipses(im, box[None], net)
        for im, box in zip(obj.test.images, obj.test.boxes, strict=True)
    ]
    lab = obj.test.ellipses
    ious = ellipse_iou(
        Ellipse.create(*(np.stack([getattr(p, k)[0, 0] for p in pred]) for k in KEYS)),
        Ellipse.create(lab.center, lab.axes, lab.angle),
    )
    np.testing.assert_allclose(unit["test_iou"], np.asarray(ious), atol=2e-3)

    # Resumable: a second call reuses every unit (nothing retrains) and gives the same table.
    again = main(argv + ["--no-progress"])
    assert again["objects"] == res["objects"]


def test_bad_arguments_name_the_argument(tmp_path, capsys):
    for argv, name in (
        (["--epochs", "0"], "--epochs"),
        (["--data", str(tmp_path)], "--data"),
        (["--bins", "1"], "--bins"),
        (["--images", "5"], "--images"),
        (["--seeds", "0"], "--seeds"),
    ):
        with pytest.raises(SystemExit):
            main(argv + ["--out", str(tmp_path / "o")])
        assert name in capsys.readouterr().err, argv


def test_describe_says_the_schedule_the_run_uses():
    """The report's training sentence names the decay the run has (cosine or halvings) and
    batch-norm, from the config's own fields."""
    from jaxell.nn.model import PRESETS
    from jaxell.nn.train import TrainConfig

    cosine = TrainConfig(model=PRESETS["cpu"], epochs=60, lr=1e-3, lr_decay="cosine")
    text = reg.describe(cosine)
    assert "on a cosine decay to 0" in text and "halved" not in text
    assert ("with batch-norm" in text) == (PRESETS["cpu"].conv_norm == "batch")
    halved = TrainConfig(model=PRESETS["paper"], epochs=100, lr_halve_at=(60, 90))
    assert "halved after epochs 60, 90" in reg.describe(halved)
    assert ("with batch-norm" in reg.describe(halved)) == (PRESETS["paper"].conv_norm == "batch")
