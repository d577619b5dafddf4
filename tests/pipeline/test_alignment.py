"""A reconstruction's frame against the truth's, on known answers: the cameras of a known
similarity give back that similarity with zero residuals; identical ellipsoids score no error
and an IoU of 1; a known shift and scaling score their size."""

import numpy as np
import pytest

from jaxell.data import CalibratedImage, SceneModel
from jaxell.data.bop import BopObject
from jaxell.geometry import Ellipsoid, look_at, similarity_camera
from jaxell.pipeline import (
    align_cameras,
    alignment_table,
    reconstruction_errors,
    reconstruction_table,
    truth_cameras,
)
from jaxell.testing import (
    CAMERA_K,
    SIMILARITY,
    bop_frame,
    pose_in_frame,
    random_rotations,
    room_scene,
)

S0, R0, T0 = SIMILARITY
_frame = bop_frame


def _loop(n, radius=8.0):
    """``n`` cameras on a circle around the origin, looking at it (all objects in front)."""
    out = []
    for a in np.linspace(0, np.pi, n):
        R, t = look_at(np.array([radius * np.cos(a), radius * np.sin(a), 1.5]), np.zeros(3))
        out.append((R, t))
    return out


def _in_sfm_frame(cam: CalibratedImage, name=None) -> CalibratedImage:
    """The camera in the frame where the truth is ``X_t = S0 R0 X + T0``."""
    R, t = pose_in_frame(cam.R, cam.t)
    return CalibratedImage(name or cam.name, cam.K, R, t, cam.width, cam.height, cam.path)


def test_truth_cameras_are_the_frames_poses_named_by_file():
    frames = [_frame(i, R, t) for i, (R, t) in enumerate(_loop(3))]
    cams = truth_cameras(frames)
    assert list(cams) == ["000000.png", "000001.png", "000002.png"]
    for f in frames:
        c = cams[f.image_path.name]
        np.testing.assert_array_equal(c.R, f.R_w2c)
        np.testing.assert_array_equal(c.t, f.t_w2c)
        np.testing.assert_array_equal(c.K, CAMERA_K)
        assert c.path == f.image_path and (c.width, c.height) == (640, 480)
    assert frames[0].calibrated().name == "000001/rgb/000000.png"  # the default name is kept


def test_alignment_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    Rs = random_rotations(rng, (7,))
    C = rng.normal(0, 3, (7, 3))
    truth = {
        f"{i}.png": CalibratedImage(f"{i}.png", CAMERA_K, Rs[i], -Rs[i] @ C[i], 640, 480)
        for i in range(7)
    }
    sfm = {n: _in_sfm_frame(c) for n, c in truth.items()}
    K = CAMERA_K.copy()
    K[0, 0] += 1.5
    sfm["3.png"] = CalibratedImage("3.png", K, sfm["3.png"].R, sfm["3.png"].t, 640, 480)
    (s, R, t), stats = align_cameras(sfm, truth)
    assert s == pytest.approx(S0, rel=1e-12)
    np.testing.assert_allclose(R, R0, atol=1e-12)
    np.testing.assert_allclose(t, T0, atol=1e-12)
    assert stats["scale_sfm_to_m"] == pytest.approx(S0, rel=1e-12)
    for k in ("centre_residual_rms_m", "centre_residual_max_m"):
        assert stats[k] < 1e-12
    assert stats["scale_error_median"] < 1e-12 and stats["scale_error_max"] < 1e-12
    assert stats["rotation_residual_median_deg"] < 1e-5
    assert stats["intrinsics_error_max_px"] == pytest.approx(1.5)
    # The aligned cameras are the true ones.
    for n, c in sfm.items():
        Ra, Ca = similarity_camera(c.R, c.t, s, R, t)
        np.testing.assert_allclose(Ra, truth[n].R, atol=1e-12)
        np.testing.assert_allclose(Ca, truth[n].center, atol=1e-12)
    table = alignment_table(
        {**stats, "registered": 7, "train_images": 8, "registration_rate": 7 / 8}
    )
    assert len(table) == 3 and table[2].startswith("| 7/8 | 0.88 | 0.3700 |")


def test_close_cameras_give_no_scale_error():
    """Pairs of cameras under 10 cm apart carry no scale ratio: none at all gives 0."""
    centres = 0.02 * np.array([[0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    truth = {f"{i}": CalibratedImage(f"{i}", CAMERA_K, np.eye(3), -c, 640, 480)
             for i, c in enumerate(centres)}  # fmt: skip
    _, stats = align_cameras(truth, truth)
    assert stats["scale_error_median"] == 0.0 and stats["scale_error_max"] == 0.0


def _scene_and_frames():
    rng = np.random.default_rng(1)
    centers, axes, rotations, _ = room_scene(rng, 3)
    q = Ellipsoid(centers, axes, rotations)
    scene = SceneModel(q, np.array([4, 4, 9]), np.array([0, 1, 2]), {4: "chair", 9: "tv"})
    eye, zero = np.eye(3), np.zeros(3)
    frames = []
    for i, (R, t) in enumerate(_loop(4)):
        # Object 1 is barely visible in frame 0; object 2 is absent from frame 3.
        vis = {0: 0.9, 1: 0.1 if i == 0 else 0.6, 2: 0.8}
        objs = [BopObject(int(scene.category_ids[k]), k, eye, zero, visib_fract=vis[k])
                for k in range(3) if not (k == 2 and i == 3)]  # fmt: skip
        frames.append(_frame(i, R, t, objs))
    return scene, frames


def test_identical_ellipsoids_have_no_error_and_iou_one():
    scene, frames = _scene_and_frames()
    q = scene.ellipsoids
    out = reconstruction_errors(q, q, scene, frames, {4: "chair", 9: "tv"}, 0.3)
    assert list(out) == ["0", "1", "2"]
    assert [e["name"] for e in out.values()] == ["chair", "chair", "tv"]
    assert [e["test_views"] for e in out.values()] == [4, 3, 3]
    for n, e in enumerate(out.values()):
        assert e["centre_error_m"] == 0.0 and e["axis_error_m"] == 0.0
        assert e["axis_error_rel"] == 0.0
        assert e["projection_iou_mean"] == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(e["axes_truth_m"], np.sort(np.asarray(q.axes[n])))
    table = reconstruction_table(out)
    assert (
        len(table) == 2 + 3 and table[2] == "| 0 | chair | 0.0000 | 0.0000 | 0.0000 | 1.0000 | 4 |"
    )


def test_a_known_shift_and_scaling_score_their_size():
    scene, frames = _scene_and_frames()
    q = scene.ellipsoids
    moved = Ellipsoid(
        np.asarray(q.center) + np.array([0.03, 0.04, 0.0]), 1.1 * np.asarray(q.axes), q.rotation
    )
    out = reconstruction_errors(moved, q, scene, frames, {4: "chair", 9: "tv"}, 0.3)
    for n, e in enumerate(out.values()):
        assert e["centre_error_m"] == pytest.approx(0.05, rel=1e-12)
        assert e["axis_error_rel"] == pytest.approx(0.1, rel=1e-12)
        assert e["axis_error_m"] == pytest.approx(0.1 * np.max(q.axes[n]), rel=1e-12)
        assert 0.3 < e["projection_iou_mean"] < 1 - 1e-3
    # No view where the object is visible enough: no IoU.
    out = reconstruction_errors(moved, q, scene, frames, {4: "chair", 9: "tv"}, 0.95)
    assert all(e["test_views"] == 0 and np.isnan(e["projection_iou_mean"]) for e in out.values())
