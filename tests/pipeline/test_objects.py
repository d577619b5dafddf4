"""jaxell.pipeline.objects: the per-object procedure, against known answers."""

from pathlib import Path

import numpy as np
import pytest

from jaxell.data import CalibratedImage, ObjectView
from jaxell.geometry import Ellipsoid, ellipse_bbox, ellipse_iou, look_at, project_ellipsoid
from jaxell.geometry import projection_matrix as _P
from jaxell.metrics import PositionResult, summarise_positions
from jaxell.pipeline import (
    evaluate_positions,
    labelled,
    noisy_orientations,
    project_labels,
    reconstruct_from_boxes,
    split_frames,
    spread,
    spread_views,
)

K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
BOX = np.array([0.0, 0.0, 10.0, 10.0])


def _view(R, t, box=BOX, i=0):
    camera = CalibratedImage(f"v{i}.png", K, R, t, 640, 480, Path("unused.png"))
    return ObjectView(camera, 1, 1, box, 1.0)


def _frames(eyes, target, box_of):
    out = []
    for i, eye in enumerate(eyes):
        R, t = look_at(np.asarray(eye, float), target)
        out.append(_view(R, t, box_of(R, t), i))
    return out


def test_split_frames_partitions_and_is_seeded():
    tr, te = split_frames(101, seed=3)
    assert len(tr) + len(te) == 101 and abs(len(tr) - len(te)) <= 1
    assert not set(tr) & set(te) and set(tr) | set(te) == set(range(101))
    np.testing.assert_array_equal(split_frames(101, seed=3)[1], te)
    assert not np.array_equal(split_frames(101, seed=4)[1], te)


