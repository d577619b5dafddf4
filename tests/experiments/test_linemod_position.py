"""experiments.linemod_position end to end on a tiny synthetic dataset."""

import json

import numpy as np

from experiments import linemod_position
from jaxell.metrics import POSITION_METRICS


def test_linemod_position_tiny_run_and_resume(tmp_path):
    out = tmp_path / "out"
    data = str(tmp_path / "data")
    argv = ["--objects", "duck", "--images", "24", "--epochs", "2", "--batch-size", "4",
            "--noise-deg", "0", "--out", str(out), "--synthetic-root", data, "--seeds", "2",
            "--tta", "2"]  # fmt: skip
    res = linemod_position.main(argv)
    on_disk = json.loads((out / "results.json").read_text())
    assert set(on_disk) >= {"objects", "mean", "difference", "seconds", "seeds", "views"}
    assert set(on_disk["objects"]) == {"duck"} and on_disk["seeds"] == 2
    for method in linemod_position.METHODS:
        m = on_disk["objects"]["duck"][method]
        assert set(m) == set(POSITION_METRICS)
        for k in POSITION_METRICS:
            v = m[k]
            assert v["lo"] <= v["mean"] <= v["hi"], (method, k, v)
            if k != "median_position_error_m":
                assert 0.0 <= v["lo"] and v["hi"] <= 1.0, (method, k, v)
        # One object: the mean over objects is that object.
        assert on_disk["mean"][method] == m
    # Without orientation noise, P1E on the projected ellipsoid is exact: an independent check
    # of the whole chain (reconstruction, labels, P1E, metrics) and of the intervals.
    oracle = on_disk["objects"]["duck"]["projected"]
    assert oracle["median_position_error_m"]["hi"] < 1e-4
    assert oracle["proj_5"] == oracle["add_10"] == {"mean": 1.0, "lo": 1.0, "hi": 1.0}
    assert oracle["mean_iou"]["lo"] > 0.999
    # The inscribed ellipse differs from the projected ellipsoid.
    assert on_disk["objects"]["duck"]["inscribed"]["mean_iou"]["hi"] < 0.99
    # Two seeds of per-frame predictions were kept; the difference is predicted − inscribed.
    entry = json.loads((out / "objects" / "duck.json").read_text())
    assert len(entry["frames"]["predicted"]) == 2 and len(entry["frames"]["inscribed"]) == 1
    d = on_disk["difference"]["duck"]["mean_iou"]
    m_iou = on_disk["objects"]["duck"]["predicted"]["mean_iou"]["mean"]
    want = m_iou - on_disk["objects"]["duck"]["inscribed"]["mean_iou"]["mean"]
    assert abs(d["mean"] - want) < 1e-12 and d["lo"] <= d["mean"] <= d["hi"]
    report = (out / "report.md").read_text()
    assert "**duck**" in report and ("tie (within noise)" in report or "better" in report)
    # The paper's published duck (its LINEMOD tables: ADD-10 % 66.82, proj-5 px 100.0) beside
    # this run's predicted duck.
    paper = on_disk["paper"]
    assert (
        paper["objects"] == {"duck": {"add_10": 0.6682, "proj_5": 1.0}} == {"duck": paper["mean"]}
    )
    # One object: our side is that object's predicted metrics with their intervals.
    ours = on_disk["objects"]["duck"]["predicted"]
    assert paper["ours"] == {k: ours[k] for k in ("add_10", "proj_5")}
    # The paper's mean over its twelve objects: 84.18 % ADD-10, 99.42 % proj-5.
    assert abs(paper["all_objects"]["add_10"] - 0.841792) < 1e-6
    assert abs(paper["all_objects"]["proj_5"] - 0.994242) < 1e-6
    assert "ADD-10 % 0.668 (duck 0.668), proj-5 px 1.000 (over all its 12 objects: 0.842" in report
    for name in ("report.md", "position_error.png", "crops_duck.png"):
        assert (out / name).stat().st_size > 0
    # Resume: the finished object is reused, the results are the same.
    again = linemod_position.main(argv)
    assert again["objects"] == res["objects"]
    assert np.isfinite(res["seconds"])


def test_paper_comparison_keeps_the_objects_the_paper_reports():
    # cup and bowl are not in the paper's LINEMOD tables; ape (ADD-10 % 70.51, proj-5 100) and
    # cat (76.04, 100) are. Our side: the two objects' estimates and replicates averaged.
    from jaxell.metrics import with_interval

    def row(add, proj):
        hits = lambda p: with_interval(np.arange(100) < 100 * p)
        return {"predicted": {"add_10": hits(add), "proj_5": hits(proj)}}

    got = linemod_position.paper_comparison(
        {"ape": row(0.5, 0.9), "cup": row(1.0, 1.0), "cat": row(0.7, 1.0)}
    )
    assert got["objects"] == {"ape": {"add_10": 0.7051, "proj_5": 1.0},
                              "cat": {"add_10": 0.7604, "proj_5": 1.0}}  # fmt: skip
    assert got["mean"] == {"add_10": (0.7051 + 0.7604) / 2, "proj_5": 1.0}
    ours = got["ours"]
    assert abs(ours["add_10"]["mean"] - 0.6) < 1e-12 and abs(ours["proj_5"]["mean"] - 0.95) < 1e-12
    assert ours["add_10"]["lo"] < 0.6 < ours["add_10"]["hi"]
    assert linemod_position.paper_comparison({"bowl": row(0.5, 0.9)}) is None
