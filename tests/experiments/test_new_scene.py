"""Smoke test of ``experiments.new_scene`` on a tiny room with the renderer's cameras (SfM
itself is tested in tests/data/test_colmap.py, its cache in tests/pipeline/test_deploy.py, the
alignment in tests/geometry/test_transforms.py and tests/pipeline/test_alignment.py, the
headline numbers in tests/pipeline/test_truth_frame.py)."""

import json

import numpy as np
import pytest

from experiments import new_scene


def test_tiny_room_with_true_cameras(tmp_path):
    out = tmp_path / "out"
    args = [
        "--data",
        str(tmp_path / "room"),
        "--out",
        str(out),
        "--images",
        "12",
        "--min-spread",
        "2",
    ]  # 9 training views span ~27° of the loop: little spread
    # No training (its compilation alone takes ~30 s here; the default run covers it).
    args += ["--scale", "0.5", "--cameras", "truth", "--no-train"]
    r = new_scene.main(args)
    for name in ("results.json", "report.md", "position_error.png", "localisation.png"):
        assert (out / name).is_file()
    assert json.loads((out / "results.json").read_text())["sfm"] == r["sfm"]
    assert r["train_images"] == 9 and r["test_images"] == 3
    # True cameras: the alignment is the identity and every ellipsoid matches the truth-frame
    # reconstruction exactly.
    s = r["sfm"]
    assert s["registration_rate"] == 1.0
    assert s["scale_sfm_to_m"] == pytest.approx(1.0, abs=1e-9)
    assert s["centre_residual_max_m"] < 1e-9
    assert r["reconstruction"]
    for e in r["reconstruction"].values():
        assert e["centre_error_m"] < 1e-6 and e["axis_error_m"] < 1e-6
        assert e["test_views"] == 0 or e["projection_iou_mean"] > 1 - 1e-6
    # Three boxes per modelled object, and every box is the renderer's visible box.
    per_obj = {}
    for b in r["annotations"]:
        per_obj.setdefault(b["object_id"], []).append(b)
    assert set(map(int, r["reconstruction"])) == set(per_obj)
    assert all(len(v) == 3 for v in per_obj.values())
    loc = r["localisation"]
    assert set(loc) == {"inscribed"}
    for m in loc.values():
        w = m["within_20cm_20deg"]
        assert m["images"] == 3 and 0 <= w["lo"] <= w["mean"] <= w["hi"] <= 1
    assert r["difference"] is None  # no predicted ellipses without training
    rows = json.loads((out / "localisation.json").read_text())["inscribed"]
    errs = [row["position_error_m"] for row in rows if row["ok"]]
    med = loc["inscribed"]["median_position_error_m"]
    want = np.median(errs + [np.inf] * (3 - len(errs)))
    assert med["mean"] == pytest.approx(want) if np.isfinite(want) else med["mean"] is None
    if med["mean"] is not None and med["hi"] is not None:
        assert med["lo"] <= med["mean"] <= med["hi"]
    assert "test frames" in (out / "report.md").read_text()
    # Resuming reuses the cached localisation and gives the same numbers (to the last bits:
    # the cached detections' ellipses come back through JSON).
    again = new_scene.main(args)["localisation"]

    def flat(d, p=""):
        if isinstance(d, dict):
            return {k: v for key, x in d.items() for k, v in flat(x, f"{p}.{key}").items()}
        return {p: d}

    a, b = flat(again), flat(loc)
    assert a.keys() == b.keys()
    for k, v in b.items():
        assert a[k] == (pytest.approx(v, rel=1e-12) if isinstance(v, float) else v), k


def test_bad_arguments(tmp_path):
    with pytest.raises(SystemExit, match="--images"):
        new_scene.main(["--images", "3", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--test-every"):
        new_scene.main(["--test-every", "1", "--out", str(tmp_path)])
