"""jaxell.pipeline.positions: the position experiments' shared procedure, against known answers
(NumPy's statistics of the per-frame values, hand-made cases)."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from jaxell.data import CalibratedImage, ObjectView
from jaxell.geometry import Ellipsoid, ellipse_from_box, look_at, project_ellipsoid
from jaxell.metrics import POSITION_METRICS, PositionResult, difference_table, summarise_positions
from jaxell.pipeline import (
    ELLIPSOID_VARIANTS,
    PositionObject,
    averaged,
    cached_entry,
    deformed,
    ellipsoid_from_json,
    ellipsoid_json,
    interval_table,
    joined_results,
    markdown_intervals,
    method_intervals,
    position_frames_json,
    position_intervals,
    project_labels,
    replicate_difference,
    seed_runs,
    summarise_objects,
    train_seeds,
    training_seeds,
    verdict_line,
    with_ellipsoid,
)
from jaxell.pipeline import positions as positions_module

K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])


def _result(rng, n, fail=()):
    """A ``PositionResult (n,)`` with errors on the scale of the paper's tables; frames in
    ``fail`` have no position (infinite errors)."""
    pe, p2 = rng.uniform(0.0, 0.2, n), rng.uniform(0.0, 25.0, n)
    ad, iou = rng.uniform(0.0, 0.03, n), rng.uniform(0.5, 1.0, n)
    valid = np.ones(n, bool)
    valid[list(fail)] = False
    pe[~valid], p2[~valid], ad[~valid] = np.inf, np.inf, np.inf
    return PositionResult(pe, p2, ad, iou, valid)


def test_training_seeds_and_their_run_names():
    assert training_seeds(3, 3) == [3, 4, 5] and training_seeds(0, 1) == [0]
    assert seed_runs("cat", [3, 4, 5]) == ["cat", "cat-seed4", "cat-seed5"]


def test_cached_entry_matches_settings_as_json_stores_them(tmp_path):
    path = tmp_path / "obj.json"
    assert cached_entry(path, {"version": 1}) is None  # no file
    entry = {"version": 2, "settings": {"blur": [0.5, 1.5], "seeds": [0, 1]}, "x": 1.0}
    path.write_text(json.dumps(entry))
    # A tuple is what a TrainConfig holds, a list what JSON gives back: the same setting.
    assert cached_entry(path, {"version": 2, "settings": {"blur": (0.5, 1.5), "seeds": [0, 1]}})
    assert cached_entry(path, {"version": 3}) is None
    assert (
        cached_entry(path, {"version": 2, "settings": {"blur": (0.5, 2.0), "seeds": [0, 1]}})
        is None
    )
    assert cached_entry(path, {}) == entry


def test_position_intervals_estimate_the_table_entries(rng):
    """Two seeds × 9 frames: the estimates are NumPy's mean / median over all 18 values, the
    same as ``summarise_positions``; an infinite error counts as a failure."""
    runs = [_result(rng, 9, fail=(2,)), _result(rng, 9, fail=(2, 5))]
    r, S = joined_results(runs)
    assert S == 2
    for f in ("position_error", "proj_2d", "add", "iou", "valid"):
        np.testing.assert_array_equal(getattr(r, f), np.concatenate([getattr(x, f) for x in runs]))
    got = position_intervals(r, S, 0.1, seed=3, metrics=(*POSITION_METRICS, "p1e_solved"))
    assert list(got) == [*POSITION_METRICS, "p1e_solved"]
    table = summarise_positions(r, 0.1)
    for k in POSITION_METRICS:
        iv, rep = got[k]
        assert iv["mean"] == pytest.approx(table[k], abs=1e-15)
        assert iv["lo"] <= iv["mean"] <= iv["hi"] and rep.shape == (2000,)
    assert got["median_position_error_m"][0]["mean"] == np.median(r.position_error)
    assert got["mean_iou"][0]["mean"] == pytest.approx(np.mean(r.iou))
    assert got["proj_5"][0]["mean"] == pytest.approx(np.mean(r.proj_2d < 5))
    assert got["p1e_solved"][0]["mean"] == pytest.approx(15 / 18)
    # Every frame solved: the fraction and its interval are exactly 1.
    whole = position_intervals(*joined_results([_result(rng, 9)]), 0.1, 0, ("p1e_solved",))
    assert whole["p1e_solved"][0] == {"mean": 1.0, "lo": 1.0, "hi": 1.0}


def test_method_intervals_read_the_stored_runs(rng):
    runs = [_result(rng, 6, fail=(1,)), _result(rng, 6)]
    frames = {"p": [position_frames_json(r) for r in runs], "i": [position_frames_json(runs[0])]}
    stored = json.loads(json.dumps(frames, allow_nan=False))
    got = method_intervals(stored, 0.1, seed=0)
    assert list(got) == ["p", "i"] and list(got["p"]) == list(POSITION_METRICS)
    pe = np.concatenate([r.position_error for r in runs])
    assert got["p"]["median_position_error_m"][0]["mean"] == np.median(pe)
    assert got["i"]["mean_iou"][0]["mean"] == pytest.approx(np.mean(runs[0].iou))


def test_differences_are_paired_on_the_same_frames(rng):
    """A method better by exactly 0.1 IoU on every frame: the paired difference is 0.1 with an
    interval of width ~0, though each method's own interval is wide."""
    a = _result(rng, 40)
    b = PositionResult(a.position_error, a.proj_2d, a.add, a.iou + 0.1, a.valid)
    ga, gb = (position_intervals(x, 1, 0.1, seed=5) for x in (a, b))
    iv, rep = replicate_difference(gb["mean_iou"], ga["mean_iou"])
    assert iv["mean"] == pytest.approx(0.1) and iv["hi"] - iv["lo"] < 1e-12
    assert ga["mean_iou"][0]["hi"] - ga["mean_iou"][0]["lo"] > 0.02
    np.testing.assert_allclose(rep, 0.1, atol=1e-12)
    same = difference_table(ga, ga)
    assert same["add_10"] == {"mean": 0.0, "lo": 0.0, "hi": 0.0}
    assert difference_table(gb, ga)["mean_iou"]["mean"] == pytest.approx(0.1)


