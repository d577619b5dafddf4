"""The scene model: reference JSON, reconstruction from boxes, projection into images."""

import json

import numpy as np
import pytest

from jaxell.data import (
    BoxAnnotation,
    CalibratedImage,
    SceneModel,
    annotate,
    build_scene_model,
    estimate_up,
    load_box_annotations,
    load_labels,
    save_box_annotations,
    save_labels,
)
from jaxell.data.scene import inside_fraction, main
from jaxell.geometry import Ellipse, Ellipsoid, ellipse_bbox, project_ellipsoid
from tests.data._helpers import K640, look_at, ring_cameras, rotation_z

# A file as the reference code writes it: string category keys, a det −1 rotation.
REFERENCE_JSON = """{
  "category_id_to_label": {"3": "chair", "7": "mug"},
  "objects": [
    {"category_id": 3, "object_id": 0,
     "ellipsoid": {"axes": [0.4, 0.3, 0.2],
                   "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]],
                   "center": [1.0, 2.0, 0.5]}},
    {"category_id": 7, "object_id": 12,
     "ellipsoid": {"axes": [0.05, 0.05, 0.06],
                   "R": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                   "center": [-0.5, 0.25, 0.9]}}
  ]
}"""


def test_reference_json_reads_and_round_trips(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(REFERENCE_JSON)
    m = SceneModel.load(path)
    assert len(m) == 2
    assert m.category_id_to_label == {3: "chair", 7: "mug"}
    assert m.category_ids.tolist() == [3, 7] and m.object_ids.tolist() == [0, 12]
    assert m.up is None
    np.testing.assert_array_equal(m.ellipsoids.center[1], [-0.5, 0.25, 0.9])
    np.testing.assert_array_equal(m.ellipsoids.axes[0], [0.4, 0.3, 0.2])
    # det −1 is made proper by flipping the third axis: the same ellipsoid.
    np.testing.assert_array_equal(m.ellipsoids.rotation[0], np.eye(3))
    np.testing.assert_array_equal(m.ellipsoids.rotation[1], rotation_z(np.pi / 2).round())

    m.up = np.array([0.0, 0.0, 2.0])
    m.__post_init__()
    out = tmp_path / "out.json"
    m.save(out)
    raw = json.loads(out.read_text())
    assert raw["up"] == [0.0, 0.0, 1.0]
    assert set(raw["objects"][0]) == {"category_id", "object_id", "ellipsoid"}
    assert set(raw["objects"][0]["ellipsoid"]) == {"axes", "R", "center"}
    back = SceneModel.load(out)
    for a, b in zip(
        (back.ellipsoids.center, back.ellipsoids.axes, back.ellipsoids.rotation, back.up),
        (m.ellipsoids.center, m.ellipsoids.axes, m.ellipsoids.rotation, m.up),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert back.category_id_to_label == m.category_id_to_label


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda o: o.pop("objects"), "missing key objects"),
        (lambda o: o["objects"][1]["ellipsoid"].pop("R"), r"objects\[1\]\.ellipsoid\.R"),
        (lambda o: o["objects"][0]["ellipsoid"].update(axes=[1, 2]), r"objects\[0\]\.ellipsoid"),
        (lambda o: o["objects"][0]["ellipsoid"].update(axes=[1, -2, 3]), "positive"),
        (
            lambda o: o["objects"][1]["ellipsoid"].update(R=[[1, 1, 0], [0, 1, 0], [0, 0, 1]]),
            "rotation",
        ),
        (lambda o: o["objects"][1].update(category_id=99), "not in category_id_to_label"),
        (lambda o: o["objects"][1].update(object_id=0), "repeated object_id"),
        (lambda o: o["objects"][0].update(object_id="x"), r"objects\[0\]\.object_id"),
        (lambda o: o.update(up=[0, 0, 0]), "up"),
    ],
)
def test_bad_scene_models_name_the_file_and_key(tmp_path, edit, message):
    obj = json.loads(REFERENCE_JSON)
    edit(obj)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(ValueError, match=message) as info:
        SceneModel.load(path)
    assert str(path) in str(info.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.json"):
        SceneModel.load(tmp_path / "nothere.json")
    path = tmp_path / "broken.json"
    path.write_text(REFERENCE_JSON[:200])
    with pytest.raises(ValueError, match=r"broken\.json: malformed JSON at line \d+"):
        SceneModel.load(path)


def spheroid_views(center, n=4):
    """Cameras looking at the centre of a vertical spheroid from several elevations.

    The spheroid's image is then symmetric about the image's vertical line through its centre,
    hence axis-aligned: its bounding box's inscribed ellipse *is* the exact projection.
    """
    images = []
    for i in range(n):
        az = 2 * np.pi * i / n + 0.3
        el = np.deg2rad([10, 35, 60, 20, 45][i % 5])
        d = 1.5 + 0.2 * i
        eye = center + d * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        R, t = look_at(eye, center)
        images.append(CalibratedImage(f"v{i}.png", K640, R, t, 640, 480))
    return images


def test_build_from_exact_boxes_recovers_the_ellipsoid():
    center = np.array([0.2, -0.1, 0.3])
    truth = Ellipsoid(center[None], np.array([[0.1, 0.1, 0.25]]), np.eye(3)[None])
    images = spheroid_views(center)
    boxes = []
    for im in images:
        e, valid = project_ellipsoid(truth, im.P[None])
        angle = float(e.angle[0])
        assert bool(valid[0]) and min(abs(angle), abs(angle + np.pi / 2)) < 1e-9
        boxes.append(BoxAnnotation(im.name, 4, 2, tuple(np.asarray(ellipse_bbox(e))[0])))
    m = build_scene_model(images, boxes, {2: "vase"}, up=[0, 0, 1])
    assert m.object_ids.tolist() == [4] and m.category_ids.tolist() == [2]
    assert m.category_id_to_label == {2: "vase"}
    np.testing.assert_allclose(m.ellipsoids.center[0], center, atol=1e-7)
    np.testing.assert_allclose(m.ellipsoids.axes[0], [0.25, 0.1, 0.1], atol=1e-7)
    # The long axis is vertical.
    assert abs(abs(m.ellipsoids.rotation[0][2, 0]) - 1.0) < 1e-6


def test_build_then_annotate_reproduces_the_boxes(rng):
    """Inscribed boxes are not exact, but the rebuilt ellipsoids must explain them."""
    centers = np.array([[0.0, 0.0, 0.4], [0.5, 0.2, 0.3], [-0.4, 0.3, 0.6]])
    R = np.stack([rotation_z(a) for a in (0.3, -1.0, 2.0)])
    truth = Ellipsoid(centers, np.array([[0.2, 0.1, 0.15], [0.1, 0.08, 0.2], [0.3, 0.1, 0.08]]), R)
    images = ring_cameras(centers.mean(0), 6, radius=2.5, heights=(0.5, 1.5, 1.0))
    P = np.stack([im.P for im in images])[:, None]
    e, valid = project_ellipsoid(truth[None], P)
    assert np.asarray(valid).all()
    gt_boxes = np.asarray(ellipse_bbox(e))
    boxes = [
        BoxAnnotation(im.name, 10 + n, n % 2, tuple(gt_boxes[m, n] + rng.normal(0, 0.5, 4)))
        for m, im in enumerate(images[:4])
        for n in range(3)
    ]
    model = build_scene_model(images[:4], boxes)
    assert model.category_id_to_label == {0: "0", 1: "1"}
    err = np.linalg.norm(model.ellipsoids.center - centers, axis=1) / truth.axes.max(1)
    print(f"centre error / largest semi-axis, 4 views, 0.5 px box noise: {err.round(3)}")
    assert err.max() < 0.2
    labels = annotate(model, images)
    assert len(labels) == 18
    ious = []
    for lab in labels:
        m = int(lab.image[2:5])
        n = lab.object_id - 10
        b, g = lab.bbox, gt_boxes[m, n]
        inter = np.prod(np.clip(np.minimum(b[2:], g[2:]) - np.maximum(b[:2], g[:2]), 0, None))
        union = np.prod(b[2:] - b[:2]) + np.prod(g[2:] - g[:2]) - inter
        ious.append(inter / union)
    print(
        f"box IoU of the rebuilt ellipsoids in 6 views: median {np.median(ious):.3f}, "
        f"min {np.min(ious):.3f}"
    )
    assert np.median(ious) > 0.9 and np.min(ious) > 0.7


def test_build_errors_name_the_objects():
    images = ring_cameras(np.zeros(3), 4)
    box = (300.0, 200.0, 340.0, 260.0)
    few = [BoxAnnotation("im000.png", 1, 0, box), BoxAnnotation("im001.png", 1, 0, box)]
    few += [BoxAnnotation(f"im00{i}.png", 2, 0, box) for i in range(3)]
    few += [BoxAnnotation("im003.png", 5, 0, box)]
    with pytest.raises(ValueError, match=r"object 1 \(2 views\), object 5 \(1 view\)"):
        build_scene_model(images, few)
    with pytest.raises(ValueError, match="'nope.png'"):
        build_scene_model(images, [BoxAnnotation("nope.png", 1, 0, box)])
    two_cats = [BoxAnnotation("im000.png", 1, 0, box), BoxAnnotation("im001.png", 1, 3, box)]
    with pytest.raises(ValueError, match="two categories"):
        build_scene_model(images, two_cats)
    twice = [BoxAnnotation("im000.png", 1, 0, box), BoxAnnotation("im000.png", 1, 0, box)]
    with pytest.raises(ValueError, match="two boxes in image 'im000.png'"):
        build_scene_model(images, twice)


def test_annotate_drops_objects_behind_or_outside():
    R, t = look_at([0.0, -2.0, 0.0], [0.0, 0.0, 0.0])
    im = CalibratedImage("a.png", K640, R, t, 640, 480)
    fx = K640[0, 0]
    # Spheres at depth 2: in front and centred, behind the camera, and two straddling the left
    # edge: about 30 % and 70 % of the disc inside (x offsets from the edge in pixels).
    r = 0.1

    def at_pixel_x(u):
        return np.array([(u - K640[0, 2]) * 2.0 / fx, 0.0, 0.0])

    rad_px = fx * r / 2.0  # ≈ radius in pixels (small-angle)
    centers = np.stack(
        [
            np.zeros(3),
            np.array([0.0, -4.0, 0.0]),
            at_pixel_x(-0.5 - 0.4 * rad_px),
            at_pixel_x(-0.5 + 0.4 * rad_px),
        ]
    )
    model = SceneModel(
        Ellipsoid(centers, np.full((4, 3), r), np.broadcast_to(np.eye(3), (4, 3, 3))),
        np.zeros(4, int),
        np.arange(4),
        {0: "ball"},
    )
    labels = annotate(model, [im])
    assert [lab.object_id for lab in labels] == [0, 3]
    assert labels[0].inside_fraction == 1.0
    assert 0.6 < labels[1].inside_fraction < 0.8
    np.testing.assert_allclose(labels[0].ellipse.center, K640[:2, 2], atol=1e-9)
    np.testing.assert_allclose(labels[0].ellipse.axes, fx * r / np.sqrt(4 - r * r), rtol=1e-9)
    assert [lab.object_id for lab in annotate(model, [im], min_inside=0.2)] == [0, 2, 3]


def test_inside_fraction_known_answers():
    e = Ellipse(np.array([[-0.5, 100.0], [50.0, 50.0]]), np.array([[20.0, 10.0]] * 2), np.zeros(2))
    np.testing.assert_allclose(inside_fraction(e, 640, 480), [0.5, 1.0], atol=0.01)


def test_labels_and_boxes_files_round_trip(tmp_path):
    images = ring_cameras(np.zeros(3), 3)
    model = SceneModel(
        Ellipsoid(np.zeros((1, 3)), np.array([[0.2, 0.1, 0.1]]), np.eye(3)[None]),
        np.array([1]),
        np.array([7]),
        {1: "box"},
        up=[0, 0, 1],
    )
    labels = annotate(model, images)
    save_labels(tmp_path / "labels.json", labels, 0.5)
    back = load_labels(tmp_path / "labels.json")
    assert [(b.image, b.object_id, b.category_id) for b in back] == [
        (a.image, a.object_id, a.category_id) for a in labels
    ]
    for a, b in zip(labels, back, strict=True):
        np.testing.assert_array_equal(a.bbox, b.bbox)
        np.testing.assert_array_equal(a.ellipse.center, b.ellipse.center)
    boxes = [BoxAnnotation("im000.png", 7, 1, (1.0, 2.0, 3.0, 4.0))]
    save_box_annotations(tmp_path / "b1.json", boxes)
    save_box_annotations(tmp_path / "b2.json", boxes, {1: "box"})
    assert load_box_annotations(tmp_path / "b1.json") == (boxes, None)
    assert load_box_annotations(tmp_path / "b2.json") == (boxes, {1: "box"})
    (tmp_path / "b3.json").write_text('[{"image": "a", "object_id": 1, "category_id": 0}]')
    with pytest.raises(ValueError, match=r"b3\.json: missing key \[0\]\.bbox"):
        load_box_annotations(tmp_path / "b3.json")
    (tmp_path / "b4.json").write_text(
        '[{"image": "a", "object_id": 1, "category_id": 0, "bbox": [5, 0, 1, 1]}]'
    )
    with pytest.raises(ValueError, match=r"\[0\]\.bbox must be xyxy"):
        load_box_annotations(tmp_path / "b4.json")


def test_estimate_up_from_upright_cameras():
    images = ring_cameras(np.zeros(3), 8, heights=(0.5, 1.0))
    up = estimate_up(images)
    # Cameras look down at the target, so their up axes lean outwards but average to +z.
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-9)


