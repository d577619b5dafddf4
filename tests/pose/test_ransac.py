"""Localisation: each solver path on noise-free frames, robustness, degenerate frames."""

import dataclasses
import itertools
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxell.data.scene import SceneModel
from jaxell.detections import Detections, load_detections
from jaxell.geometry import Ellipse, Ellipsoid, ellipse_bbox, project_ellipsoid, projection_matrix
from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose.ransac import LocalizeConfig, localize, localize_batch
from jaxell.testing import CAMERA_K, camera_looking_at_scene, localization_frames

K = CAMERA_K
CFG = LocalizeConfig(dtype="float64", budget=256)


def scene_model(arrays):
    centers, axes, rots, cats = arrays
    return SceneModel(
        Ellipsoid(centers, axes, rots),
        cats,
        np.arange(len(cats)) + 10,
        {int(c): f"cat{c}" for c in np.unique(cats)},
        np.array([0.0, 0.0, 1.0]),
    )


@pytest.fixture(scope="module")
def world():
    arrays, frames = localization_frames(
        np.random.default_rng(11), 6, 4, noise_px=(0.0, 0.0), miss_rate=0.0, false_positives=(0, 0)
    )
    return scene_model(arrays), frames


def exact_detections(scene, R, t, keep):
    """Noise-free detections (the projections) of the objects ``keep``."""
    P = np.asarray(projection_matrix(K, R, t))
    q = scene.ellipsoids
    e, ok = project_ellipsoid(q, np.broadcast_to(P, (len(scene), 3, 4)))
    assert np.asarray(ok)[keep].all()
    M = int(np.bincount(scene.category_ids).max())
    rep = lambda x: np.repeat(np.asarray(x)[keep][:, None], M, axis=1)
    ell = Ellipse.create(rep(e.center), rep(e.axes), rep(e.angle))
    boxes = np.asarray(ellipse_bbox(e))[keep]
    return Detections(boxes, scene.category_ids[keep], np.ones(len(keep)), ell)


def test_p3p_path_exact_with_refinement(world):
    scene, frames = world
    for f in frames[:2]:
        det = f["detections"]
        res = localize(det, scene, K, config=CFG)
        assert res.ok and res.solver == "p3p"
        # P3P uses ellipse centres ↔ ellipsoid centres, an approximation: close, not exact.
        assert float(rotation_error_deg(res.R, f["R"])) < 2.0
        np.testing.assert_array_equal(res.inliers, scene.object_ids[f["truth"]])
        fine = localize(
            det, scene, K, config=LocalizeConfig(dtype="float64", budget=256, refine=True)
        )
        assert float(rotation_error_deg(fine.R, f["R"])) < 1e-5
        assert float(position_error(fine.R, fine.t, f["R"], f["t"])) < 1e-5
        assert fine.score < 1e-6  # every IoU is 1


def test_p2e_path_zero_roll(world):
    scene, _ = world
    rng = np.random.default_rng(5)
    solved = 0
    for _ in range(3):
        R, t = camera_looking_at_scene(rng, np.asarray(scene.ellipsoids.center), (5.0, 8.0))
        e, ok = project_ellipsoid(
            scene.ellipsoids, np.broadcast_to(np.asarray(projection_matrix(K, R, t)), (6, 3, 4))
        )
        vis = np.flatnonzero(
            np.asarray(ok)
            & (np.asarray(e.center) > 0).all(-1)
            & (np.asarray(e.center) < [640, 480]).all(-1)
        )
        if len(vis) < 2:
            continue
        det = exact_detections(scene, R, t, vis[:2])
        res = localize(det, scene, K, config=CFG)
        assert res.solver == "p2e"
        if res.ok:
            solved += (
                float(position_error(res.R, res.t, R, t)) < 1e-5
                and float(rotation_error_deg(res.R, R)) < 1e-4
            )
    assert solved >= 2


def test_p1e_path_with_known_orientation(world):
    scene, frames = world
    f = frames[0]
    keep = f["truth"][:1]
    det = exact_detections(scene, f["R"], f["t"], keep)
    res = localize(det, scene, K, orientation=f["R"], config=CFG)
    assert res.ok and res.solver == "p1e"
    assert float(position_error(res.R, res.t, f["R"], f["t"])) < 1e-6
    assert res.inliers[0] == scene.object_ids[keep[0]]
    no_orientation = localize(det, scene, K, config=CFG)
    assert not no_orientation.ok and "orientation" in no_orientation.reason