def test_noisy_orientations_are_rotations_within_bounds():
    views = _frames([[1.0, 0, 0.5], [0, 1, 0.5], [-1, 0.2, 0.5]], np.zeros(3), lambda R, t: BOX)
    R = noisy_orientations(views * 200, [0, 1], 2.0)
    R_true = np.stack([v.R for v in views * 200])
    noise = R @ np.swapaxes(R_true, 1, 2)
    np.testing.assert_allclose(noise @ np.swapaxes(noise, 1, 2),
                               np.broadcast_to(np.eye(3), noise.shape), atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(noise), 1.0, atol=1e-12)
    angle = np.degrees(np.arccos(np.clip((np.trace(noise, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    # Three independent U(−2°, 2°) angles: at most 2√3° in total, and not all tiny.
    assert angle.max() <= 2 * np.sqrt(3) + 1e-9 and np.median(angle) > 1.0
    with pytest.raises(ValueError, match="deg"):
        noisy_orientations(views, 0, -1.0)


def test_spread_is_greedy_farthest_point():
    pts = np.array([[0.0, 0], [1, 0], [0.1, 0], [5, 5], [0, 4]])
    assert spread(pts, 3, 0) == [0, 3, 4]
    assert spread(pts, 9, 2) == [2, 3, 4, 1, 0]


def test_spread_views_picks_opposite_directions():
    eyes = [[1, 0.0, 0], [0.99, 0.1, 0], [-1, 0, 0.01], [0, 1, 0], [0.98, 0, 0.15]]
    frames = _frames(eyes, np.zeros(3), lambda R, t: np.array([0.0, 0, 10, 10]))
    chosen = spread_views(frames, 3)
    assert len(set(chosen)) == 3
    assert 2 in chosen and 3 in chosen  # the two views far from the cluster around +x


def test_reconstruct_from_boxes_recovers_a_sphere_seen_on_axis():
    # A sphere whose centre projects onto the principal point's row or column has an
    # axis-aligned image, so the inscribed ellipse of its box IS its projection: the
    # reconstruction must then return the sphere (independent truth: its definition).
    c = np.array([0.1, -0.05, 0.2])
    q = Ellipsoid.create(c, np.full(3, 0.08), np.eye(3))

    def box_of(R, t):
        e, ok = project_ellipsoid(q, _P(K, R, t))
        assert bool(ok)
        return np.asarray(ellipse_bbox(e))

    eyes = [c + [1.2, 0, 0], c + [0, 1.1, 0.3], c + [-0.3, -0.2, 1.0], c + [0.5, 0.6, -0.7]]
    frames = _frames(eyes, c, box_of)
    rec = reconstruct_from_boxes(frames)
    np.testing.assert_allclose(rec.center, c, atol=1e-6)
    np.testing.assert_allclose(rec.axes, 0.08, atol=1e-6)
    labels, ok = project_labels(rec, frames)
    assert ok.all()
    # The projected labels' boxes are the input boxes.
    np.testing.assert_allclose(ellipse_bbox(labels), np.stack([f.box for f in frames]), atol=1e-4)


def test_evaluate_positions_exact_labels_give_zero_error(rng):
    q = Ellipsoid.create(np.zeros(3), np.array([0.1, 0.05, 0.04]), np.eye(3))
    eyes = rng.normal(size=(8, 3))
    eyes = eyes / np.linalg.norm(eyes, axis=1, keepdims=True) * rng.uniform(0.6, 1.2, (8, 1))
    frames = _frames(eyes, np.zeros(3), lambda R, t: BOX)
    labels, ok = project_labels(q, frames)
    assert ok.all()
    pts = rng.normal(size=(50, 3)) * 0.05
    R = np.stack([f.R for f in frames])
    r = evaluate_positions(labels, q, frames, R, pts, labels)
    assert r.valid.all()
    np.testing.assert_allclose(r.position_error, 0, atol=1e-7)
    np.testing.assert_allclose(r.proj_2d, 0, atol=1e-4)
    np.testing.assert_allclose(r.add, 0, atol=1e-7)
    np.testing.assert_allclose(r.iou, 1, atol=1e-6)
    # And the IoU it reports is the IoU of the ellipses it was given.
    shifted = type(labels)(labels.center + 3.0, labels.axes, labels.angle)
    r2 = evaluate_positions(shifted, q, frames, R, pts, labels)
    np.testing.assert_allclose(r2.iou, np.asarray(ellipse_iou(shifted, labels)), atol=1e-9)
    assert np.all(r2.position_error > 0)


def test_summarise_positions_counts_thresholds():
    r = PositionResult(
        position_error=np.array([0.01, 0.02, np.inf, 0.04]),
        proj_2d=np.array([1.0, 7.0, np.inf, 19.0]),
        add=np.array([0.005, 0.012, np.inf, 0.03]),
        iou=np.array([0.9, 0.8, 0.7, 0.6]),
        valid=np.array([True, True, False, True]),
    )
    m = summarise_positions(r, diameter=0.1)  # ADD thresholds 1, 1.5, 2.5 cm
    assert (m["proj_5"], m["proj_10"], m["proj_15"], m["proj_20"]) == (0.25, 0.5, 0.5, 0.75)
    assert (m["add_10"], m["add_15"], m["add_25"]) == (0.25, 0.5, 0.5)
    assert m["median_position_error_m"] == pytest.approx(0.03)
    assert m["mean_iou"] == pytest.approx(0.75)


def test_labelled_drops_frames_the_ellipsoid_is_not_in_front_of(rng):
    q = Ellipsoid.create(np.zeros(3), np.full(3, 0.05), np.eye(3))
    frames = _frames([[1.0, 0, 0], [0, 1.0, 0.2]], np.zeros(3), lambda R, t: BOX)
    # A third camera looking away from the object.
    R, t = look_at(np.array([0.0, 0, 1.0]), np.array([0.0, 0, 2.0]), up=(1.0, 0, 0))
    frames.append(_view(R, t, BOX, 2))
    kept, labels = labelled(q, frames)
    assert kept == frames[:2] and labels.center.shape == (2, 2)
    R0 = noisy_orientations(frames, [0, 1], 0.0)
    np.testing.assert_allclose(R0, np.stack([f.R for f in frames]), atol=1e-12)


def test_position_frames_survive_strict_json_per_seed():
    """Per-frame errors through JSON (a failed frame as null) and back, seeds concatenated."""
    import json

    from jaxell.metrics import PositionResult
    from jaxell.pipeline import position_frames_json, position_result_json

    rng = np.random.default_rng(0)
    runs = []
    for _ in range(2):
        v = [rng.uniform(0, 1, 5) for _ in range(4)]
        v[0][2] = np.inf
        runs.append(PositionResult(*v, np.isfinite(v[0])))
    stored = json.loads(json.dumps([position_frames_json(r) for r in runs], allow_nan=False))
    assert stored[0]["position_error_m"][2] is None
    back, seeds = position_result_json(stored)
    assert seeds == 2
    for field in ("position_error", "proj_2d", "add", "iou"):
        np.testing.assert_array_equal(
            getattr(back, field), np.concatenate([getattr(r, field) for r in runs])
        )
    np.testing.assert_array_equal(back.valid, np.isfinite(back.position_error))
