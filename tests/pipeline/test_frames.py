"""The frame-level pipeline: the candidate table, predicted ellipses per candidate, batched
localisation of many frames, simulated detections — against known answers."""

import numpy as np
import pytest

from jaxell.data import CalibratedImage, ObjectView, SceneModel
from jaxell.detections import Detections
from jaxell.geometry import Ellipse, Ellipsoid, ellipse_from_box
from jaxell.pipeline import (
    candidate_column,
    localize_frames,
    perturb_boxes,
    predicted_ellipses,
    simulate_detections,
    true_detections,
)
from jaxell.pose.ransac import LocalizeConfig, localize, prepare_frame
from jaxell.testing import CAMERA_K, localization_frames


def _scene(cats, ids=None):
    n = len(cats)
    ids = np.arange(n) + 10 if ids is None else ids
    q = Ellipsoid(
        np.zeros((n, 3)) + np.arange(n)[:, None], np.ones((n, 3)), np.tile(np.eye(3), (n, 1, 1))
    )
    return SceneModel(q, cats, ids, {int(c): str(c) for c in cats}, np.array([0.0, 0, 1]))


def test_candidates_list_each_category_s_instances_in_scene_order():
    scene = _scene([3, 5, 3, 7, 3])
    index, valid = scene.candidates([3, 7, 9, 3])
    np.testing.assert_array_equal(index, [[0, 2, 4], [3, 0, 0], [0, 0, 0], [0, 2, 4]])
    np.testing.assert_array_equal(valid, [[1, 1, 1], [1, 0, 0], [0, 0, 0], [1, 1, 1]])
    assert candidate_column(scene, 3, 14) == 2 and candidate_column(scene, 7, 13) == 0
    with pytest.raises(KeyError):
        candidate_column(scene, 3, 11)
    # RANSAC reads the same table.
    det = Detections(np.tile([0.0, 0, 10, 10], (4, 1)), [3, 7, 9, 3], np.ones(4))
    _, det_ok, cand, cand_ok = prepare_frame(det, scene, np.float32, 8)
    np.testing.assert_array_equal(cand[:4], index)
    np.testing.assert_array_equal(cand_ok[:4], valid)
    np.testing.assert_array_equal(det_ok, [1, 1, 0, 1, 0, 0, 0, 0])


class _Circle:
    """A stand-in network: a circle of radius ``r`` (crop units) at the crop's centre."""

    class config:
        input_size = 32

    def __init__(self, r):
        self.r = r

    def __call__(self, crops):
        n = len(crops)
        return Ellipse(np.full((n, 2), 0.5), np.full((n, 2), self.r), np.zeros(n))


def test_predicted_ellipses_one_column_per_candidate_network():
    scene = _scene([3, 5, 3, 7, 3])
    nets = {10: _Circle(0.1), 14: _Circle(0.3), 13: _Circle(0.2)}  # object 12 has none
    boxes = np.array([[10.0, 20, 50, 40], [100, 100, 120, 140], [5, 5, 25, 45]])
    det = Detections(boxes, [3, 7, 5], np.ones(3))
    e = predicted_ellipses(np.zeros((200, 200, 3), np.uint8), det, scene, nets)
    assert e.shape == (3, 3)
    ins = ellipse_from_box(boxes)
    side = np.max(boxes[:, 2:] - boxes[:, :2], axis=1)  # crops are squares of the longer side
    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    # Detection 0 (category 3): candidates 10, 12, 14 → circle 0.1, inscribed (no network), 0.3.
    np.testing.assert_allclose(e.center[0], np.repeat(centre[:1], 3, 0), atol=1e-6)
    np.testing.assert_allclose(e.axes[0, 0], [0.1 * side[0]] * 2, rtol=1e-5)
    np.testing.assert_allclose(e.axes[0, 1], np.sort(np.asarray(ins.axes[0]))[::-1], rtol=1e-6)
    np.testing.assert_allclose(e.axes[0, 2], [0.3 * side[0]] * 2, rtol=1e-5)
    # Detection 1 (category 7): its one instance 13, then padding (inscribed).
    np.testing.assert_allclose(e.axes[1, 0], [0.2 * side[1]] * 2, rtol=1e-5)
    np.testing.assert_allclose(e.axes[1, 1:], np.repeat(np.asarray(ins.axes)[1:2], 2, 0), rtol=1e-6)
    # Detection 2 (category 5): no network at all, inscribed everywhere.
    np.testing.assert_allclose(e.center[2], np.repeat(np.asarray(ins.center)[2:3], 3, 0))


