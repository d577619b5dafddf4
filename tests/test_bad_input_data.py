"""Bad input to the readers and containers of ``jaxell.data`` and ``jaxell.detections``.

Table-driven: each case edits one value of a valid file (or one argument of a valid call) the
way careless users and other tools do (strings, booleans, NaN, zero or negative sizes,
repeats), and must raise ``ValueError``/``FileNotFoundError`` naming the file or argument and
the value, never read a wrong number and never raise anything else. The valid originals are
read first, so a case fails only by its edit.
"""
# ruff: noqa: E501  (one case per line: the tables read as tables)

import json

import numpy as np
import pycolmap
import pytest

from jaxell.data import (
    BoxAnnotation,
    CalibratedImage,
    SceneModel,
    build_scene_model,
    load_box_annotations,
    load_labels,
    load_reference_dataset,
    reconstruction_fit,
)
from jaxell.data.bop import BopDataset
from jaxell.data.colmap import load_cameras
from jaxell.data.sevenscenes import SevenScenes
from jaxell.detections import Detections, load_detections
from jaxell.geometry import Ellipse, Ellipsoid, ellipse_bbox, project_ellipsoid
from tests.data._helpers import K640, look_at, ring_cameras
from tests.data.test_bop import bop_root  # noqa: F401  (fixture)
from tests.data.test_scene import REFERENCE_JSON
from tests.data.test_sevenscenes import root as sevenscenes_root  # noqa: F401  (fixture)

NAN = float("nan")


def edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))  # NaN is written as the NaN literal Python's json reads


# ------------------------------------------------------------------------------------ BOP

BOP_CASES = [
    # (file under the dataset root, edit, expected message)
    ("test/000002/scene_camera.json", lambda d: d["0"].update(cam_K=[str(v) for v in d["0"]["cam_K"]]),
     r"scene_camera\.json: 0\.cam_K must be numbers .*found '572\.41' at \[0\]"),
    ("test/000002/scene_camera.json", lambda d: d["0"].update(cam_K=[0.0] * 9),
     r"0\.cam_K \(image 0\) must be \[\[fx, s, cx\], \[0, fy, cy\], \[0, 0, 1\]\] with fx, fy > 0"),
    ("test/000002/scene_camera.json", lambda d: d["0"]["cam_K"].__setitem__(0, -572.41),
     r"0\.cam_K \(image 0\) must be .* fx, fy > 0, got \[\[-572\.41"),
    ("test/000002/scene_camera.json", lambda d: d["0"].update(depth_scale=0),
     r"0\.depth_scale must be a finite number in \(0, inf\], got 0"),
    ("test/000002/scene_camera.json", lambda d: d["0"].update(depth_scale=True),
     r"0\.depth_scale must be a number, got True"),
    ("test/000002/scene_camera.json", lambda d: d["3"].update(cam_t_w2c=[0, 0, NAN]),
     r"3\.cam_t_w2c has non-finite values"),
    ("camera.json", lambda d: d.update(width=0), r"camera\.json: width must be an integer >= 1, got 0"),
    ("camera.json", lambda d: d.update(height=-64), r"height must be an integer >= 1, got -64"),
    ("camera.json", lambda d: d.update(width="64"), r"width must be an integer, got '64'"),
    ("test/000002/scene_gt.json", lambda d: d["0"][0].update(obj_id=1.7),
     r"scene_gt\.json: 0\[0\]\.obj_id must be an integer, got 1\.7"),
    ("test/000002/scene_gt.json", lambda d: d["0"][0].update(obj_id="1"),
     r"0\[0\]\.obj_id must be an integer, got '1'"),
    ("test/000002/scene_gt.json", lambda d: d["0"][0].update(cam_t_m2c="123"),
     r"0\[0\]\.cam_t_m2c must be numbers with shape \(3,\); found '123'"),
    ("test/000002/scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[True] * 9),
     r"0\[0\]\.cam_R_m2c \(image 0, instance 0\) must be numbers .*found True"),
    ("test/000002/scene_gt_info.json", lambda d: d["0"][0].update(bbox_visib="1234"),
     r"scene_gt_info\.json: 0\[0\]\.bbox_visib must be numbers with shape \(4,\); found '1234'"),
    ("test/000002/scene_gt_info.json", lambda d: d["0"][0].update(bbox_obj=[1, 2, -5, 3]),
     r"0\[0\]\.bbox_obj must be x, y, w, h with w, h >= 0"),
    ("test/000002/scene_gt_info.json", lambda d: d["0"][0].update(visib_fract=NAN),
     r"0\[0\]\.visib_fract must be a finite number in \[0, 1\], got nan"),
    ("test/000002/scene_gt_info.json", lambda d: d["0"][0].update(visib_fract=7.0),
     r"0\[0\]\.visib_fract must be a finite number in \[0, 1\], got 7\.0"),
    ("test/000002/scene_gt_info.json", lambda d: d["0"][0].update(px_count_visib=-3),
     r"0\[0\]\.px_count_visib must be an integer >= 0, got -3"),
    ("models/models_info.json", lambda d: d["1"].update(diameter="102"),
     r"models_info\.json: 1\.diameter must be a number, got '102'"),
    ("models/models_info.json", lambda d: d["1"].update(diameter=0),
     r"1\.diameter must be a finite number in \(0, inf\]"),
    ("models/models_info.json", lambda d: d["5"].update(size_x=-1.0),
     r"5\.size_x must be a finite number in \[0, inf\]"),
    ("models/models_info.json", lambda d: d["5"].update(min_x=1e400),
     r"5\.min_x must be a finite number"),
]  # fmt: skip


