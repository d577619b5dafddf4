"""A scene's test poses scored in the truth frame, on known answers: a pose given in another
frame scores the error it was made with; each detection's own ellipse is the projection of its
instance (IoU 1) or the box's inscribed ellipse (the shapely oracle's IoU); the headline numbers
are those of NumPy on the per-frame rows."""

from types import SimpleNamespace

import numpy as np
import pytest

from jaxell.data import CalibratedImage, ObjectView, SceneModel
from jaxell.detections import Detections
from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    axis_angle,
    ellipse_bbox,
    ellipse_from_box,
    look_at,
    project_ellipsoid,
)
from jaxell.metrics import paired_difference
from jaxell.pipeline import (
    TRUTH_POSE_HEADLINE,
    ellipse_ious,
    localization_figure,
    localize_in_truth,
    truth_pose_intervals,
    truth_pose_rows,
    truth_pose_summary,
    truth_pose_table,
)
from jaxell.testing import (
    CAMERA_K,
    SIMILARITY,
    bop_frame,
    perturb_pose,
    polygon_iou,
    pose_in_frame,
)

S0, R0, T0 = SIMILARITY
_frame, _to_sfm = bop_frame, pose_in_frame


def _loc(R, t, ok=True, inliers=(0, -1, 2)):
    return SimpleNamespace(R=R, t=t, ok=ok, inliers=np.array(inliers))


def test_pose_rows_score_the_error_a_pose_was_made_with():
    rng = np.random.default_rng(0)
    frames = [_frame(i, *look_at(np.array([6.0, i - 1.0, 1.5]), np.zeros(3))) for i in range(3)]
    R1, t1 = perturb_pose(rng, frames[1].R_w2c, frames[1].t_w2c, 5.0, 0.1)
    locs = [_loc(*_to_sfm(frames[0].R_w2c, frames[0].t_w2c)), _loc(*_to_sfm(R1, t1)),
            _loc(np.eye(3), np.zeros(3), ok=False)]  # fmt: skip
    dets = [
        Detections(np.tile([0.0, 0, 9, 9], (n, 1)), np.ones(n, int), np.ones(n)) for n in (3, 3, 1)
    ]
    rows = truth_pose_rows(frames, locs, dets, (S0, R0, T0))
    assert [r["image"] for r in rows] == ["000000.png", "000001.png", "000002.png"]
    assert [r["ok"] for r in rows] == [True, True, False]
    assert [r["detections"] for r in rows] == [3, 3, 1]
    assert rows[0]["position_error_m"] < 1e-9 and rows[0]["rotation_error_deg"] < 1e-5
    assert rows[1]["position_error_m"] == pytest.approx(0.1, rel=1e-9)
    assert rows[1]["rotation_error_deg"] == pytest.approx(5.0, rel=1e-9)
    assert rows[0]["inliers"] == 2 and rows[0]["R"] == locs[0].R.tolist()
    assert set(rows[2]) == {"image", "detections", "ok"}


def test_cached_rows_are_reused_with_the_frames_detections():
    frames = [_frame(i, *look_at(np.array([6.0, i, 1.5]), np.zeros(3))) for i in range(2)]
    dets = {f.image_path.name: Detections(np.array([[0.0, 0, 9, 9]]), [i], [1.0])
            for i, f in enumerate(frames)}  # fmt: skip
    rows = [{"image": "000000.png", "ok": False}, {"image": "000001.png", "ok": False}]
    got, used = localize_in_truth(frames, dets, None, CAMERA_K, (S0, R0, T0), None, rows)
    assert got is rows and [int(d.categories[0]) for d in used] == [0, 1]


def _scene():
    q = Ellipsoid(
        np.array([[0.0, 0, 0.5], [1.0, 0.5, 0.4], [-1.0, -0.5, 0.6]]),
        np.array([[0.3, 0.2, 0.1], [0.25, 0.2, 0.15], [0.4, 0.3, 0.2]]),
        np.stack([axis_angle(np.array([0, 0, 1.0]), a) for a in (0.3, -0.7, 1.2)]),
    )
    return SceneModel(q, np.array([4, 4, 9]), np.array([0, 1, 2]), {4: "chair", 9: "tv"})


