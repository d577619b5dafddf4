"""Smoke test of ``experiments.background_masks`` on a tiny synthetic object."""

import json

import numpy as np
import pytest

from experiments import background_masks as bm
from jaxell.data import object_views, read_image, read_rgb
from jaxell.geometry import ellipse_from_box, ellipse_iou
from jaxell.pipeline import project_labels, reconstruct_from_boxes, split_frames, spread_views


def test_tiny_run(tmp_path):
    out = tmp_path / "out"
    args = ["--data", str(tmp_path / "lm"), "--out", str(out), "--images", "40"]
    args += ["--test-images", "6", "--epochs", "1", "--strategies", "none", "mask"]
    r = bm.main(args)
    for name in ("results.json", "report.md", "crops_same.png", "crops_unseen.png"):
        assert (out / name).is_file()
    assert json.loads((out / "results.json").read_text())["strategies"] == r["strategies"]
    assert list(r["strategies"]) == ["none", "mask"]
    for e in [*r["strategies"].values(), r["inscribed"]]:
        for bg in bm.BACKGROUNDS:
            for k in bm.METRICS:
                assert 0 <= e[bg][k]["lo"] <= e[bg][k]["mean"] <= e[bg][k]["hi"] <= 1
    # Paired differences on the same images: the estimates subtract.
    for bg in bm.BACKGROUNDS:
        assert set(r["difference"][bg]) == {"mask-none", "none-inscribed", "mask-inscribed"}
        for pair, diff in r["difference"][bg].items():
            a, b = pair.split("-")
            ea = r["inscribed"] if a == "inscribed" else r["strategies"][a]
            eb = r["inscribed"] if b == "inscribed" else r["strategies"][b]
            for k, d in diff.items():
                assert d["mean"] == pytest.approx(ea[bg][k]["mean"] - eb[bg][k]["mean"])
                assert d["lo"] <= d["mean"] <= d["hi"]
    report = (out / "report.md").read_text()
    assert "test images (one training seed)" in report and "mask − none" in report
    assert r["test_images"]["unseen"] == 6
    # Independent truth: the inscribed baseline on the unseen scene, recomputed here.
    from jaxell.data import BopDataset

    frames = object_views(BopDataset(tmp_path / "lm", "test"), r["obj_id"])[:40]
    train_f = [frames[i] for i in split_frames(len(frames), 0)[0]]
    q = reconstruct_from_boxes([train_f[i] for i in spread_views(train_f, 3)])
    unseen = object_views(BopDataset(r["unseen_data"], "test"), r["obj_id"])[:6]
    lab, ok = project_labels(q, unseen)
    assert ok.all()
    iou = np.asarray(ellipse_iou(ellipse_from_box(np.stack([f.box for f in unseen])), lab))
    assert r["inscribed"]["unseen"]["mean_iou"]["mean"] == pytest.approx(
        float(iou.mean()), abs=1e-5
    )

    # The unseen scene really has another background: its images differ from the training
    # scene's beyond the object (mean colour outside the object's mask).
    def background_colour(f):
        im, m = read_rgb(f.image_path), read_image(f.mask_path) > 0
        return im[~m].mean(axis=0)

    a = np.mean([background_colour(f) for f in frames[:6]], axis=0)
    b = np.mean([background_colour(f) for f in unseen], axis=0)
    assert np.abs(a - b).max() > 5


def test_bad_arguments(tmp_path):
    with pytest.raises(SystemExit, match="--object"):
        bm.main(["--object", "teapot", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--seeds"):
        bm.main(["--seeds", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--test-images"):
        bm.main(["--test-images", "1", "--out", str(tmp_path)])