def test_minimal_sets_are_the_valid_triplets_and_choices():
    """``select_hypotheses`` against brute force over every triplet and candidate choice: all
    sets when they fit the budget, else a seeded subset of distinct valid ones."""
    from jaxell.pose import ransac

    rng = np.random.default_rng(4)
    D, M = 9, 3
    n_c = rng.integers(0, M + 1, D)
    cand = np.zeros((D, M), np.int32)
    for d in range(D):  # candidates of repeated categories share objects
        cand[d] = rng.choice(6, M, replace=False)
    cand_ok = np.arange(M)[None] < n_c[:, None]
    det_ok = n_c > 0
    brute = {
        (tuple(t), c)
        for t in itertools.combinations(range(D), 3)
        for c in itertools.product(range(M), repeat=3)
        if all(cand_ok[t[i], c[i]] for i in range(3))
        and len({cand[t[i], c[i]] for i in range(3)}) == 3
    }
    hyp, n = ransac.select_hypotheses(det_ok, cand, cand_ok, budget=len(brute) + 5)
    got = {(tuple(d), tuple(c)) for d, c in zip(hyp.dets[hyp.ok], hyp.choices[hyp.ok], strict=True)}
    assert n == len(brute) == hyp.ok.sum() and got == brute
    np.testing.assert_array_equal(hyp.objects[hyp.ok], cand[hyp.dets, hyp.choices][hyp.ok])
    assert n == ransac.count_hypotheses(det_ok, cand, cand_ok)
    for budget in (len(brute) // 2, len(brute) // 5):  # enumerated, then sampled by index
        sub, n_sub = ransac.select_hypotheses(det_ok, cand, cand_ok, budget, seed=3)
        rows = {
            (tuple(d), tuple(c)) for d, c in zip(sub.dets[sub.ok], sub.choices[sub.ok], strict=True)
        }
        assert sub.ok.sum() == budget == len(rows) and rows <= brute and n_sub >= budget
        again, _ = ransac.select_hypotheses(det_ok, cand, cand_ok, budget, seed=3)
        np.testing.assert_array_equal(again.dets, sub.dets)


def test_kernels_make_no_lapack_call(world):
    """Every solver's RANSAC kernel is free of LAPACK calls (``jaxell.hlo``: several in one
    XLA:CPU program can deadlock it; a jitted P2E had 115 and hung CI). Traced, not run."""
    import jax
    import jax.numpy as jnp

    from jaxell.pose import ransac

    scene, frames = world
    f = frames[0]
    dt = np.float64
    q, Kj = ransac._scene_arrays(scene, dt), jnp.asarray(K, dt)
    extra = {
        "p3p": None,
        "p2e": jnp.asarray(scene.up, dt),
        "p1e": jnp.asarray(f["R"], dt),
    }
    for solver, extra_arg in extra.items():
        frame = jax.tree.map(jnp.asarray, ransac.prepare_frame(f["detections"], scene, dt, 4))
        kernel = ransac._compiled(solver, CFG.top_k, CFG.prescore, False)
        if solver == "p3p":
            hyp, _ = ransac.select_hypotheses(frame.det_ok, frame.cand, frame.cand_ok, CFG.budget)
            args = (frame, jax.tree.map(jnp.asarray, hyp), q, Kj)
        else:
            args = (frame, q, Kj, extra_arg)
        assert "lapack" not in kernel.lower(*args).as_text(), solver


def test_robust_to_false_positives_and_repeated_categories():
    arrays, frames = localization_frames(np.random.default_rng(3), 10, 6)
    scene = scene_model(arrays)
    assert np.bincount(scene.category_ids).max() >= 2  # repeated categories
    correct = 0
    for f in frames:
        res = localize(f["detections"], scene, K, config=LocalizeConfig(budget=512))
        truth_ids = np.where(f["truth"] >= 0, scene.object_ids[np.maximum(f["truth"], 0)], -1)
        real = f["truth"] >= 0
        correct += res.ok and np.mean(res.inliers[real] == truth_ids[real]) >= 0.8
        if res.ok:
            assert float(rotation_error_deg(res.R, f["R"])) < 5.0
    assert correct >= 5


def test_degenerate_frames_report_reasons(world):
    scene, frames = world
    empty = Detections(np.zeros((0, 4)), np.zeros(0, int), np.zeros(0))
    r = localize(empty, scene, K, config=CFG)
    assert not r.ok and r.reason == "no detections"
    unknown = Detections([[10, 10, 50, 50]] * 3, [99, 99, 99], [1, 1, 1])
    r = localize(unknown, scene, K, config=CFG)
    assert not r.ok and "same-category" in r.reason
    with pytest.raises(ValueError, match="K must be"):
        localize(frames[0]["detections"], scene, np.eye(2), config=CFG)


def _giant_scene(semi_axis_m):
    """Three objects of three categories, 1.2–1.9 m apart, spheres of radius ``semi_axis_m``."""
    centers = np.array([[0.0, 0, 0], [1.5, 0, 0], [0, 1.2, 0.5]])
    q = Ellipsoid(centers, np.full((3, 3), semi_axis_m), np.broadcast_to(np.eye(3), (3, 3, 3)))
    return SceneModel(q, np.arange(3), np.arange(3) + 10, {0: "a", 1: "b", 2: "c"}, None)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_objects_that_cannot_be_in_front_are_rejected(dtype):
    """Every pose of the only minimal set puts the camera inside all three ellipsoids (P3P puts
    it within 5 m of their centres, checked with PoseLib; their radius is 50 m), so no object
    lies in front of the camera and the kernel must reject every hypothesis. The same frame
    with 30 cm objects is localised (the control)."""
    import poselib

    centers = np.array([[220.0, 200], [420, 230], [300, 330]])
    ell = Ellipse.create(centers[:, None], np.full((3, 1, 2), 40.0), np.zeros((3, 1)))
    det = Detections(np.asarray(ellipse_bbox(ell))[:, 0], [0, 1, 2], [1, 1, 1], ell)
    rays = np.concatenate([centers, np.ones((3, 1))], 1) @ np.linalg.inv(K).T
    X = np.asarray(_giant_scene(1.0).ellipsoids.center)
    poses = poselib.p3p(rays / np.linalg.norm(rays, axis=1, keepdims=True), X)
    assert poses
    for p in poses:
        assert np.linalg.norm(-p.R.T @ p.t - X, axis=1).max() < 5.0
    cfg = LocalizeConfig(dtype=dtype)
    r = localize(det, _giant_scene(50.0), K, config=cfg)
    assert not r.ok and "in front of the camera" in r.reason
    assert r.n_hypotheses == 1 and (r.inliers == -1).all()
    control = localize(det, _giant_scene(0.3), K, config=cfg)
    assert control.ok and control.n_hypotheses == 1


def test_prescore_ranks_like_exhaustive_scoring():
    """The Bhattacharyya pre-score only chooses which poses get the exact IoU; on frames with
    1–2 px noise (no false positives) the association it leads to is the one exhaustive exact
    scoring (``prescore=False``) finds, and so is the pose."""
    arrays, frames = localization_frames(
        np.random.default_rng(23), 6, 3, noise_px=(1.0, 2.0), false_positives=(0, 0)
    )
    scene = scene_model(arrays)
    for f in frames:
        fast = localize(f["detections"], scene, K, config=CFG)
        full = localize(f["detections"], scene, K, config=dataclasses.replace(CFG, prescore=False))
        assert fast.ok and full.ok
        np.testing.assert_array_equal(fast.inliers, full.inliers)
        np.testing.assert_array_equal(fast.inliers, scene.object_ids[f["truth"]])
        assert float(rotation_error_deg(fast.R, full.R)) < 1e-6
        assert fast.score == pytest.approx(full.score, abs=1e-9)


def test_batch_equals_frame_by_frame(world):
    scene, frames = world
    dets = [f["detections"] for f in frames]
    # Exhaustive (the budget holds every minimal set: at most 800 here), so that both see the
    # same hypotheses. (jit against eager is checked function by function in the solvers' and
    # the geometry's tests; running this whole kernel op by op took a minute.)
    cfg = LocalizeConfig(dtype="float64", budget=1024)
    one = [localize(d, scene, K, config=cfg) for d in dets]
    batch = localize_batch(dets, scene, K, config=cfg)
    for a, b in zip(one, batch, strict=True):
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_array_equal(a.inliers, b.inliers)


def test_sharded_over_two_cpu_devices(tmp_path):
    script = textwrap.dedent(
        """
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        from tests.pose.test_ransac import scene_model
        from jaxell.pose.ransac import LocalizeConfig, localize_batch
        from jaxell.testing import CAMERA_K, localization_frames
        assert len(jax.devices()) == 2, jax.devices()
        arrays, frames = localization_frames(np.random.default_rng(2), 6, 4)
        scene = scene_model(arrays)
        dets = [f["detections"] for f in frames]
        cfg = LocalizeConfig(budget=128)
        mesh = Mesh(np.array(jax.devices()), ("frames",))
        sharded = localize_batch(dets, scene, CAMERA_K, config=cfg,
                                 sharding=NamedSharding(mesh, PartitionSpec("frames")))
        plain = localize_batch(dets, scene, CAMERA_K, config=cfg)
        for a, b in zip(sharded, plain):
            # float32: the two programs round differently (~1e-5).
            assert np.allclose(a.R, b.R, atol=1e-4) and (a.inliers == b.inliers).all()
        print("OK", len(sharded))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-c", script],
        env=env,
        capture_output=True,
        text=True,
        cwd=root,
        timeout=360,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK 4" in out.stdout


def test_detections_json(tmp_path):
    p = tmp_path / "dets.json"
    p.write_text(
        '[{"file_name": "a.png", "detections": '
        '[{"category_id": 3, "score": 0.9, "bbox": [10, 20, 30, 40]}]},'
        ' {"file_name": "b.png", "detections": []}]'
    )
    d = load_detections(p)
    np.testing.assert_allclose(d["a.png"].boxes, [[10, 20, 40, 60]])  # xywh → xyxy
    assert len(d["b.png"]) == 0
    p.write_text('[{"file_name": "a.png", "detections": [{"score": 1, "bbox": [1, 2, 3, 4]}]}]')
    with pytest.raises(ValueError, match=r"dets\.json: entry 0, detection 0: bad or missing field"):
        load_detections(p)
    with pytest.raises(FileNotFoundError, match="detections file not found"):
        load_detections(tmp_path / "missing.json")
