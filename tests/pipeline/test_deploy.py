"""The inputs of a deployment from a dataset's frames: SfM run once and then read from its cache,
the views of the registered frames, the detections a perfect detector gives (run_sfm itself is
tested in tests/data/test_colmap.py)."""

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import jaxell.data.colmap
from jaxell.data import CalibratedImage, SceneModel
from jaxell.data.bop import BopFrame, BopObject
from jaxell.geometry import Ellipsoid
from jaxell.pipeline import frame_detections, registered_views, sfm_cameras
from jaxell.testing import CAMERA_K


def test_sfm_runs_once_on_links_to_the_images_and_then_reads_its_cache(tmp_path, monkeypatch):
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig, o.num_points3D = 1, 1, 3, 20
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_params = [1280.0, 1200.0, 512.0, 384.0]
    rec = pycolmap.synthesize_dataset(o)
    names = sorted(im.name for im in rec.images.values())
    src = tmp_path / "src"
    src.mkdir()
    for n in names:
        (src / n).write_bytes(b"an image")
    calls = []

    def fake_sfm(image_dir, out_dir):
        calls.append(sorted(p.name for p in Path(image_dir).iterdir()))
        model = Path(out_dir) / "sparse" / "0"
        model.mkdir(parents=True)
        rec.write(model)
        return model

    monkeypatch.setattr(jaxell.data.colmap, "run_sfm", fake_sfm)
    out = tmp_path / "sfm"
    cams, info = sfm_cameras([src / n for n in names], out)
    assert calls == [names]
    assert all((out / "images" / n).is_symlink() for n in names)
    assert info["model"] == "sparse/0" and info["seconds"] >= 0
    assert json.loads((out / "done.json").read_text()) == info
    assert sorted(cams) == names
    for im in rec.images.values():
        c = cams[im.name]
        assert c.path == out / "images" / im.name
        np.testing.assert_allclose(c.center, im.projection_center(), atol=1e-9)

    def no_sfm(*_):
        raise AssertionError("SfM ran again")

    monkeypatch.setattr(jaxell.data.colmap, "run_sfm", no_sfm)
    again, info2 = sfm_cameras([src / n for n in names], out)
    assert info2 == info and sorted(again) == names
    for n in names:
        np.testing.assert_array_equal(again[n].R, cams[n].R)


def _frame(i, objects):
    path = Path(f"/data/room/test/000001/rgb/{i:06d}.png")
    R, t = np.eye(3), np.array([0.0, 0, 5])
    return BopFrame(1, i, path, None, CAMERA_K, 640, 480, 1.0, tuple(objects), R, t)


def _obj(cat, k, vis, box=(10.0, 20, 50, 60)):
    return BopObject(cat, k, np.eye(3), np.zeros(3), None, np.array(box), vis)


@pytest.fixture
def frames():
    return [
        _frame(0, [_obj(4, 0, 0.9), _obj(9, 1, 0.2, (0, 0, 30, 30)), _obj(5, 2, 0.8)]),
        _frame(1, [_obj(4, 0, 0.0), _obj(9, 1, 0.5, (5, 5, 40, 45))]),
        _frame(2, [_obj(4, 0, 0.7)]),
    ]


def test_registered_views_see_the_registered_frames_through_their_cameras(frames):
    other = CalibratedImage("000000.png", CAMERA_K, np.eye(3), np.array([1.0, 0, 5]), 640, 480)
    cams = {"000000.png": other, "000001.png": frames[1].calibrated(name="000001.png")}
    views = registered_views(frames, cams)  # frame 2 is not registered
    assert {k: [v.name for v in vs] for k, vs in views.items()} == {
        0: ["000000.png"],  # invisible in frame 1
        1: ["000000.png", "000001.png"],
        2: ["000000.png"],
    }
    assert views[0][0].camera is other and views[1][1].visib_fract == 0.5
    np.testing.assert_array_equal(views[1][1].box, [5, 5, 40, 45])


def test_frame_detections_are_the_visible_boxes_of_the_scene_s_categories(frames):
    q = Ellipsoid(np.zeros((2, 3)), np.ones((2, 3)), np.tile(np.eye(3), (2, 1, 1)))
    scene = SceneModel(q, np.array([4, 9]), np.array([0, 1]), {4: "chair", 9: "tv"})
    dets, views = frame_detections(frames, scene, 0.3)
    assert list(dets) == list(views) == ["000000.png", "000001.png", "000002.png"]
    # Category 5 is not in the scene; object 1 is 20 % visible in frame 0, object 0 not in 1.
    assert [[v.object_id for v in vs] for vs in views.values()] == [[0], [1], [0]]
    np.testing.assert_array_equal(dets["000001.png"].boxes, [[5, 5, 40, 45]])
    np.testing.assert_array_equal(dets["000001.png"].categories, [9])
    np.testing.assert_array_equal(dets["000000.png"].scores, [1.0])
    dets, views = frame_detections(frames, scene)  # every instance with a box
    assert [[v.object_id for v in vs] for vs in views.values()] == [[0, 1], [0, 1], [0]]


def test_training_table_says_which_networks_were_validated():
    from jaxell.pipeline import training_table, validation_text

    records = {
        3: {"trained": True, "train_crops": 40, "val_crops": 8, "best_val_iou": 0.91234},
        5: {"trained": True, "train_crops": 48, "val_crops": 0, "best_val_iou": None},
        7: {"trained": False, "views": 2},
    }
    assert training_table(records)[2:] == [
        "| 3 | 40 + 8 | 0.912 |", "| 5 | 48 + 0 | – |", "| 7 | 2 | not trained |"]  # fmt: skip
    assert validation_text([0.9, None, 0.8]) == "0.850"  # the validated ones' mean
    assert validation_text([None, None]) == validation_text([]) == "–"
