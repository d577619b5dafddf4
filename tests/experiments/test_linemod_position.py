"""experiments.linemod_position end to end on a tiny synthetic dataset."""

import json

import numpy as np

from experiments import linemod_position
from jaxell.metrics import POSITION_METRICS


def test_linemod_position_tiny_run_and_resume(tmp_path):
    out = tmp_path / "out"
    data = str(tmp_path / "data")
    argv = ["--objects", "duck", "--images", "24", "--epochs", "2", "--batch-size", "4",
            "--noise-deg", "0", "--out", str(out), "--synthetic-root", data]  # fmt: skip
    res = linemod_position.main(argv)
    on_disk = json.loads((out / "results.json").read_text())
    assert set(on_disk) >= {"objects", "mean", "seconds"}
    assert set(on_disk["objects"]) == {"duck"}
    for method in linemod_position.METHODS:
        m = on_disk["objects"]["duck"][method]
        assert set(m) == set(POSITION_METRICS)
        for k in POSITION_METRICS:
            if k != "median_position_error_m":
                assert 0.0 <= m[k] <= 1.0, (method, k, m[k])
    # Without orientation noise, P1E on the projected ellipsoid is exact: an independent check
    # of the whole chain (reconstruction, labels, P1E, metrics).
    oracle = on_disk["objects"]["duck"]["projected"]
    assert oracle["median_position_error_m"] < 1e-4
    assert oracle["proj_5"] == 1.0 and oracle["add_10"] == 1.0
    assert oracle["mean_iou"] > 0.999
    # The inscribed ellipse differs from the projected ellipsoid.
    assert on_disk["objects"]["duck"]["inscribed"]["mean_iou"] < 0.99
    for name in ("report.md", "position_error.png", "crops_duck.png"):
        assert (out / name).stat().st_size > 0
    # Resume: the finished object is reused, the results are the same.
    again = linemod_position.main(argv)
    assert again["objects"] == res["objects"]
    assert np.isfinite(res["seconds"])