@pytest.mark.parametrize("name, edit, message", BOP_CASES)
def test_bop(bop_root, name, edit, message):  # noqa: F811
    BopDataset(bop_root, "test")
    edit_json(bop_root / name, edit)
    with pytest.raises(ValueError, match=message):
        BopDataset(bop_root, "test")


def test_bop_world_obj_and_deep_json(bop_root):  # noqa: F811
    with pytest.raises(
        ValueError, match=r"image 0: world_obj 9 is not annotated \(objects: \[1, 5\]\)"
    ):
        BopDataset(bop_root, "test")[0].calibrated(world_obj=9)
    (bop_root / "camera.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"camera\.json: JSON nested too deeply"):
        BopDataset(bop_root, "test")


# ------------------------------------------------------------------------------ JSON files

SCENE_CASES = [
    (lambda d: d["objects"][0]["ellipsoid"].update(axes=["0.4", "0.3", "0.2"]),
     r"objects\[0\]\.ellipsoid\.axes must be numbers .*found '0\.4'"),
    (lambda d: d["objects"][0].update(category_id=1.7), r"objects\[0\]\.category_id must be an integer, got 1\.7"),
    (lambda d: d["objects"][0].update(object_id=True), r"objects\[0\]\.object_id must be an integer, got True"),
    (lambda d: d["category_id_to_label"].update({"3": 5}), r"category_id_to_label\.3 must be a name"),
    (lambda d: d.update(up=[0, 0, 0]), r"up must be a non-zero vector"),
    (lambda d: d.update(up="z"), r"up must be numbers with shape \(3,\); found 'z'"),
    (lambda d: d["objects"][1]["ellipsoid"].update(center=[0, NAN, 0]), r"objects\[1\]\.ellipsoid\.center has non-finite"),
    (lambda d: d["objects"][1].update(object_id=0), r"repeated object_id \[0\]"),
]  # fmt: skip


@pytest.mark.parametrize("edit, message", SCENE_CASES)
def test_scene_model_json(tmp_path, edit, message):
    path = tmp_path / "scene.json"
    path.write_text(REFERENCE_JSON)
    SceneModel.load(path)
    edit_json(path, edit)
    with pytest.raises(ValueError, match=r"scene\.json: " + message):
        SceneModel.load(path)


BOX = {"image": "a.png", "object_id": 1, "category_id": 2, "bbox": [1, 2, 30, 40]}
BOX_CASES = [
    (lambda d: d[0].update(bbox="1234"), r"\[0\]\.bbox must be numbers with shape \(4,\); found '1234'"),
    (lambda d: d[0].update(bbox=[1, 2, True, 40]), r"\[0\]\.bbox must be numbers .*found True at \[2\]"),
    (lambda d: d[0].update(category_id=2.5), r"\[0\]\.category_id must be an integer, got 2\.5"),
    (lambda d: d.append(dict(d[0])), r"\[1\] is a second box of object 1 in image 'a\.png' \(first at \[0\]\)"),
    (lambda d: d[0].update(bbox=[30, 2, 1, 40]), r"\[0\]\.bbox must be xyxy with x1 > x0"),
]  # fmt: skip


@pytest.mark.parametrize("edit, message", BOX_CASES)
def test_box_annotations_json(tmp_path, edit, message):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps([BOX]))
    load_box_annotations(path)
    edit_json(path, edit)
    with pytest.raises(ValueError, match=r"boxes\.json: " + message):
        load_box_annotations(path)


