"""Smoke test of ``experiments.full_pose`` on a tiny synthetic room (3 objects, 1 epoch)."""

import json

import numpy as np
import pytest

from experiments import full_pose
from jaxell.pipeline.evaluation import METHODS


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("full_pose")
    argv = [
        "--room", str(tmp / "room"), "--images", "16", "--scale", "0.5",
        "--objects", "0", "2", "7", "--epochs", "1", "--batch-size", "2",
        "--jitter", "0", "--miss", "0", "--fp", "0", "--budget", "64", "--max-test", "4",
        "--out", str(tmp / "out"),
    ]  # fmt: skip
    return tmp, full_pose.main(argv)


def test_files_and_schema(run):
    tmp, res = run
    out = tmp / "out"
    for name in ("results.json", "report.md", "frame_errors.png", "scene_model.json",
                 "detections.json", "localization_predicted.json"):  # fmt: skip
        assert (out / name).is_file(), name
    assert json.loads((out / "results.json").read_text())["summary"] == res["summary"]
    for method in METHODS:
        s = res["summary"]["all"][method]
        assert s["frames"] == 4
        v = s["valid_20cm_20deg"]
        assert 0.0 <= v["lo"] <= v["mean"] <= v["hi"] <= 1.0 and v["mean"] <= s["localized"]
    # The paired difference is the difference of the two methods' values.
    d = res["difference"]["all"]["valid_20cm_20deg"]
    want = (res["summary"]["all"]["predicted"]["valid_20cm_20deg"]["mean"]
            - res["summary"]["all"]["inscribed"]["valid_20cm_20deg"]["mean"])  # fmt: skip
    assert abs(d["mean"] - want) < 1e-12 and d["lo"] <= d["mean"] <= d["hi"]
    assert res["objects"] == 3 and len(res["networks"]) == 3


def test_noiseless_detections_are_the_true_boxes(run):
    """With no jitter, misses or false positives, the detections are the visible boxes of
    ``scene_gt_info.json`` (read here directly) of the chosen instances, as pixel edges
    (BOP's whole-pixel ``x, y, w, h`` spans ``x − ½ … x + w + ½``)."""
    tmp, _ = run
    scene = tmp / "room" / "test" / "000001"
    info = json.loads((scene / "scene_gt_info.json").read_text())
    gt = json.loads((scene / "scene_gt.json").read_text())
    dets = json.loads((tmp / "out" / "detections.json").read_text())
    assert len(dets) == 4
    for item in dets:
        im = str(int(item["file_name"].split("/")[-1].split(".")[0]))
        want = sorted(
            [x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5]
            for k, (e, g) in enumerate(zip(info[im], gt[im], strict=True))
            if k in (0, 2, 7) and e["visib_fract"] >= 0.3
            for x, y, w, h in [e["bbox_visib"]]
        )
        got = sorted(d["bbox"] for d in item["detections"])
        np.testing.assert_allclose(got, want, atol=1e-9)
        cats = sorted(d["category_id"] for d in item["detections"])
        assert cats == sorted(
            g["obj_id"]
            for k, (e, g) in enumerate(zip(info[im], gt[im], strict=True))
            if k in (0, 2, 7) and e["visib_fract"] >= 0.3
        )


def test_position_errors_match_the_true_cameras(run):
    """The reported position error is |C_est − C_true| with C_true from scene_camera.json."""
    tmp, _ = run
    cams = json.loads((tmp / "room" / "test" / "000001" / "scene_camera.json").read_text())
    rows = json.loads((tmp / "out" / "localization_inscribed.json").read_text())["frames"]
    checked = 0
    for r in rows:
        if not r["ok"]:
            assert r["position_error_m"] is None and not r["valid"]
            continue
        cam = cams[str(int(r["name"].split("/")[-1].split(".")[0]))]
        R = np.reshape(cam["cam_R_w2c"], (3, 3))
        t = np.asarray(cam["cam_t_w2c"]) / 1000.0
        C_est = -np.asarray(r["R"]).T @ np.asarray(r["t"])
        np.testing.assert_allclose(r["position_error_m"], np.linalg.norm(C_est + R.T @ t), 1e-6)
        checked += 1
    assert checked > 0


def test_bad_arguments_name_the_flag(capsys):
    with pytest.raises(SystemExit):
        full_pose.main(["--miss", "1.5"])
    assert "--miss" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        full_pose.main(["--data", "somewhere"])
    assert "--scene-model" in capsys.readouterr().err


def test_unknown_objects_name_the_flag_and_ids(run, capsys):
    tmp, _ = run
    with pytest.raises(SystemExit):
        full_pose.main(["--room", str(tmp / "room"), "--images", "16", "--scale", "0.5",
                        "--objects", "0", "99", "--out", str(tmp / "bad")])  # fmt: skip
    err = capsys.readouterr().err
    assert "--objects" in err and "unknown instance ids [99]" in err
