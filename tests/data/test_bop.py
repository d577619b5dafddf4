"""BOP reader on a fixture written by hand from the published format; PLY; the BOP writer."""

import json
import struct
import warnings

import cv2
import numpy as np
import pytest

from jaxell.data.bop import (
    BopDataset,
    BopSceneWriter,
    calibrated_images,
    load_model,
    model_points,
    models_info,
    write_camera,
    write_models,
    xywh_to_xyxy,
    xyxy_to_xywh,
)
from jaxell.data.ply import read_ply, write_ply

R_A = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # 90° about z, row-major
R_B = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]  # 90° about x

PLY_ASCII = """ply
format ascii 1.0
comment made by hand
element vertex 4
property float x
property float y
property float z
property float nx
property float ny
property float nz
element face 2
property list uchar int vertex_indices
end_header
0 0 0 0 0 1
100 0 0 0 0 1
0 50 0 0 0 1
0 0 -20 1 0 0
3 0 1 2
3 0 2 3
"""


def binary_ply(endian="<", n_faces=1, cut=0):
    """Three coloured vertices and a triangle, packed with ``struct`` (not jaxell's writer)."""
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[endian]
    head = (
        f"ply\nformat {fmt} 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    body = b"".join(
        struct.pack(endian + "fffBBB", *p)
        for p in [(10.0, 0.0, 0.0, 255, 0, 0), (0.0, 20.0, 0.0, 0, 255, 0), (0, 0, 30.0, 1, 2, 3)]
    )
    body += struct.pack(endian + "Biii", 3, 0, 1, 2) * n_faces
    data = head + body
    return data[: len(data) - cut] if cut else data