def test_each_detection_is_scored_with_its_own_instance_s_ellipse():
    scene = _scene()
    R, t = look_at(np.array([5.0, 1.0, 1.5]), np.zeros(3))
    frame = _frame(0, R, t)
    P = CalibratedImage("x", CAMERA_K, R, t, 640, 480).P
    proj, ok = project_ellipsoid(scene.ellipsoids, np.broadcast_to(P, (3, 3, 4)))
    assert np.all(np.asarray(ok))
    proj = Ellipse(*(np.asarray(x) for x in (proj.center, proj.axes, proj.angle)))
    boxes = np.asarray(ellipse_bbox(proj))
    cam = frame.calibrated()
    # Object 7 (a chair) is not in the scene model: its detection is not scored.
    views = [ObjectView(cam, k, c, boxes[n]) for n, (k, c) in enumerate([(1, 4), (0, 4), (2, 9)])]
    views.append(ObjectView(cam, 7, 4, boxes[0]))
    order = [1, 0, 2, 0]
    # Candidate columns in scene order: chairs 0 → column 0, 1 → column 1; the tv: column 0.
    own = {0: 1, 1: 0, 2: 0, 3: 0}
    wrong = Ellipse(proj.center + 40.0, proj.axes, proj.angle)
    E = [[proj[order[d]] if own[d] == h else wrong[order[d]] for h in range(2)] for d in range(4)]
    ellipses = Ellipse(*(np.array([[getattr(e, f) for e in row] for row in E])
                         for f in ("center", "axes", "angle")))  # fmt: skip
    det = Detections(np.stack([v.box for v in views]), [4, 4, 9, 4], np.ones(4), ellipses)
    views_by_name = {"000000.png": views}
    ious = ellipse_ious([frame], scene, scene.ellipsoids, [det], views_by_name)
    np.testing.assert_allclose(ious, [1.0, 1.0, 1.0], atol=1e-6)
    # Without predicted ellipses, the box's inscribed ellipse (the shapely oracle's IoU).
    plain = Detections(det.boxes, det.categories, det.scores)
    ious = ellipse_ious([frame], scene, scene.ellipsoids, [plain], views_by_name)
    ins = ellipse_from_box(det.boxes[:3])
    ins = tuple(np.asarray(x) for x in (ins.center, ins.axes, ins.angle))
    ref = tuple(np.asarray(x)[order[:3]] for x in (proj.center, proj.axes, proj.angle))
    np.testing.assert_allclose(ious, polygon_iou(ins, ref), atol=1e-4)
    assert max(ious) < 0.99


def _rows(pe, oe, failed=0):
    rows = [{"ok": True, "position_error_m": p, "rotation_error_deg": o}
            for p, o in zip(pe, oe, strict=True)]  # fmt: skip
    return rows + [{"ok": False}] * failed


def test_headline_intervals_are_numpy_s_numbers_on_the_rows():
    """Medians with a failed frame as an infinite error, fractions within 20 cm & 20°, the
    paired difference of the estimates."""
    pe, oe = [0.05, 0.3, 0.12, 0.08, 0.15], [2.0, 25.0, 5.0, 12.0, 3.0]
    rows = _rows(pe, oe, failed=1)
    a = truth_pose_intervals(rows, [0.9, 0.7, 0.95])
    s = truth_pose_summary(rows, a)
    assert s["images"] == 6 and s["localised"] == 5
    assert set(s) == {"images", "localised", *(k for k, _, _ in TRUTH_POSE_HEADLINE)}
    assert s["median_position_error_m"]["mean"] == pytest.approx(np.median(pe + [np.inf]))
    assert s["median_rotation_error_deg"]["mean"] == pytest.approx(np.median(oe + [np.inf]))
    assert s["within_20cm_20deg"]["mean"] == pytest.approx(4 / 6)
    assert s["within_10cm_10deg"]["mean"] == pytest.approx(1 / 6)
    assert s["ellipse_iou_mean"]["mean"] == pytest.approx(np.mean([0.9, 0.7, 0.95]))
    assert s["ellipse_iou_gt_0.8"]["mean"] == pytest.approx(2 / 3)
    for v in s.values():
        if isinstance(v, dict) and v["hi"] is not None:
            assert v["lo"] <= v["mean"] <= v["hi"]
    b = truth_pose_intervals(rows[:1] * 6, [0.5, 0.5, 0.5])
    d = paired_difference(a["within_20cm_20deg"], b["within_20cm_20deg"])
    assert d["mean"] == pytest.approx(4 / 6 - 1.0) and d["lo"] <= d["mean"] <= d["hi"]
    # No detections: no IoU metrics.
    s = truth_pose_summary(rows, truth_pose_intervals(rows, []))
    assert s["ellipse_iou_mean"] is None and s["ellipse_iou_gt_0.8"] is None