def test_calibrated_image_validation():
    R, t = look_at([1.0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="'x': R must be a rotation"):
        CalibratedImage("x", K640, 2 * R, t, 640, 480)
    with pytest.raises(ValueError, match="'x': K must be"):
        CalibratedImage("x", -K640, R, t, 640, 480)
    with pytest.raises(ValueError, match="'x': t must be a finite array of shape"):
        CalibratedImage("x", K640, R, np.array([0.0, np.nan, 0.0]), 640, 480)
    with pytest.raises(ValueError, match="'x': width must be a positive int"):
        CalibratedImage("x", K640, R, t, 0, 480)
    im = CalibratedImage("x", K640, R, t, 640, 480)
    np.testing.assert_allclose(im.center, [1.0, 0, 0], atol=1e-12)


def test_cli_usage_error():
    with pytest.raises(SystemExit):
        main([])


def _truth_boxes(images, truth, object_ids, category_ids):
    P = np.stack([im.P for im in images])[:, None]
    e, valid = project_ellipsoid(truth[None], P)
    assert np.asarray(valid).all()
    boxes = np.asarray(ellipse_bbox(e))
    return [
        BoxAnnotation(im.name, int(o), int(c), tuple(boxes[m, n]))
        for m, im in enumerate(images)
        for n, (o, c) in enumerate(zip(object_ids, category_ids, strict=True))
    ]


def test_cli_build_and_annotate_from_a_colmap_model(tmp_path, capsys):
    import pycolmap

    from jaxell.data.colmap import load_cameras

    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig, o.num_points3D = 1, 1, 5, 20
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_params = [1280.0, 1280.0, 512.0, 384.0]
    rec = pycolmap.synthesize_dataset(o)
    rec.write(tmp_path)
    images = load_cameras(tmp_path)
    # Two objects near the scene's points, boxes in the first three images only.
    pts = np.array([p.xyz for p in rec.points3D.values()])
    c = np.stack([np.median(pts, 0), np.median(pts, 0) + 0.3 * pts.std(0)])
    truth = Ellipsoid(c, np.array([[0.4, 0.25, 0.2], [0.2, 0.2, 0.3]]), np.stack([np.eye(3)] * 2))
    boxes = _truth_boxes(images[:3], truth, [5, 9], [1, 2])
    save_box_annotations(tmp_path / "boxes.json", boxes, {1: "mug", 2: "vase"})
    out = tmp_path / "scene.json"
    assert main(["build", "--cameras", str(tmp_path), "--boxes", str(tmp_path / "boxes.json"),
                 "--out", str(out), "--up", "0,0,1"]) == 0  # fmt: skip
    model = SceneModel.load(out)
    assert model.object_ids.tolist() == [5, 9] and model.category_id_to_label[2] == "vase"
    np.testing.assert_allclose(model.up, [0, 0, 1])
    err = np.linalg.norm(model.ellipsoids.center - c, axis=1) / truth.axes.max(1)
    assert err.max() < 0.2
    labels_path = tmp_path / "labels.json"
    assert main(["annotate", "--scene", str(out), "--cameras", str(tmp_path),
                 "--out", str(labels_path)]) == 0  # fmt: skip
    labels = load_labels(labels_path)
    assert {lab.image for lab in labels} <= {im.name for im in images}
    assert len(labels) >= 2 * 3  # at least the annotated views
    assert "labels in 5 images" in capsys.readouterr().out


def test_cli_on_a_bop_scene(tmp_path, capsys):
    from jaxell.data.bop import BopSceneWriter, write_camera

    root = tmp_path / "bop"
    write_camera(root, K640, 640, 480)
    writer = BopSceneWriter(root / "test" / "000001")
    centre = np.zeros(3)
    images = ring_cameras(centre, 4, radius=1.0, heights=(0.3, 0.8))
    blank = np.zeros((480, 640), bool)
    for i, im in enumerate(images):
        obj = {"obj_id": 3, "R": im.R, "t": im.t, "mask": blank, "mask_visib": blank}
        writer.add(i, np.zeros((480, 640, 3), np.uint8), K640, [obj])
    writer.flush()
    truth = Ellipsoid(centre[None], np.array([[0.1, 0.06, 0.05]]), np.eye(3)[None])
    # BOP names images "<scene>/rgb/<file>"; the object's frame is the world (single object).
    bop_images = [
        CalibratedImage(f"000001/rgb/{i:06d}.png", im.K, im.R, im.t, 640, 480)
        for i, im in enumerate(images)
    ]
    boxes = _truth_boxes(bop_images[:3], truth, [0], [3])
    save_box_annotations(tmp_path / "boxes.json", boxes)
    out = tmp_path / "scene.json"
    scene_dir = str(root / "test" / "000001")
    main(["build", "--cameras", scene_dir, "--boxes", str(tmp_path / "boxes.json"),
          "--out", str(out)])  # fmt: skip
    model = SceneModel.load(out)
    np.testing.assert_allclose(model.ellipsoids.center[0], centre, atol=0.02)
    assert model.up is not None and model.up[2] > 0.9  # estimated from the cameras
    main(
        ["annotate", "--scene", str(out), "--cameras", scene_dir, "--out", str(tmp_path / "l.json")]
    )
    assert len(load_labels(tmp_path / "l.json")) == 4
    with pytest.raises(SystemExit) as e:
        main(["annotate", "--scene", str(out), "--cameras", str(tmp_path), "--out", "x.json"])
    assert e.value.code == 2
    assert "annotate: error: " in (err := capsys.readouterr().err) and "neither a COLMAP" in err