@pytest.fixture
def bop_root(tmp_path):
    """A two-object dataset with one test scene of two images, as the BOP docs describe."""
    root = tmp_path / "lm"
    (root / "models").mkdir(parents=True)
    (root / "camera.json").write_text(
        json.dumps({"cx": 325.26, "cy": 242.04, "depth_scale": 1.0, "fx": 572.41,
                    "fy": 573.57, "height": 48, "width": 64})
    )  # fmt: skip
    (root / "models" / "models_info.json").write_text(
        json.dumps({
            "1": {"diameter": 102.0, "min_x": -50.0, "min_y": -25.0, "min_z": -10.0,
                  "size_x": 100.0, "size_y": 50.0, "size_z": 20.0},
            "5": {"diameter": 37.4, "min_x": 0.0, "min_y": 0.0, "min_z": 0.0,
                  "size_x": 10.0, "size_y": 20.0, "size_z": 30.0,
                  "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
        })
    )  # fmt: skip
    (root / "models" / "obj_000001.ply").write_text(PLY_ASCII)
    (root / "models" / "obj_000005.ply").write_bytes(binary_ply("<"))
    scene = root / "test" / "000002"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    K = [572.41, 0.0, 325.26, 0.0, 573.57, 242.04, 0.0, 0.0, 1.0]
    (scene / "scene_camera.json").write_text(
        json.dumps({
            "0": {"cam_K": K, "depth_scale": 0.1},
            "3": {"cam_K": K, "depth_scale": 1.0, "cam_R_w2c": R_B, "cam_t_w2c": [0, 0, 900.0]},
        })
    )  # fmt: skip
    (scene / "scene_gt.json").write_text(
        json.dumps({
            "0": [{"cam_R_m2c": R_A, "cam_t_m2c": [10.0, -20.0, 800.0], "obj_id": 1},
                  {"cam_R_m2c": R_B, "cam_t_m2c": [0.0, 0.0, 1000.0], "obj_id": 5}],
            "3": [{"cam_R_m2c": R_B, "cam_t_m2c": [5.0, 5.0, 700.0], "obj_id": 5}],
        })
    )  # fmt: skip
    (scene / "scene_gt_info.json").write_text(
        json.dumps({
            "0": [{"bbox_obj": [10, 5, 20, 15], "bbox_visib": [12, 6, 10, 8], "px_count_all": 300,
                   "px_count_valid": 280, "px_count_visib": 150, "visib_fract": 0.5},
                  {"bbox_obj": [30, 20, 5, 5], "bbox_visib": [-1, -1, -1, -1],
                   "px_count_all": 25, "px_count_valid": 25, "px_count_visib": 0,
                   "visib_fract": 0.0}],
            "3": [{"bbox_obj": [0, 0, 63, 47], "bbox_visib": [0, 0, 63, 47],
                   "px_count_all": 3072, "px_count_valid": 3072, "px_count_visib": 3072,
                   "visib_fract": 1.0}],
        })
    )  # fmt: skip
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 200  # red in RGB order
    cv2.imwrite(str(scene / "rgb" / "000000.png"), rgb[..., ::-1])
    cv2.imwrite(str(scene / "rgb" / "000003.jpg"), rgb[..., ::-1])
    cv2.imwrite(str(scene / "depth" / "000000.png"), np.full((48, 64), 8000, np.uint16))
    cv2.imwrite(str(scene / "mask_visib" / "000000_000000.png"), np.zeros((48, 64), np.uint8))
    return root


def test_reads_the_hand_written_fixture(bop_root):
    ds = BopDataset(bop_root, "test")
    assert len(ds) == 2 and ds.scene_ids == [2]
    f0, f3 = ds[0], ds[1]
    assert (f0.scene_id, f0.im_id, f3.im_id) == (2, 0, 3)
    assert f0.image_path.name == "000000.png" and f3.image_path.name == "000003.jpg"
    assert (f0.width, f0.height) == (64, 48)
    np.testing.assert_array_equal(f0.K, [[572.41, 0, 325.26], [0, 573.57, 242.04], [0, 0, 1]])
    a, b = f0.objects
    assert (a.obj_id, a.gt_index, b.obj_id, b.gt_index) == (1, 0, 5, 1)
    np.testing.assert_array_equal(a.R, np.reshape(R_A, (3, 3)))
    np.testing.assert_allclose(a.t, [0.01, -0.02, 0.8])  # mm → m
    np.testing.assert_allclose(a.bbox_obj, [9.5, 4.5, 30.5, 20.5])  # xywh → xyxy edges
    np.testing.assert_allclose(a.bbox_visib, [11.5, 5.5, 22.5, 14.5])
    assert a.visib_fract == 0.5 and a.px_count_visib == 150
    assert b.bbox_visib is None and b.visib_fract == 0.0
    assert a.mask_visib_path.name == "000000_000000.png" and b.mask_visib_path is None
    assert a.mask_path is None
    assert f0.R_w2c is None and f3.R_w2c is not None
    np.testing.assert_allclose(f3.t_w2c, [0, 0, 0.9])
    img = f0.image()
    assert img.shape == (48, 64, 3) and img[0, 0].tolist() == [200, 0, 0]
    np.testing.assert_allclose(f0.depth(), 0.8)  # 8000 × 0.1 mm
    with pytest.raises(FileNotFoundError, match="no depth image"):
        f3.depth()
    assert f0.object(5) is b
    with pytest.raises(KeyError):
        f0.object(7)


def test_calibrated_images_choose_the_world(bop_root):
    scene = bop_root / "test" / "000002"
    with pytest.raises(ValueError, match="pass world_obj"):
        calibrated_images(scene)
    ims = calibrated_images(scene, world_obj=5)
    assert [im.name for im in ims] == ["000002/rgb/000000.png", "000002/rgb/000003.jpg"]
    np.testing.assert_allclose(ims[0].t, [0, 0, 1.0])
    assert ims[1].path == scene / "rgb" / "000003.jpg"
    ds = BopDataset(bop_root, "test")
    # Frame 3 has w2c and a single object: cam_R_w2c wins.
    np.testing.assert_allclose(ds[1].calibrated().t, [0, 0, 0.9])


def test_models_info_and_plys(bop_root):
    info = models_info(bop_root)
    assert sorted(info) == [1, 5]
    assert info[1].diameter == pytest.approx(0.102)
    np.testing.assert_allclose(info[1].min, [-0.05, -0.025, -0.01])
    np.testing.assert_allclose(info[5].size, [0.01, 0.02, 0.03])
    assert info[5].symmetries_continuous[0]["axis"].tolist() == [0, 0, 1]
    m1 = load_model(bop_root, 1)
    assert m1.format == "ascii" and m1.comments == ["made by hand"]
    np.testing.assert_array_equal(m1.points[1], [100, 0, 0])
    np.testing.assert_array_equal(m1.normals[3], [1, 0, 0])
    np.testing.assert_array_equal(m1.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(model_points(bop_root, 1)[1], [0.1, 0, 0])
    m5 = load_model(bop_root, 5)
    assert m5.format == "binary_little_endian"
    np.testing.assert_array_equal(m5.points, [[10, 0, 0], [0, 20, 0], [0, 0, 30]])
    np.testing.assert_array_equal(m5.colors[2], [1, 2, 3])
    np.testing.assert_array_equal(m5.faces, [[0, 1, 2]])


def test_big_endian_and_mixed_length_faces(tmp_path):
    p = tmp_path / "be.ply"
    p.write_bytes(binary_ply(">", n_faces=2))
    m = read_ply(p)
    np.testing.assert_array_equal(m.points[2], [0, 0, 30])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 1, 2]])
    text = PLY_ASCII.replace("element face 2", "element face 3") + "4 0 1 2 3\n"
    (tmp_path / "quad.ply").write_text(text)
    faces = read_ply(tmp_path / "quad.ply").faces
    assert [f.tolist() for f in faces] == [[0, 1, 2], [0, 2, 3], [0, 1, 2, 3]]