def test_the_difference_of_two_methods_in_numbers_words_and_a_table():
    good = _rows([0.05] * 6, [1.0] * 6)
    bad = _rows([0.05] * 2, [1.0] * 2, failed=4)  # its medians are infinite
    a, b = truth_pose_intervals(good, [0.9] * 4), truth_pose_intervals(bad, [0.5] * 4)
    from jaxell.metrics import difference_table

    d = difference_table(a, b, [k for k, _, _ in TRUTH_POSE_HEADLINE])
    assert list(d) == [k for k, _, _ in TRUTH_POSE_HEADLINE]
    assert d["median_position_error_m"] is None  # inf − finite: no interval
    assert (
        d["within_20cm_20deg"]["mean"] == pytest.approx(4 / 6) and d["within_20cm_20deg"]["lo"] > 0
    )
    assert d["ellipse_iou_mean"] == pytest.approx({"mean": 0.4, "lo": 0.4, "hi": 0.4})
    from jaxell.metrics import verdicts

    words = verdicts(d, TRUTH_POSE_HEADLINE, "predicted", "inscribed").split("; ")
    assert len(words) == len(TRUTH_POSE_HEADLINE)
    assert words[0] == "median position error: no interval (a median is infinite)"
    assert words[2].startswith("< 20 cm & 20° +0.667 [") and words[2].endswith("predicted better")
    assert words[4] == "ellipse IoU +0.400 [+0.400, +0.400]: predicted better"
    table = truth_pose_table({"inscribed": truth_pose_summary(bad, truth_pose_intervals(bad, []))})
    assert len(table) == 3 and table[1] == "|---|---|---|---|---|---|---|---|"
    assert table[2].startswith("| inscribed | 2/6 | ∞ [")
    assert table[2].endswith("| – | – |")


def test_the_figure_draws_the_own_ellipses_and_the_scene_at_the_pose(tmp_path):
    from jaxell.data import read_rgb
    from jaxell.viz import save_png

    scene = _scene()
    R, t = look_at(np.array([5.0, 1.0, 1.5]), np.zeros(3))
    frame = _frame(0, R, t, root=tmp_path)
    frame.image_path.parent.mkdir(parents=True)
    save_png(frame.image_path, np.zeros((480, 640, 3), np.uint8))
    box = np.array([[100.0, 100, 200, 180]])
    e = ellipse_from_box(box)
    ellipses = Ellipse(
        *(np.repeat(np.asarray(x)[:, None], 2, 1) for x in (e.center, e.axes, e.angle))
    )
    det = Detections(box, [4], [1.0], ellipses)
    views = [ObjectView(frame.calibrated(), 0, 4, box[0])]
    rows = [{"image": "000000.png", "ok": True, "R": R.tolist(), "t": t.tolist()}]
    out = tmp_path / "fig.png"
    localization_figure(frame, scene, CAMERA_K, rows, det, views, out)
    img = read_rgb(out)
    assert img.shape == (384, 512, 3)  # shrunk to 512 px wide
    green = (img[..., 1] > 100) & (img[..., 0] < 100)
    red = (img[..., 0] > 100) & (img[..., 1] < 100)
    assert green.sum() > 50 and red.sum() > 50
    # Without a pose, only the detection's ellipse.
    localization_figure(frame, scene, CAMERA_K, [{**rows[0], "ok": False}], det, views, out)
    img = read_rgb(out)
    assert ((img[..., 0] > 100) & (img[..., 1] < 100)).sum() == 0