def test_infinite_medians_are_none_in_strict_json(rng):
    """P1E failed on every frame: the median error is infinite, its interval None-bounded,
    and the difference of two such medians has no interval."""
    dead = position_intervals(_result(rng, 5, fail=range(5)), 1, 0.1, seed=0)
    row = interval_table(dead)
    assert row["median_position_error_m"] == {"mean": None, "lo": None, "hi": None}
    assert row["proj_5"] == {"mean": 0.0, "lo": 0.0, "hi": 0.0}
    assert difference_table(dead, dead)["median_position_error_m"] is None


def test_averaged_and_summarise_objects_over_objects(rng):
    """The mean over objects is the mean of the objects' estimates; with one object, it is that
    object; differences are those of the estimates."""
    per = {}
    for n, seed in (("duck", 1), ("cat", 2)):
        frames = {m: [position_frames_json(_result(rng, 8))] for m in ("predicted", "inscribed")}
        per[n] = method_intervals(frames, 0.1, seed)
    s = summarise_objects(per, "predicted", "inscribed")
    assert list(s) == ["objects", "mean", "difference"]
    assert list(s["difference"]) == ["duck", "cat", "mean"]
    for m in ("predicted", "inscribed"):
        for k in POSITION_METRICS:
            want = np.mean([per[n][m][k][0]["mean"] for n in per])
            assert s["mean"][m][k]["mean"] == pytest.approx(want)
    for n in ("duck", "cat"):
        d = s["difference"][n]["mean_iou"]
        want = (
            per[n]["predicted"]["mean_iou"][0]["mean"] - per[n]["inscribed"]["mean_iou"][0]["mean"]
        )
        assert d["mean"] == pytest.approx(want) and d["lo"] <= d["mean"] <= d["hi"]
    mean_diff = np.mean([s["difference"][n]["add_10"]["mean"] for n in ("duck", "cat")])
    assert s["difference"]["mean"]["add_10"]["mean"] == pytest.approx(mean_diff)
    one = summarise_objects({"duck": per["duck"]}, "predicted", "inscribed")
    assert one["mean"] == one["objects"]["duck"]
    assert one["difference"]["mean"] == one["difference"]["duck"]
    # Constant values: the averaged interval is the average, exactly.
    const = [({"mean": v, "lo": v, "hi": v}, np.full(2000, v)) for v in (0.25, 0.75)]
    assert averaged(const)[0] == {"mean": 0.5, "lo": 0.5, "hi": 0.5}