@pytest.mark.parametrize("binary", [True, False])
def test_ply_writer_round_trip(tmp_path, binary, rng):
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    nrm = rng.normal(size=(50, 3)).astype(np.float32)
    col = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    faces = rng.integers(0, 50, (7, 3))
    write_ply(tmp_path / "m.ply", pts, nrm, col, faces, binary=binary)
    m = read_ply(tmp_path / "m.ply")
    np.testing.assert_allclose(m.points, pts, rtol=1e-5 if not binary else 0)
    np.testing.assert_allclose(m.normals, nrm, rtol=1e-5 if not binary else 0)
    np.testing.assert_array_equal(m.colors, col)
    np.testing.assert_array_equal(m.faces, faces)


def test_box_conversions():
    np.testing.assert_allclose(xywh_to_xyxy([10, 5, 20, 15]), [9.5, 4.5, 30.5, 20.5])
    assert xyxy_to_xywh([9.5, 4.5, 30.5, 20.5]) == [10, 5, 20, 15]
    assert xywh_to_xyxy([-1, -1, -1, -1]) is None


def test_unknown_obj_id_and_missing_files(bop_root):
    gt_path = bop_root / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    gt["0"][1]["obj_id"] = 9
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match=r"scene_gt\.json: 0\[1\]\.obj_id 9 is not in models_info"):
        BopDataset(bop_root, "test")
    with pytest.raises(FileNotFoundError, match="split 'val' not found"):
        BopDataset(bop_root, "val")
    (bop_root / "test" / "000002" / "rgb" / "000003.jpg").unlink()
    gt["0"][1]["obj_id"] = 5
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(FileNotFoundError, match="no image 000003"):
        BopDataset(bop_root, "test")


def test_bad_values_name_the_key(bop_root):
    cam_path = bop_root / "test" / "000002" / "scene_camera.json"
    cam = json.loads(cam_path.read_text())
    cam["3"]["cam_R_w2c"] = [1, 0, 0, 0, 1, 0, 0, 0, 2]
    cam_path.write_text(json.dumps(cam))
    with pytest.raises(
        ValueError, match=r"scene_camera\.json: 3\.cam_R_w2c \(image 3\) is not a rotation"
    ):
        BopDataset(bop_root, "test")
    cam["3"]["cam_R_w2c"] = R_B
    cam["0"]["cam_K"] = [1, 2, 3]
    cam_path.write_text(json.dumps(cam))
    with pytest.raises(ValueError, match=r"0\.cam_K must have shape \(3, 3\)"):
        BopDataset(bop_root, "test")
    cam_path.write_text("{")
    with pytest.raises(ValueError, match="scene_camera.json: malformed JSON at line 1"):
        BopDataset(bop_root, "test")


