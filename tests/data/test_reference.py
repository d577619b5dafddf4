"""The reference code's dataset JSON: a file written as its scripts write it (absolute paths of
another machine, integer boxes, the dual conic of the projected ellipsoid at any scale) is read
against projections computed here with NumPy; jaxell's labels are written in the same layout."""

import json
from pathlib import Path

import numpy as np
import pytest

from jaxell.data import SceneModel, annotate, load_reference_dataset, save_reference_dataset
from jaxell.geometry import Ellipsoid
from tests.data._helpers import ring_cameras, rotation_z

CENTERS = np.array([[0.0, 0.0, 0.4], [0.5, -0.3, 0.2]])
AXES = np.array([[0.3, 0.2, 0.15], [0.1, 0.08, 0.2]])
ROTS = np.stack([rotation_z(0.4), rotation_z(-1.1)])


def dual_truth(P, k):
    """``P Q* Pᵀ`` normalised to ``C*[2, 2] = −1``, and the ellipse's centre, Σ and tight box."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = ROTS[k], CENTERS[k]
    Q = T @ np.diag([*AXES[k] ** 2, -1.0]) @ T.T
    C = P @ Q @ P.T
    C = C / -C[2, 2]
    c = -C[:2, 2]
    S = C[:2, :2] + np.outer(c, c)
    h = np.sqrt(np.diag(S))
    return C, c, S, np.concatenate([c - h, c + h])


def reference_file(tmp_path, cams):
    """As ``prepare_7-Scenes.py`` + ``annotate_objects.py`` write it (module docstring of
    ``jaxell.data.reference``); object 1's ellipse in an unknown layout, one XYWH box."""
    entries = []
    for i, im in enumerate(cams):
        anns = []
        for k in range(2):
            C, c, _, box = dual_truth(im.P, k)
            ann = {
                "bbox": np.round(box).astype(int).tolist(),
                "bbox_mode": 0,
                "object_id": 10 + k,
                "category_id": 3 + k,
                "ellipse": (2.5 * C).tolist(),
            }
            if k == 1:
                ann["ellipse"] = {"center": c.tolist(), "unknown": 1}
            if i == 1 and k == 0:
                b = np.round(box).astype(int)
                ann["bbox"], ann["bbox_mode"] = [*b[:2], *(b[2:] - b[:2])], 1
                ann["bbox"] = [int(v) for v in ann["bbox"]]
            anns.append(ann)
        entries.append({
            "file_name": f"/home/someone/Dataset/7-Scenes/chess/seq-01/frame-{i:06d}.color.png",
            "width": 640, "height": 480, "K": im.K.tolist(), "R": im.R.tolist(),
            "t": im.t.tolist(), "annotations": anns,
        })  # fmt: skip
    path = tmp_path / "dataset.json"
    path.write_text(json.dumps(entries))
    return path


