"""Fuzz: every reader, fed truncated and corrupted files, either reads them or raises a
``ValueError``/``FileNotFoundError`` that names the file — never another exception.
"""

import json
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from jaxell.data import SceneModel, load_box_annotations, load_labels
from jaxell.data._files import read_image
from jaxell.data.bop import BopDataset, models_info
from jaxell.data.colmap import load_cameras
from jaxell.data.ply import read_ply, write_ply
from jaxell.data.sevenscenes import read_pose, read_split
from tests.data.test_bop import PLY_ASCII, binary_ply, bop_root  # noqa: F401  (fixture)
from tests.data.test_scene import REFERENCE_JSON


def variants(data: bytes, rng, n=24):
    """Truncations, byte flips, inserted garbage, and an empty file."""
    out = [b""]
    for k in sorted(set(rng.integers(1, max(len(data), 2), n // 3).tolist())):
        out.append(data[:k])
    for _ in range(n // 3):
        b = bytearray(data)
        for i in rng.integers(0, len(b), 1 + len(b) // 200):
            b[i] = int(rng.integers(0, 256))
        out.append(bytes(b))
    for _ in range(n // 3):
        i = int(rng.integers(0, len(data)))
        out.append(data[:i] + rng.bytes(int(rng.integers(1, 16))) + data[i:])
    return out


def check(read, path, data, rng):
    """Apply ``read(path)`` to every variant of ``data`` written at ``path``."""
    raised = 0
    for v in variants(data, rng):
        path.write_bytes(v)
        try:
            read(path)
        except (ValueError, FileNotFoundError) as e:
            assert str(path.name) in str(e) or str(path.parent.name) in str(e), (e, v[:80])
            raised += 1
    assert raised > 0  # the empty file at least is rejected
    path.write_bytes(data)


def test_json_readers(tmp_path, rng):
    scene = tmp_path / "scene.json"
    check(SceneModel.load, scene, REFERENCE_JSON.encode(), rng)
    boxes = json.dumps(
        [{"image": "a.png", "object_id": 1, "category_id": 2, "bbox": [1, 2, 30, 40]}]
    ).encode()
    check(load_box_annotations, tmp_path / "boxes.json", boxes, rng)
    labels = json.dumps({"labels": [{"image": "a", "object_id": 1, "category_id": 0,
                         "ellipse": {"center": [1, 2], "axes": [3, 2], "angle": 0.1},
                         "bbox": [0, 0, 4, 4], "inside_fraction": 1.0}]}).encode()  # fmt: skip
    check(load_labels, tmp_path / "labels.json", labels, rng)


def test_ply_reader(tmp_path, rng):
    check(read_ply, tmp_path / "a.ply", PLY_ASCII.encode(), rng)
    check(read_ply, tmp_path / "b.ply", binary_ply("<", n_faces=3), rng)
    check(read_ply, tmp_path / "c.ply", binary_ply(">", n_faces=2), rng)
    write_ply(tmp_path / "d.ply", rng.normal(size=(30, 3)), faces=rng.integers(0, 30, (5, 3)))
    check(read_ply, tmp_path / "d.ply", (tmp_path / "d.ply").read_bytes(), rng)
    (tmp_path / "e.ply").write_bytes(b"OFF\n3 1 0\n")
    with pytest.raises(ValueError, match=r"e\.ply: line 1: not a PLY file"):
        read_ply(tmp_path / "e.ply")


def test_images(tmp_path, rng):
    img = rng.integers(0, 256, (24, 32, 3)).astype(np.uint8)
    for ext in (".png", ".jpg"):
        ok, buf = cv2.imencode(ext, img)
        check(read_image, tmp_path / f"im{ext}", buf.tobytes(), rng)
    with pytest.raises(ValueError, match=r"text\.png: cannot decode image"):
        (tmp_path / "text.png").write_text("not an image")
        read_image(tmp_path / "text.png")


def test_bop_files(bop_root, rng):  # noqa: F811
    scene = bop_root / "test" / "000002"
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        path = scene / name
        check(lambda p: BopDataset(bop_root, "test"), path, path.read_bytes(), rng)
    info = bop_root / "models" / "models_info.json"
    check(lambda p: models_info(bop_root), info, info.read_bytes(), rng)
    check(lambda p: BopDataset(bop_root, "test"), info, info.read_bytes(), rng)
    rgb = scene / "rgb" / "000000.png"
    check(lambda p: BopDataset(bop_root, "test")[0].image(), rgb, rgb.read_bytes(), rng)


def test_sevenscenes_files(tmp_path, rng):
    pose = tmp_path / "frame-000000.pose.txt"
    T = "9.9935108e-01\t-2.4453958e-02\t2.6521555e-02\t1.0e-01\t\n"
    T += "2.4976766e-02\t9.9954945e-01\t-1.9497631e-02\t2.0e-01\t\n"
    T += "-2.6028767e-02\t2.0147532e-02\t9.9945813e-01\t3.0e-01\t\n"
    T += "0.0000000e+00\t0.0000000e+00\t0.0000000e+00\t1.0000000e+00\t\n"
    pose.write_text(T)
    R, t = read_pose(pose)
    assert np.allclose(R @ R.T, np.eye(3))
    check(read_pose, pose, T.encode(), rng)
    check(read_split, tmp_path / "TrainSplit.txt", b"sequence1\nsequence4\nsequence6\n", rng)


def test_colmap_damaged_models(tmp_path, rng):
    """Cut and flipped bytes in each binary file: jaxell walks the files before pycolmap,
    whose reader trusts their counts (a cut name in images.bin made it allocate 15 GB).
    """
    o = pycolmap.SyntheticDatasetOptions()
    o.num_frames_per_rig, o.num_points3D = 2, 20
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_params = [500.0, 500.0, 320.0, 240.0]
    model = tmp_path / "model"
    model.mkdir()
    pycolmap.synthesize_dataset(o).write(model)
    raised = 0
    for name in sorted(p.name for p in model.iterdir()):
        data = (model / name).read_bytes()
        for k in rng.integers(0, len(data), 6).tolist():
            flipped = bytearray(data)
            flipped[k] ^= 1 << int(rng.integers(0, 8))
            for damaged in (data[:k], bytes(flipped)):
                work = tmp_path / "work"
                shutil.rmtree(work, ignore_errors=True)
                shutil.copytree(model, work)
                (work / name).write_bytes(damaged)
                try:
                    load_cameras(work)
                except (ValueError, FileNotFoundError) as e:
                    assert "work" in str(e), e
                    raised += 1
    assert raised >= 5 * 6  # every cut at least