LABEL = {"image": "a", "object_id": 1, "category_id": 0, "bbox": [0, 0, 4, 4], "inside_fraction": 1.0,
         "ellipse": {"center": [1, 2], "axes": [3, 2], "angle": 0.1}}  # fmt: skip
LABEL_CASES = [
    (lambda d: d["labels"][0].update(inside_fraction=1.5), r"labels\[0\]\.inside_fraction must be a finite number in \[0, 1\]"),
    (lambda d: d["labels"][0]["ellipse"].update(angle="0.1"), r"labels\[0\]\.ellipse\.angle must be numbers"),
    (lambda d: d["labels"].append(dict(d["labels"][0])), r"labels\[1\] repeats the label of object 1 in image 'a'"),
]  # fmt: skip


@pytest.mark.parametrize("edit, message", LABEL_CASES)
def test_labels_json(tmp_path, edit, message):
    path = tmp_path / "labels.json"
    path.write_text(json.dumps({"labels": [LABEL]}))
    load_labels(path)
    edit_json(path, edit)
    with pytest.raises(ValueError, match=r"labels\.json: " + message):
        load_labels(path)


DET = {
    "file_name": "a.png",
    "detections": [{"category_id": 3, "score": 0.9, "bbox": [10, 20, 30, 40]}],
}
DET_CASES = [
    (lambda d: d[0]["detections"][0].update(score=NAN), r"entry 0, detection 0: the score must be a number in \[0, 1\], got nan"),
    (lambda d: d[0]["detections"][0].update(score=-5), r"entry 0, detection 0: .*the score must be a number in \[0, 1\], got -5"),
    (lambda d: d[0]["detections"][0].update(score="0.9"), r"entry 0, detection 0: .*the score must be a number in \[0, 1\], got '0\.9'"),
    (lambda d: d[0]["detections"][0].update(category_id=1.7), r"entry 0, detection 0: .*category_id must be an integer, got 1\.7"),
    (lambda d: d[0]["detections"][0].update(bbox="1234"), r"entry 0, detection 0: .*bbox must be 4 numbers, got '1234'"),
    (lambda d: d[0]["detections"][0].update(bbox=[10, 20, 0, 40]), r"entry 0: Detections\.boxes must be xyxy"),
    (lambda d: d.append(dict(d[0])), r"entry 1: file_name 'a\.png' is repeated \(first at entry 0\)"),
    (lambda d: d[0].update(file_name=7), r"entry 0: file_name must be a string"),
]  # fmt: skip


@pytest.mark.parametrize("edit, message", DET_CASES)
def test_detections_json(tmp_path, edit, message):
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([DET]))
    load_detections(path)
    edit_json(path, edit)
    with pytest.raises(ValueError, match=r"dets\.json: " + message):
        load_detections(path)


def test_reference_dataset_zero_K(tmp_path):
    im = ring_cameras(np.zeros(3), 1)[0]
    entry = {"file_name": "a.png", "width": 640, "height": 480, "K": [[0.0] * 3] * 3,
             "R": im.R.tolist(), "t": im.t.tolist()}  # fmt: skip
    (tmp_path / "d.json").write_text(json.dumps([entry]))
    with pytest.raises(ValueError, match=r"d\.json: \[0\]: image 'a\.png': K must be"):
        load_reference_dataset(tmp_path / "d.json")


# ---------------------------------------------------------------------------- other formats


