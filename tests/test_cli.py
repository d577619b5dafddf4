"""``python -m jaxell``: the five steps on a tiny synthetic room (its BOP scene folder as the
calibrated cameras), checked against the ground truth the renderer wrote."""

import json
import subprocess
import sys

import numpy as np
import pytest

from jaxell.__main__ import main

COMMANDS = ("sfm", "scene", "label", "train", "localize")


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A 12-view room, its scene folder, and box annotations (3 spread views per object)."""
    from jaxell.data import BopDataset, frame_views
    from jaxell.data.scene import save_box_annotations
    from jaxell.data.synth import generate
    from jaxell.pipeline import scene_from_views

    tmp = tmp_path_factory.mktemp("cli")
    root = generate("room", tmp / "room", images=12, scale=0.5, progress=False)
    frames = list(BopDataset(root, "test"))
    views = {}
    for f in frames[:9]:
        for v in frame_views(f, 0.3):
            views.setdefault(v.object_id, []).append(v)
    # The 9 views span ~27° of the room's loop: the objects' views are 2–5° apart, under the
    # default refusal threshold (DEFAULT_MIN_SPREAD_DEG), which the commands below lower.
    _, boxes, _ = scene_from_views(views, min_spread_deg=2.0)
    save_box_annotations(tmp / "boxes.json", boxes)
    return tmp, root, root / "test" / "000001", frames


def _run(capsys, *argv) -> str:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    assert code == 0, out.err
    return out.out


def test_help_of_every_command():
    for command in COMMANDS:
        r = subprocess.run(
            [sys.executable, "-m", "jaxell", command, "--help"], capture_output=True, text=True
        )
        assert r.returncode == 0 and f"jaxell {command}" in r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-m", "jaxell", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and all(c in r.stdout for c in COMMANDS)


def test_scene_label_train_localize(room, capsys):
    from jaxell.data.scene import SceneModel, load_box_annotations, load_labels
    from jaxell.geometry import ellipse_bbox, ellipse_from_box, ellipse_iou

    tmp, root, scene_dir, frames = room
    _run(capsys, "scene", "--cameras", scene_dir, "--boxes", tmp / "boxes.json",
         "--out", tmp / "scene.json", "--up", "0,0,1", "--min-spread", "2")  # fmt: skip
    scene = SceneModel.load(tmp / "scene.json")
    boxes, _ = load_box_annotations(tmp / "boxes.json")
    assert sorted(scene.object_ids) == sorted({b.object_id for b in boxes})

    out = _run(capsys, "label", "--scene", tmp / "scene.json", "--cameras", scene_dir,
               "--out", tmp / "labels.json")  # fmt: skip
    labels = load_labels(tmp / "labels.json")
    assert f"{len(labels)} labels in {len(frames)} images" in out
    # Independent truth: in the annotated views the projected ellipsoid fits the box it was
    # reconstructed from (the inscribed ellipse of a view's box is close to the projection).
    by_key = {(lab.image, lab.object_id): lab for lab in labels}
    for b in boxes:
        lab = by_key[(b.image, b.object_id)]
        np.testing.assert_allclose(ellipse_bbox(lab.ellipse), lab.bbox, atol=1e-6)
        iou = float(ellipse_iou(lab.ellipse, ellipse_from_box(np.asarray(b.bbox))))
        assert iou > 0.7, (b, iou)

    objects = [int(o) for o in scene.object_ids[:2]]
    _run(capsys, "train", "--scene", tmp / "scene.json", "--labels", tmp / "labels.json",
         "--cameras", scene_dir, "--out", tmp / "nets", "--epochs", "1", "--samples", "16",
         "--objects", *objects)  # fmt: skip
    for o in objects:
        assert (tmp / "nets" / f"obj_{o}" / "best" / "train.json").is_file()

    # The renderer's visible boxes of every frame stand in for a detector (xyxy).
    info = json.loads((scene_dir / "scene_gt_info.json").read_text())
    gt = json.loads((scene_dir / "scene_gt.json").read_text())
    cams = json.loads((scene_dir / "scene_camera.json").read_text())
    dets = []
    for f in frames:
        k = str(f.im_id)
        items = [
            {"category_id": g["obj_id"], "score": 1.0,
             "bbox": [x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5]}
            for e, g in zip(info[k], gt[k], strict=True)
            if e["visib_fract"] >= 0.3 and g["obj_id"] in set(scene.category_ids.tolist())
            for x, y, w, h in [e["bbox_visib"]]
        ]  # fmt: skip
        dets.append({"file_name": f.name.split("/", 1)[1], "detections": items})
    (tmp / "dets.json").write_text(json.dumps(dets))
    base = ["localize", "--scene", tmp / "scene.json", "--detections", tmp / "dets.json",
            "--bbox-format", "xyxy", "--images", scene_dir, "--cameras", scene_dir]  # fmt: skip
    _run(capsys, *base, "--out", tmp / "loc")
    poses = json.loads((tmp / "loc" / "poses.json").read_text())["images"]
    assert len(poses) == len(frames) and len(list((tmp / "loc" / "overlays").rglob("*.png"))) == 12
    checked = 0
    for p in poses:
        if not p["ok"]:
            continue
        cam = cams[str(int(p["image"].split("/")[-1].split(".")[0]))]
        R = np.reshape(cam["cam_R_w2c"], (3, 3))
        C_true = -R.T @ np.asarray(cam["cam_t_w2c"]) / 1000.0
        assert np.linalg.norm(np.asarray(p["center"]) - C_true) < 0.5, p
        checked += 1
    assert checked >= 6
    # With the networks: the same files, every detection's ellipses predicted.
    _run(capsys, *base, "--networks", tmp / "nets", "--out", tmp / "loc_nets", "--no-overlays")
    assert json.loads((tmp / "loc_nets" / "poses.json").read_text())["networks"].endswith("nets")


def test_errors_name_the_argument(room, capsys, tmp_path):
    tmp, _, scene_dir, _ = room
    assert main(["label", "--scene", str(tmp_path / "none.json"), "--cameras", str(scene_dir),
                 "--out", str(tmp_path / "x.json")]) == 2  # fmt: skip
    assert "none.json" in capsys.readouterr().err
    assert main(["scene", "--cameras", str(scene_dir), "--boxes", str(tmp / "boxes.json"),
                 "--out", str(tmp_path / "s.json"), "--up", "north"]) == 2  # fmt: skip
    assert "--up" in capsys.readouterr().err
    assert main(["localize", "--scene", str(tmp_path / "s.json"), "--detections", "d.json",
                 "--images", str(tmp_path / "nowhere"), "--intrinsics", "500", "500", "0", "0",
                 "--out", str(tmp_path)]) == 2  # fmt: skip
    assert "--images" in capsys.readouterr().err