def test_report_cells_tables_and_verdicts():
    from jaxell.metrics import interval_text

    assert interval_text({"mean": 0.87041, "lo": None, "hi": 0.9}) == "0.870 [∞, 0.900]"
    assert interval_text({"mean": 1.5, "lo": 1.25, "hi": float("inf")}, ".2f") == "1.50 [1.25, ∞]"
    assert interval_text(None) == "–" and interval_text(None, missing="—") == "—"
    rows = {"duck": {"add_10": {"mean": 0.5, "lo": 0.25, "hi": 0.75}}}
    assert markdown_intervals(rows, "object", ["add_10"]) == (
        "| object | add_10 |\n|---|---|\n| duck | 0.500 [0.250, 0.750] |"
    )
    diff = {"add_10": {"mean": 0.1, "lo": 0.05, "hi": 0.15},
            "median_position_error_m": {"mean": 0.01, "lo": -0.01, "hi": 0.02}}  # fmt: skip
    compared = [("add_10", "ADD-10 %", True), ("median_position_error_m", "median", False)]
    assert verdict_line("duck", diff, compared, "predicted", "inscribed") == (
        "- **duck**: ADD-10 % +0.100 [+0.050, +0.150]: predicted better; "
        "median +0.010 [-0.010, +0.020]: tie (within noise)."
    )


def test_deformed_ellipsoids():
    R = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    R = R * np.sign(np.linalg.det(R))
    q = Ellipsoid(np.array([0.1, 0.0, 0.2]), np.array([0.05, 0.04, 0.03]), R)
    assert ELLIPSOID_VARIANTS == ("reconstructed", "scaled", "scaled+rotated")
    same = deformed(q, "reconstructed", 20, 10)
    np.testing.assert_array_equal(same.axes, q.axes)
    s = deformed(q, "scaled", 20, 10)
    np.testing.assert_allclose(s.axes / q.axes, [1.2, 0.8, 1.0])
    np.testing.assert_allclose(s.rotation, R)
    t = deformed(q, "scaled+rotated", 20, 10)
    np.testing.assert_allclose(t.axes / q.axes, [0.8, 1.2, 1.0])
    turn = t.rotation @ R.T
    np.testing.assert_allclose(turn @ turn.T, np.eye(3), atol=1e-12)
    angle = np.degrees(np.arccos((np.trace(turn) - 1) / 2))
    assert angle == pytest.approx(10.0)
    # About the diagonal of the axes: it is left where it was.
    axis = R.sum(axis=1)
    np.testing.assert_allclose(turn @ axis, axis, atol=1e-12)
    np.testing.assert_allclose(t.center, q.center)
    with pytest.raises(ValueError, match="variant"):
        deformed(q, "bent", 20, 10)
    back = ellipsoid_from_json(json.loads(json.dumps(ellipsoid_json(t))))
    for f in ("center", "axes", "rotation"):
        np.testing.assert_array_equal(getattr(back, f), getattr(t, f))


def _views(eyes):
    out = []
    for i, eye in enumerate(eyes):
        R, t = look_at(np.asarray(eye, float), np.zeros(3))
        camera = CalibratedImage(f"v{i}.png", K, R, t, 640, 480, Path("unused.png"))
        out.append(ObjectView(camera, 1, 1, np.array([300.0, 220, 340, 260]) + i, 1.0))
    return out


def _object(rng):
    q = Ellipsoid.create(np.zeros(3), np.array([0.1, 0.05, 0.04]), np.eye(3))
    eyes = rng.normal(size=(6, 3))
    eyes = eyes / np.linalg.norm(eyes, axis=1, keepdims=True) * 0.8
    views = _views(eyes)
    labels, ok = project_labels(q, views)
    assert ok.all()
    R = np.stack([v.R for v in views])
    pts = rng.normal(size=(30, 3)) * 0.05
    return PositionObject(7, 0, q, views[:3], labels[:3], views, labels, R, pts, 0.2)


def test_position_object_scores_its_test_views(rng):
    """Exact labels and orientations: P1E finds every camera; the inscribed baseline is the
    ellipse of each box; ``intervals`` are those of the per-frame errors."""
    o = _object(rng)
    np.testing.assert_array_equal(o.boxes, np.stack([v.box for v in o.test]))
    ins = ellipse_from_box(o.boxes)
    np.testing.assert_allclose(o.inscribed.axes, ins.axes)
    r = o.positions(o.test_labels)
    assert r.valid.all()
    np.testing.assert_allclose(r.position_error, 0, atol=1e-7)
    (stored,) = o.frames([o.test_labels])
    assert stored["position_error_m"] == pytest.approx(list(r.position_error))
    got = o.intervals([o.test_labels, o.test_labels], ("add_10", "p1e_solved"))
    assert got["add_10"][0] == {"mean": 1.0, "lo": 1.0, "hi": 1.0}
    assert got["p1e_solved"][0]["mean"] == 1.0