def test_reads_cameras_boxes_and_dual_conic_labels(tmp_path):
    cams = ring_cameras(CENTERS[0], 3, radius=3.0)
    path = reference_file(tmp_path, cams)
    images, boxes, labels = load_reference_dataset(path)
    assert [im.name for im in images] == [
        f"/home/someone/Dataset/7-Scenes/chess/seq-01/frame-{i:06d}.color.png" for i in range(3)
    ]
    for im, cam in zip(images, cams, strict=True):
        np.testing.assert_array_equal(im.K, cam.K)
        np.testing.assert_allclose(im.R, cam.R, atol=1e-15)
        np.testing.assert_array_equal(im.t, cam.t)
        assert (im.width, im.height) == (640, 480) and im.path == Path(im.name)
    assert [(b.image == images[i // 2].name, b.object_id, b.category_id) for i, b in
            enumerate(boxes)] == [(True, 10, 3), (True, 11, 4)] * 3  # fmt: skip
    for i, b in enumerate(boxes):
        want = np.round(dual_truth(cams[i // 2].P, i % 2)[3])
        np.testing.assert_array_equal(b.bbox, want)  # the XYWH box (image 1) converted back
    assert [(lab.object_id, lab.image) for lab in labels] == [(10, im.name) for im in images]
    for lab, cam in zip(labels, cams, strict=True):
        _, c, S, box = dual_truth(cam.P, 0)
        np.testing.assert_allclose(lab.ellipse.center, c, rtol=1e-12)
        np.testing.assert_allclose(
            lab.ellipse.axes, np.sqrt(np.linalg.eigvalsh(S))[::-1], rtol=1e-9
        )
        np.testing.assert_allclose(lab.bbox, box, rtol=1e-9)
        assert lab.inside_fraction == 1.0


def test_image_root_finds_the_images_of_another_machine(tmp_path):
    cams = ring_cameras(CENTERS[0], 2, radius=3.0)
    path = reference_file(tmp_path, cams)
    seq = tmp_path / "mine" / "chess" / "seq-01"
    seq.mkdir(parents=True)
    (seq / "frame-000000.color.png").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=r"mine: no file for '/home/someone/.*frame-000001"):
        load_reference_dataset(path, image_root=tmp_path / "mine")
    (seq / "frame-000001.color.png").write_bytes(b"")
    images, _, _ = load_reference_dataset(path, image_root=tmp_path / "mine")
    assert [im.path for im in images] == [seq / f"frame-{i:06d}.color.png" for i in range(2)]


def test_writes_jaxells_labels_in_the_reference_layout(tmp_path):
    cams = ring_cameras(CENTERS[0], 4, radius=3.0)
    scene = SceneModel(Ellipsoid(CENTERS, AXES, ROTS), [3, 4], [10, 11], {3: "a", 4: "b"})
    labels = annotate(scene, cams)
    assert len(labels) == 8
    out = tmp_path / "out.json"
    save_reference_dataset(out, cams, labels)
    raw = json.loads(out.read_text())
    assert [e["file_name"] for e in raw] == [im.name for im in cams]
    for e, cam in zip(raw, cams, strict=True):
        assert set(e) == {"file_name", "width", "height", "K", "R", "t", "annotations"}
        np.testing.assert_array_equal(e["K"], cam.K)
        for k, a in enumerate(e["annotations"]):
            C, _, _, box = dual_truth(cam.P, k)
            assert (a["object_id"], a["category_id"], a["bbox_mode"]) == (10 + k, 3 + k, 0)
            np.testing.assert_allclose(a["bbox"], box, rtol=1e-9)
            np.testing.assert_allclose(a["ellipse"], C, rtol=1e-7, atol=1e-9 * np.abs(C).max())
    images, boxes, back = load_reference_dataset(out)
    assert len(images) == 4 and len(boxes) == 8 and len(back) == 8
    for a, b in zip(labels, back, strict=True):
        assert (a.image, a.object_id, a.category_id) == (b.image, b.object_id, b.category_id)
        np.testing.assert_allclose(b.ellipse.center, a.ellipse.center, rtol=1e-9)
        np.testing.assert_allclose(b.ellipse.axes, a.ellipse.axes, rtol=1e-7)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d[1].update(file_name=d[0]["file_name"]), r"\[1\]\.file_name .* repeated"),
        (
            lambda d: d[0]["annotations"][0].update(bbox_mode=4),
            r"\[0\]\.annotations\[0\]\.bbox_mode 4 is not supported",
        ),
        (lambda d: d[0].update(R=(-np.eye(3)).tolist()), r"\[0\]\.R is not a rotation"),
        (lambda d: d[0].update(width=640.5), r"\[0\]\.width must be int"),
        (lambda d: d[0]["annotations"][0].update(ellipse=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
         r"\[0\]\.annotations\[0\]\.ellipse is not the dual conic of an ellipse"),
    ],
)  # fmt: skip
def test_bad_entries_name_the_file_and_entry(tmp_path, edit, message):
    path = reference_file(tmp_path, ring_cameras(CENTERS[0], 2, radius=3.0))
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"dataset\.json: " + message):
        load_reference_dataset(path)