def test_colmap_text_negative_width(tmp_path):
    """COLMAP's text reader parses −640 as an unsigned 18446744073709550976."""
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_frames_per_rig, o.num_points3D = 1, 2, 10
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_params = [500.0, 500.0, 320.0, 240.0]
    pycolmap.synthesize_dataset(o).write_text(tmp_path)
    load_cameras(tmp_path)
    text = (tmp_path / "cameras.txt").read_text().replace(" PINHOLE 1024 ", " PINHOLE -640 ")
    (tmp_path / "cameras.txt").write_text(text)
    with pytest.raises(ValueError, match=r"width must be a positive int \(< 2\*\*31\), got 1844"):
        load_cameras(tmp_path)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"K": np.zeros((3, 3))}, r"K must be \[\[fx, s, cx\]"),
        ({"K": [["585", 0, 320], [0, 585, 240], [0, 0, 1]]}, r"K must be numeric"),
        ({"width": 0}, r"width must be a positive int, got 0"),
        ({"height": 480.0}, r"height must be a positive int, got 480\.0"),
        ({"split": "val"}, r"split must be 'train', 'test' or 'all', got 'val'"),
    ],
)
def test_sevenscenes_arguments(sevenscenes_root, kwargs, message):  # noqa: F811
    args = {"split": "train", **kwargs}
    with pytest.raises(ValueError, match=message):
        SevenScenes(sevenscenes_root, "chess", **args)


# ------------------------------------------------------------------- containers (Python API)

R0, T0 = look_at(np.array([2.0, 0.0, 0.5]), np.zeros(3))
E1 = Ellipse(np.zeros((1, 1, 2)), np.ones((1, 1, 2)), np.zeros((1, 1)))
ONE = dict(boxes=[[0.0, 0.0, 10.0, 10.0]], categories=[1], scores=[1.0])
Q1 = Ellipsoid(np.zeros((1, 3)), np.full((1, 3), 0.1), np.eye(3)[None])

CONTAINER_CASES = [
    (lambda: CalibratedImage(3, K640, R0, T0, 640, 480), r"CalibratedImage\.name must be a string, got 3"),
    (lambda: CalibratedImage("a", K640.astype(str), R0, T0, 640, 480), r"'a': K must be numeric"),
    (lambda: CalibratedImage("a", K640, R0, T0, "640", 480), r"'a': width must be a positive int"),
    (lambda: CalibratedImage("a", K640, R0, T0, 640, 2**40), r"'a': height must be a positive int \(< 2\*\*31\)"),
    (lambda: CalibratedImage("a", K640, 2 * R0, T0, 640, 480), r"'a': R must be a rotation matrix"),
    (lambda: Detections(**{**ONE, "boxes": [["0", "0", "10", "10"]]}), r"Detections\.boxes must be numeric"),
    (lambda: Detections(**{**ONE, "categories": [1.7]}), r"Detections\.categories must be integers, got \(0,\): .*1\.7"),
    (lambda: Detections(**{**ONE, "categories": [True]}), r"Detections\.categories must be integers, got dtype bool"),
    (lambda: Detections(**{**ONE, "scores": [NAN]}), r"Detections\.scores has non-finite values"),
    (lambda: Detections(**{**ONE, "scores": [-5.0]}), r"Detections\.scores must be in \[0, 1\]; score 0 is .*-5"),
    (lambda: Detections(**ONE, ellipses=Ellipse(np.full((1, 1, 2), NAN), np.ones((1, 1, 2)), np.zeros((1, 1)))),
     r"Detections\.ellipses\.center has non-finite values"),
    (lambda: Detections(**ONE, ellipses=Ellipse(np.zeros((1, 1, 2)), np.zeros((1, 1, 2)), np.zeros((1, 1)))),
     r"Detections\.ellipses\.axes must be positive"),
    (lambda: Detections(**ONE, ellipses=E1[0]), r"Detections\.ellipses must have batch shape \(1, H\)"),
    (lambda: SceneModel(Ellipsoid(Q1.center, -Q1.axes, Q1.rotation), [1], [0], {1: "a"}),
     r"SceneModel\.ellipsoids\.axes must be positive"),
    (lambda: SceneModel(Ellipsoid(Q1.center, Q1.axes, 2 * Q1.rotation), [1], [0], {1: "a"}),
     r"SceneModel\.ellipsoids\.rotation must be a rotation matrix"),
    (lambda: SceneModel(Q1, [1.7], [0], {1: "a"}), r"SceneModel\.category_ids must be integers"),
    (lambda: SceneModel(Q1, [2], [0], {1: "a"}), r"category ids \[2\] have no entry in category_id_to_label"),
    (lambda: SceneModel(Q1, [1], [0], {"1": "a"}), r"category_id_to_label must map integer ids to names"),
    (lambda: SceneModel(Q1, [1], [0], {1: "a"}, up=[0, 0, NAN]), r"up has non-finite values"),
    (lambda: BoxAnnotation("a.png", 1.5, 0, (0, 0, 1, 1)), r"BoxAnnotation\.object_id must be an integer, got 1\.5"),
    (lambda: BoxAnnotation("a.png", 1, 0, (5, 0, 1, 1)), r"BoxAnnotation\.bbox \(object 1\) must be xyxy"),
    (lambda: BoxAnnotation("a.png", 1, 0, ("0", 0, 1, 1)), r"BoxAnnotation\.bbox \(object 1\) must be numeric"),
]  # fmt: skip