def test_with_ellipsoid_relabels_every_view_or_refuses(rng):
    o = _object(rng)
    q = Ellipsoid.create(np.array([0.01, 0, 0]), np.array([0.12, 0.05, 0.03]), np.eye(3))
    o2 = with_ellipsoid(o, q)
    assert o2.test is o.test and o2.R_noisy is o.R_noisy and o2.ellipsoid is q
    P = np.stack([np.asarray(K @ np.concatenate([v.R, v.t[:, None]], 1)) for v in o.test])
    for i in range(len(o.test)):
        want, _ = project_ellipsoid(q, P[i])
        np.testing.assert_allclose(o2.test_labels[i].center, want.center, atol=1e-9)
    huge = Ellipsoid.create(np.zeros(3), np.full(3, 5.0), np.eye(3))  # the cameras are inside
    with pytest.raises(ValueError, match="in front of every camera"):
        with_ellipsoid(o, huge)


def test_train_seeds_names_the_runs_and_reuses_a_folder(tmp_path, monkeypatch):
    """The first seed's run is ``<name>``, the others ``<name>-seed<s>``; a run already in
    ``reuse`` is loaded, not trained."""
    trained = []

    def fake_train(views, labels, cfg, run_dir, *, seed, progress):
        trained.append((cfg.seed, Path(run_dir), seed))
        return SimpleNamespace(network=f"net{cfg.seed}", result=SimpleNamespace(best_iou=0.5),
                               pending=None)  # fmt: skip

    monkeypatch.setattr(positions_module, "train_object", fake_train)
    monkeypatch.setattr("jaxell.nn.predict.load_network", lambda path: f"loaded {path}")
    reuse = tmp_path / "reuse"
    (reuse / "cat" / "best").mkdir(parents=True)
    (reuse / "cat" / "best" / "train.json").write_text("{}")
    configs = [SimpleNamespace(seed=s) for s in (4, 5)]
    nets = train_seeds([], None, configs, tmp_path / "runs", "cat", seed=9, reuse=reuse)
    assert nets[0].network == f"loaded {reuse / 'cat' / 'best'}" and nets[0].best_iou is None
    assert nets[0].checkpoint == reuse / "cat" / "best"
    assert trained == [(5, tmp_path / "runs" / "cat-seed5", 9)]
    assert nets[1].network == "net5" and nets[1].best_iou == 0.5
    assert nets[1].checkpoint == tmp_path / "runs" / "cat-seed5" / "best"
    trained.clear()
    train_seeds([], None, configs, tmp_path / "runs", "cat", seed=9)
    assert [t[1].name for t in trained] == ["cat", "cat-seed5"]


def test_settings_key_keeps_what_results_depend_on(tmp_path):
    """Every argument but where the output goes, progress bars and the processes of a run;
    paths absolute (a relative and an absolute spelling of one folder are one key); an entry
    cached under one dataset is not reused for another (``cached_entry``)."""
    import argparse
    import os

    from jaxell.pipeline import NOT_SETTINGS, cached_entry, settings_key

    args = argparse.Namespace(data=Path("d"), images=40, split="test", out=Path("o"),
                              no_progress=True, coordinator=None, num_processes=None,
                              process_id=None, objects=["cat"])  # fmt: skip
    key = settings_key(args, ignore=("objects",))
    assert set(key) == {"data", "images", "split"} and not set(key) & NOT_SETTINGS
    assert key["data"] == os.path.join(os.getcwd(), "d")
    same = argparse.Namespace(**{**vars(args), "data": Path.cwd() / "d", "out": Path("x")})
    assert settings_key(same, ignore=("objects",)) == key
    path = tmp_path / "e.json"
    path.write_text(json.dumps({"args": key, "x": 1}))
    assert cached_entry(path, {"args": key}) == {"args": key, "x": 1}
    for change in ({"images": 400}, {"data": Path("elsewhere")}, {"split": "val"}):
        other = argparse.Namespace(**{**vars(args), **change})
        assert cached_entry(path, {"args": settings_key(other, ignore=("objects",))}) is None
