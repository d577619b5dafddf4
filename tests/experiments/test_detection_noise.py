"""Smoke test of ``experiments.detection_noise`` on a tiny synthetic LINEMOD-like object."""

import json

import numpy as np
import pytest

from experiments import detection_noise
from jaxell.geometry import Ellipsoid, ellipse_from_box, ellipse_iou, project_ellipsoid
from jaxell.pipeline import perturb_boxes


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("detection_noise")
    argv = [
        "--synth", str(tmp / "lm"), "--objects", "cat", "--images", "16", "--scale", "0.5",
        "--epochs", "1", "--batch-size", "2", "--noise", "0", "8", "--out", str(tmp / "out"),
    ]  # fmt: skip
    return tmp, detection_noise.main(argv)


def test_files_and_schema(run):
    tmp, res = run
    for name in ("results.json", "report.md", "noise.png", "objects/cat.json"):
        assert (tmp / "out" / name).is_file(), name
    levels = res["objects"]["cat"]["levels"]
    assert [lv["half_range_px"] for lv in levels] == [0.0, 8.0]
    assert levels[0]["mean_box_shift_px"] == 0.0
    assert 0.0 < levels[1]["mean_box_shift_px"] <= 8.0
    keys = {*detection_noise.METRICS, "p1e_solved"}
    for lv in levels:
        for m in detection_noise.METHODS:
            assert set(lv[m]) == keys
            assert 0.0 <= lv[m]["add_10"]["lo"] <= lv[m]["add_10"]["mean"] <= lv[m]["add_10"]["hi"]
            assert lv[m]["add_10"]["hi"] <= 1.0
        # The paired difference's estimate is the difference of the two estimates.
        assert set(lv["difference"]) == keys
        for k in keys:
            d, a, b = lv["difference"][k], lv["predicted"][k], lv["inscribed"][k]
            if d is not None:
                assert d["mean"] == pytest.approx(a["mean"] - b["mean"])
                assert d["lo"] <= d["mean"] <= d["hi"]
    report = (tmp / "out" / "report.md").read_text()
    assert "test frames (one training seed)" in report and "predicted − inscribed" in report.lower()


def test_inscribed_iou_at_zero_noise_is_the_direct_iou(run):
    """At h = 0 the inscribed baseline's IoU is that of the ellipse inscribed in the true visible
    box (scene_gt_info.json) with the ellipsoid projected by the true pose (scene_gt.json)."""
    tmp, res = run
    e = res["objects"]["cat"]
    scene = tmp / "lm" / "test" / f"{e['obj_id']:06d}"
    info = json.loads((scene / "scene_gt_info.json").read_text())
    gt = json.loads((scene / "scene_gt.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    q = Ellipsoid(*(np.asarray(e["ellipsoid"][k]) for k in ("center", "axes", "rotation")))
    ious = []
    for name in e["test_images_files"]:
        im = str(int(name.split(".")[0]))
        k = [g["obj_id"] for g in gt[im]].index(e["obj_id"])
        x, y, w, h = info[im][k]["bbox_visib"]
        R = np.reshape(gt[im][k]["cam_R_m2c"], (3, 3))
        t = np.asarray(gt[im][k]["cam_t_m2c"]) / 1000.0
        P = np.reshape(cam[im]["cam_K"], (3, 3)) @ np.concatenate([R, t[:, None]], 1)
        proj, ok = project_ellipsoid(q, P)
        assert bool(ok)
        # BOP's whole-pixel box spans the pixel edges x − ½ … x + w + ½.
        box = ellipse_from_box(np.array([x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5]))
        ious.append(float(ellipse_iou(box, proj)))
    got = e["levels"][0]["inscribed"]["mean_iou"]
    np.testing.assert_allclose(got["mean"], np.mean(ious), atol=1e-6)
    assert got["lo"] <= got["mean"] <= got["hi"]


def test_perturb_boxes_is_bounded_and_valid():
    boxes = np.array([[10.0, 10.0, 40.0, 30.0], [0.0, 0.0, 3.0, 3.0]])
    unit = np.array([[1.0, -1.0, -1.0, 1.0], [-1.0, -1.0, -1.0, -1.0]])
    b = perturb_boxes(boxes, unit, 4.0, 50, 50)
    np.testing.assert_allclose(b[0], [14.0, 6.0, 36.0, 34.0])
    assert np.all(b[:, 2] - b[:, 0] >= 2) and np.all(b[:, 3] - b[:, 1] >= 2)
    assert np.all(b >= -0.5) and np.all(b <= 49.5)


def test_bad_arguments_name_the_flag(capsys):
    with pytest.raises(SystemExit):
        detection_noise.main(["--noise", "-1"])
    assert "--noise" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        detection_noise.main(["--seeds", "0"])
    assert "--seeds" in capsys.readouterr().err