def test_localize_frames_agrees_with_localize_frame_by_frame():
    arrays, frames = localization_frames(np.random.default_rng(5), 6, 3, noise_px=(0.5, 1.0))
    centers, axes, rots, cats = arrays
    labels = {int(c): str(c) for c in np.unique(cats)}
    q = Ellipsoid(centers, axes, rots)
    scene = SceneModel(q, cats, np.arange(len(cats)), labels, np.array([0.0, 0, 1]))
    dets = [f["detections"] for f in frames]
    two = dets[0]
    dets.append(Detections(two.boxes[:2], two.categories[:2], two.scores[:2], two.ellipses[:2]))
    config = LocalizeConfig(budget=64)
    locs, timing = localize_frames(dets, scene, CAMERA_K, config)
    assert timing["batched_frames"] == 3 and len(timing["ms"]) == 4
    for d, loc in zip(dets, locs, strict=True):
        one = localize(d, scene, CAMERA_K, config=config)
        assert loc.solver == one.solver and loc.ok == one.ok
        if one.ok:
            np.testing.assert_allclose(loc.R, one.R, atol=1e-5)
            np.testing.assert_allclose(loc.t, one.t, atol=1e-4)
    assert locs[-1].solver == "p2e"
    with pytest.raises(ValueError, match="K must be"):
        localize_frames(dets, scene, np.eye(4))


def _views(boxes, cats):
    cam = CalibratedImage("a.png", CAMERA_K, np.eye(3), np.zeros(3), 640, 480)
    return [ObjectView(cam, i, c, b) for i, (b, c) in enumerate(zip(boxes, cats, strict=True))]


def test_simulated_detections_follow_their_noise_model():
    boxes = np.array([[10.0, 10, 60, 80], [300, 200, 400, 260], [600, 400, 639.5, 479.5]])
    views = _views(boxes, [1, 2, 3])
    exact = simulate_detections(views, 640, 480, [1, 2, 3], np.random.default_rng(0),
                                jitter=0.0, miss=0.0, fp=0.0)  # fmt: skip
    np.testing.assert_array_equal(exact.boxes, boxes)
    np.testing.assert_array_equal(exact.categories, [1, 2, 3])
    np.testing.assert_array_equal(true_detections(views).boxes, boxes)
    rng = np.random.default_rng(1)
    n_true, n_fp, shift = 0, 0, []
    for _ in range(400):
        d = simulate_detections(views, 640, 480, [7], rng, jitter=2.0, miss=0.25, fp=0.5)
        n_true += int(np.sum(d.scores == 1.0))
        n_fp += int(np.sum(d.scores == 0.5))
        assert np.all(d.categories[d.scores == 0.5] == 7)
        assert np.all(d.boxes >= -0.5) and np.all(d.boxes[:, [2]] <= 639.5)
        for b in d.boxes[d.scores == 1.0][:1]:
            shift.append(b - boxes[np.argmin(np.abs(boxes - b).sum(1))])
    # Binomial(1200, 0.75) kept and Poisson(200) false positives (before the size filter).
    assert abs(n_true - 900) < 4 * np.sqrt(1200 * 0.25 * 0.75)
    assert 150 < n_fp <= 200 + 4 * np.sqrt(200)
    assert abs(np.std(np.concatenate(shift)) - 2.0) < 0.3


def test_perturb_boxes_is_bounded_and_valid():
    boxes = np.array([[10.0, 10.0, 40.0, 30.0], [0.0, 0.0, 3.0, 3.0]])
    unit = np.array([[1.0, -1.0, -1.0, 1.0], [-1.0, -1.0, -1.0, -1.0]])
    b = perturb_boxes(boxes, unit, 4.0, 50, 50)
    np.testing.assert_allclose(b[0], [14.0, 6.0, 36.0, 34.0])
    assert np.all(b[:, 2] - b[:, 0] >= 2) and np.all(b[:, 3] - b[:, 1] >= 2)
    assert np.all(b >= -0.5) and np.all(b <= 49.5)
