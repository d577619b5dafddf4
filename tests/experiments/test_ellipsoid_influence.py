"""Smoke test of ``experiments.ellipsoid_influence`` on a tiny synthetic object."""

import json

import numpy as np
import pytest

from experiments import ellipsoid_influence as ei
from jaxell.geometry import Ellipsoid, ellipse_from_box, ellipse_iou
from jaxell.pipeline import ELLIPSOID_VARIANTS


def test_tiny_run(tmp_path):
    out = tmp_path / "out"
    args = ["--synthetic-data", str(tmp_path / "lm"), "--out", str(out), "--images", "40"]
    args += ["--epochs", "1"]
    r = ei.main(args)
    for name in ("results.json", "report.md", "position_error.png", "crops.png"):
        assert (out / name).is_file()
    assert json.loads((out / "results.json").read_text())["spread"] == r["spread"]
    assert list(r["variants"]) == list(ELLIPSOID_VARIANTS)
    axes = [np.array(v["ellipsoid"]["axes"]) for v in r["variants"].values()]
    np.testing.assert_allclose(axes[1] / axes[0], [1.2, 0.8, 1.0])
    # The inscribed baseline's IoU equals the IoU computed directly against each ellipsoid.
    from jaxell.data import BopDataset, object_views
    from jaxell.pipeline import project_labels, split_frames

    frames = object_views(BopDataset(tmp_path / "lm", "test"), r["obj_id"])[:40]
    test_f = [frames[i] for i in split_frames(len(frames), 0)[1]]
    ins = ellipse_from_box(np.stack([f.box for f in test_f]))
    for v in r["variants"].values():
        q = Ellipsoid(*(np.asarray(v["ellipsoid"][k]) for k in ("center", "axes", "rotation")))
        iou = np.asarray(ellipse_iou(ins, project_labels(q, test_f)[0]))
        got = v["metrics"]["inscribed"]["mean_iou"]
        assert got["mean"] == pytest.approx(float(iou.mean()), abs=1e-5)
        for m in ("predicted", "inscribed"):
            for k, d in v["metrics"][m].items():
                if d["mean"] is not None:
                    assert d["lo"] <= d["mean"] <= d["hi"], (m, k)
    # Paired differences against the reconstructed ellipsoid: estimates subtract.
    assert set(r["difference"]) == {"scaled-reconstructed", "scaled+rotated-reconstructed"}
    for pair, diff in r["difference"].items():
        a, b = (r["variants"][x]["metrics"]["predicted"] for x in pair.rsplit("-", 1))
        for k, d in diff.items():
            if d is not None:
                assert d["mean"] == pytest.approx(a[k]["mean"] - b[k]["mean"]), (pair, k)
                assert d["lo"] <= d["mean"] <= d["hi"]
    report = (out / "report.md").read_text()
    assert "test frames (one training seed)" in report and "scaled − reconstructed" in report
    # Resuming reuses every variant.
    assert ei.main(args)["variants"] == r["variants"]


def test_bad_arguments(tmp_path):
    with pytest.raises(SystemExit, match="--scale-pct"):
        ei.main(["--scale-pct", "120", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--seeds"):
        ei.main(["--seeds", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--object"):
        ei.main(["--object", "teapot", "--out", str(tmp_path), "--data", str(tmp_path)])