@pytest.mark.parametrize("make, message", CONTAINER_CASES)
def test_containers(make, message):
    with pytest.raises(ValueError, match=message):
        make()


# --------------------------------------------------------------- reconstruction fit (build)


def test_boxes_that_no_ellipsoid_explains_are_refused():
    """The same box in 5 views: an ellipsoid comes out (IoU 0.00–0.03 against its own boxes
    before this check); the fit report names the object and each view's IoU."""
    images = ring_cameras(np.zeros(3), 5, radius=2.0)
    box = (100.0, 50.0, 160.0, 120.0)  # off-centre: the views' rays through it never meet
    same = [BoxAnnotation(im.name, 7, 0, box) for im in images]
    model = build_scene_model(images, same, min_iou=None)  # built only when asked to skip
    fit = reconstruction_fit(model, images, same)[7]
    assert fit.mean_iou < 0.2, fit
    with pytest.raises(ValueError, match=r"do not support the ellipsoid of 1 object\(s\).*object 7: "
                       r"mean box IoU 0\.\d\d \(views: "):  # fmt: skip
        build_scene_model(images, same)


def test_views_on_one_ray_are_refused():
    """Three cameras on one ray through the object: every box is explained, no depth is."""
    centre = np.array([0.0, 0.0, 0.5])
    truth = Ellipsoid(centre[None], np.array([[0.15, 0.1, 0.12]]), np.eye(3)[None])
    direction = np.array([1.0, 0.2, 0.3]) / np.linalg.norm([1.0, 0.2, 0.3])
    images, boxes = [], []
    rng = np.random.default_rng(0)
    for i, d in enumerate((2.0, 3.0, 4.5)):
        R, t = look_at(centre + d * direction, centre)
        im = CalibratedImage(f"r{i}.png", K640, R, t, 640, 480)
        e, _ = project_ellipsoid(truth, im.P[None])
        b = np.asarray(ellipse_bbox(e))[0] + rng.normal(0, 0.5, 4)
        images.append(im)
        boxes.append(BoxAnnotation(im.name, 1, 0, tuple(b)))
    try:
        model = build_scene_model(images, boxes, min_spread_deg=None, min_iou=None)
        assert reconstruction_fit(model, images, boxes)[1].spread_deg < 0.5
    except ValueError as e:  # the reconstruction itself may already see the degeneracy
        assert "do not determine an ellipsoid" in str(e)
    # The spread alone refuses it (whatever the projections' fit).
    with pytest.raises(ValueError, match=r"(views spread 0\.\d°|do not determine an ellipsoid)"):
        build_scene_model(images, boxes, min_iou=None)


@pytest.mark.parametrize(
    "kwargs, message",
    [({"min_iou": 1.5}, r"min_iou must be in \[0, 1\] or None, got 1\.5"),
     ({"min_spread_deg": -1}, r"min_spread_deg must be in \[0, 180\] or None, got -1")],
)  # fmt: skip
def test_build_thresholds(kwargs, message):
    with pytest.raises(ValueError, match=message):
        build_scene_model([], [], **kwargs)


@pytest.mark.parametrize(
    "old, new, message",
    [("100 0 0 0 0 1", "nan 0 0 0 0 1", r"a\.ply: vertex 1 has a non-finite x"),
     ("3 0 2 3", "3 0 2 9", r"a\.ply: a face names vertex 9, but there are 4"),
     ("3 0 2 3", "3 0 -2 3", r"a\.ply: a face names vertex -2")],
)  # fmt: skip
def test_ply_values(tmp_path, old, new, message):
    from jaxell.data.ply import read_ply
    from tests.data.test_bop import PLY_ASCII

    (tmp_path / "a.ply").write_text(PLY_ASCII)
    read_ply(tmp_path / "a.ply")
    (tmp_path / "a.ply").write_text(PLY_ASCII.replace(old, new))
    with pytest.raises(ValueError, match=message):
        read_ply(tmp_path / "a.ply")