def test_writer_round_trip_and_resume(tmp_path, rng):
    root = tmp_path / "synth"
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    write_camera(root, K, 64, 48)
    pts = rng.normal(0, 0.05, (200, 3))
    write_models(root, {3: {"points": pts, "name": "blob"}})
    info = models_info(root)[3]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1).max()
    assert info.diameter == pytest.approx(d, rel=1e-6)
    np.testing.assert_allclose(info.min, pts.min(0), rtol=1e-6)
    w = BopSceneWriter(root / "test" / "000001", flush_every=2)
    mask = np.zeros((48, 64), bool)
    mask[10:20, 30:45] = True
    vis = mask.copy()
    vis[10:15] = False
    rgb = rng.integers(0, 256, (48, 64, 3)).astype(np.uint8)
    R = np.reshape(R_A, (3, 3))
    for im_id in range(3):
        obj = {"obj_id": 3, "R": R, "t": [0.0, 0.1, 0.5 + im_id], "mask": mask, "mask_visib": vis}
        w.add(im_id, rgb, K, [obj], depth_mm=np.full((48, 64), 500.0), R_w2c=R, t_w2c=[0, 0, 1])
    # Two images flushed, the third not yet: a resumed writer sees only the flushed ones.
    again = BopSceneWriter(root / "test" / "000001")
    assert [again.done(i) for i in range(3)] == [True, True, False]
    w.flush()
    ds = BopDataset(root, "test")
    assert len(ds) == 3
    f = ds[2]
    np.testing.assert_array_equal(f.image(), rgb)
    np.testing.assert_allclose(f.depth(), 0.5)
    o = f.objects[0]
    np.testing.assert_allclose(o.t, [0.0, 0.1, 2.5])
    np.testing.assert_allclose(o.R, R)
    np.testing.assert_allclose(o.bbox_obj, [29.5, 9.5, 44.5, 19.5])
    np.testing.assert_allclose(o.bbox_visib, [29.5, 14.5, 44.5, 19.5])
    assert o.visib_fract == 0.5 and o.px_count_visib == 75
    np.testing.assert_array_equal(cv2.imread(str(o.mask_visib_path), 0) > 0, vis)
    np.testing.assert_allclose(f.t_w2c, [0, 0, 1])
    boxes = ds.box_annotations([0, 2])
    assert [(b.image, b.object_id, b.category_id) for b in boxes] == [
        ("000001/rgb/000000.png", 0, 3),
        ("000001/rgb/000002.png", 0, 3),
    ]
    assert boxes[0].bbox == (29.5, 14.5, 44.5, 19.5)
    assert boxes[0].image == ds[0].calibrated().name
    assert ds.box_annotations(min_visib=0.6) == []


def _noisy(R, scale):
    """``R @ diag(scale)`` written as LINEMOD's files are (8 significant digits): a matrix
    whose nearest rotation is ``R`` (polar factor), with |RᵀR − I| = max(scale² − 1)."""
    return [float(f"{v:.8g}") for v in (np.reshape(R, (3, 3)) @ np.diag(scale)).ravel()]


def test_annotation_noise_in_rotations_is_corrected_once(bop_root):
    """The measured worst case of LM-O (|RᵀR − I| = 9.4e-3, det = 1.0137) is read as the
    nearest rotation, with one warning that counts the corrections; a reflection or a matrix
    far from any rotation is refused naming the file, the image id and the index."""
    gt_path = bop_root / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    worst = [1.0047, 1.0045, 1.0044]  # det 1.01365, |RᵀR − I| = 9.42e-3
    gt["0"][0]["cam_R_m2c"] = _noisy(R_A, worst)
    gt["3"][0]["cam_R_m2c"] = _noisy(R_B, [1.001, 0.9995, 1.0])
    gt_path.write_text(json.dumps(gt))
    R = np.reshape(gt["0"][0]["cam_R_m2c"], (3, 3))
    assert np.abs(R.T @ R - np.eye(3)).max() == pytest.approx(9.42e-3, rel=1e-3)
    assert np.linalg.det(R) == pytest.approx(1.0137, abs=1e-4)
    with pytest.warns(UserWarning, match=r"2 of 4 rotation matrices are not orthonormal"):
        ds = BopDataset(bop_root, "test")
    assert ds.rotations_corrected == 2
    np.testing.assert_allclose(ds[0].objects[0].R, np.reshape(R_A, (3, 3)), atol=1e-7)
    np.testing.assert_allclose(ds[1].objects[0].R, np.reshape(R_B, (3, 3)), atol=1e-7)
    assert ds[0].calibrated(world_obj=1).R.shape == (3, 3)  # a valid CalibratedImage
    for bad, what in (
        (
            np.reshape(R_A, (3, 3)) @ np.diag([1.0, 1.0, -1.0]),
            r"\|RᵀR - I\| = 0\.0e\+00, det = -1\.0000",
        ),  # reflection
        (
            np.reshape(R_A, (3, 3)) @ np.diag([1.0, 1.0, 1.2]),
            r"\|RᵀR - I\| = 4\.4e-01, det = 1\.2000",
        ),
    ):
        gt["3"][0]["cam_R_m2c"] = bad.ravel().tolist()
        gt_path.write_text(json.dumps(gt))
        with pytest.raises(
            ValueError,
            match=rf"scene_gt\.json: 3\[0\]\.cam_R_m2c \(image 3, instance 0\) is not a "
            rf"rotation matrix \({what}",
        ):
            BopDataset(bop_root, "test")


def test_exact_rotations_raise_no_warning(bop_root):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert BopDataset(bop_root, "test").rotations_corrected == 0
