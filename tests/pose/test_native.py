"""The native (C++ through XLA's FFI) kernels of the P3P RANSAC against independent truths:
known poses, shapely polygons, a plain-Python greedy matching, BC = 1 for exact projections;
and against their JAX twins (``p3p``, ``ellipse_iou``, ``_greedy``, ``_prescore``)."""

import dataclasses
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from scipy.spatial.transform import Rotation

from jaxell import native as library
from jaxell.geometry import Ellipse, ellipse_iou
from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose import native, ransac
from jaxell.pose.p3p import p3p
from jaxell.pose.ransac import LocalizeConfig, localize
from jaxell.testing import CAMERA_K, localization_frames

pytestmark = pytest.mark.skipif(
    not native.available(), reason=f"native kernels unavailable: {native.unavailable_reason()}"
)


def p3p_problems(n, seed, dtype):
    """Bearings and points of ``n`` problems with known poses ``R (n, 3, 3)``, ``t (n, 3)``."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3, 3)) * 2.0
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.normal(size=(n, 3)) + np.array([0.0, 0.0, 8.0])
    Xc = np.einsum("nij,nkj->nki", R, X) + t[:, None]
    keep = (Xc[..., 2] > 0.5).all(1)  # in front of the camera
    y = Xc / np.linalg.norm(Xc, axis=-1, keepdims=True)
    return y[keep].astype(dtype), X[keep].astype(dtype), R[keep], t[keep]


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-7), (np.float32, 2e-3)])
def test_p3p_native_finds_the_true_pose_and_agrees_with_jax(dtype, tol):
    y, X, R, t = p3p_problems(400, 3, dtype)
    Rn, tn, vn = (np.asarray(a) for a in jax.jit(native.p3p_native)(y, X))
    Rj, tj, vj = (np.asarray(a) for a in jax.jit(p3p)(y, X))
    assert Rn.shape == (len(y), 4, 3, 3) and tn.shape == (len(y), 4, 3) and vn.dtype == bool
    err = np.where(vn, np.abs(Rn - R[:, None]).max((-1, -2)), np.inf).min(1)
    assert (err < tol).mean() >= 0.99
    assert np.isfinite(Rn[vn]).all() and np.isfinite(tn[vn]).all()
    # Invalid slots hold the identity and zero, as p3p's do.
    np.testing.assert_array_equal(Rn[~vn], np.broadcast_to(np.eye(3), Rn[~vn].shape))
    np.testing.assert_array_equal(tn[~vn], 0)
    # The same solutions as p3p's, up to their order (rounding may swap the two lines).
    assert (vn.sum(1) == vj.sum(1)).mean() >= 0.99
    gap = np.abs(Rn[:, :, None] - Rj[:, None]).max((-1, -2))  # (n, 4 native, 4 jax)
    gap = np.where(vj[:, None], gap, np.inf).min(-1)[vn]
    assert (gap < tol).mean() >= 0.99


def test_p3p_native_rejects_what_p3p_rejects():
    y, X, _, _ = p3p_problems(8, 5, np.float64)
    collinear = X.copy()
    collinear[:, 2] = 2 * collinear[:, 1] - collinear[:, 0]
    behind = y.copy()
    behind[:, :, 2] *= -1  # rays with z < 0
    for yy, xx in ((y, collinear), (behind, X)):
        assert not np.asarray(native.p3p_native(yy, xx)[2]).any()
        assert not np.asarray(p3p(yy, xx)[2]).any()
    assert np.asarray(native.p3p_native(y, X)[2]).any(1).all()  # the untouched ones solve


def test_p3p_native_batches_and_vmaps():
    """Batch shapes and ``vmap`` only reshape the problems (the kernel sees a flat batch)."""
    y, X, _, _ = p3p_problems(12, 7, np.float64)
    flat = [np.asarray(a) for a in native.p3p_native(y, X)]
    shaped = native.p3p_native(y.reshape(3, 4, 3, 3), X.reshape(3, 4, 3, 3))
    mapped = jax.vmap(native.p3p_native)(y.reshape(3, 4, 3, 3), X.reshape(3, 4, 3, 3))
    for a, b, c in zip(flat, shaped, mapped, strict=True):
        np.testing.assert_array_equal(a, np.asarray(b).reshape(a.shape))
        np.testing.assert_array_equal(a, np.asarray(c).reshape(a.shape))


def polygon(c, ax, angle, n=2000):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    u = np.stack([ax[0] * np.cos(t), ax[1] * np.sin(t)], -1)
    Rm = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return shapely.Polygon(c + u @ Rm.T)


def random_pairs(rng, P, O, D, M):
    """Projections ``(P, O)`` and ellipses ``(D, M)`` near them, so that most pairs overlap."""
    base = rng.uniform(100, 500, size=(O, 2))
    proj = Ellipse(
        base[None] + rng.normal(0, 8, size=(P, O, 2)),
        rng.uniform(10, 60, size=(P, O, 2)),
        rng.uniform(-np.pi, np.pi, size=(P, O)),
    )
    cand = rng.integers(0, O, size=(D, M)).astype(np.int32)
    E = Ellipse(
        base[cand] + rng.normal(0, 15, size=(D, M, 2)),
        rng.uniform(10, 60, size=(D, M, 2)),
        rng.uniform(-np.pi, np.pi, size=(D, M)),
    )
    return proj, cand, E


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_pair_iou_native_against_shapely_and_ellipse_iou(dtype):
    rng = np.random.default_rng(1)
    P, O, D, M = 6, 5, 4, 3  # 6 poses: two chunks of the thread pool's grain (4)
    proj, cand, E = random_pairs(rng, P, O, D, M)
    vis = rng.random((P, O)) > 0.2
    pair_ok = rng.random((D, M)) > 0.2
    cast = lambda e: jax.tree.map(lambda x: np.asarray(x, dtype), e)
    got = np.asarray(native.pair_iou_native(cast(proj), vis, cast(E), cand, pair_ok))
    assert got.shape == (P, D, M) and got.dtype == dtype
    tol = 1e-3 if dtype == np.float64 else 2e-3  # the 2000-gon's own error ~1e-5
    overlapping = 0
    for p in range(P):
        for d in range(D):
            for m in range(M):
                o = cand[d, m]
                if not (pair_ok[d, m] and vis[p, o]):
                    assert got[p, d, m] == 0
                    continue
                a = polygon(proj.center[p, o], proj.axes[p, o], proj.angle[p, o])
                b = polygon(E.center[d, m], E.axes[d, m], E.angle[d, m])
                truth = a.intersection(b).area / a.union(b).area
                overlapping += truth > 0.05
                assert got[p, d, m] == pytest.approx(truth, abs=tol)
    assert overlapping >= 8  # the check is not only on disjoint pairs
    twin = ellipse_iou(
        jax.tree.map(lambda x: x[:, cand], cast(proj)),
        jax.tree.map(lambda x: np.broadcast_to(x, (P,) + x.shape), cast(E)),
    )
    mask = pair_ok[None] & np.take_along_axis(vis, cand.reshape(1, -1), 1).reshape(P, D, M)
    np.testing.assert_allclose(got[mask], np.asarray(twin)[mask], atol=10 * np.finfo(dtype).eps)


def greedy_reference(sim, cand, valid):
    """The matching in plain Python: repeatedly take the best remaining (detection, object)."""
    P, D, M = sim.shape
    assign, matched = np.full((P, D), -1), np.zeros((P, D))
    for p in range(P):
        s = np.where(valid, sim[p], 0.0)
        used_d, used_o = set(), set()
        while True:
            best = max(
                ((s[d, m], -(d * M + m), d, m) for d in range(D) for m in range(M)
                 if d not in used_d and cand[d, m] not in used_o),
                default=None,
            )  # fmt: skip
            if best is None or best[0] <= 0:
                break
            _, _, d, m = best
            assign[p, d], matched[p, d] = cand[d, m], s[d, m]
            used_d.add(d)
            used_o.add(cand[d, m])
    return assign, matched


def test_greedy_native_against_plain_python_and_jax():
    rng = np.random.default_rng(4)
    P, D, M, O = 6, 7, 3, 6
    # Quantised similarities: ties, broken towards the first (detection, candidate) as argmax.
    sim = np.round(rng.random((P, D, M)) * 4) / 4
    cand = rng.integers(0, O, size=(D, M)).astype(np.int32)
    valid = rng.random((D, M)) > 0.15
    a, m = (np.asarray(x) for x in native.greedy_native(sim, cand, valid))
    ra, rm = greedy_reference(sim, cand, valid)
    np.testing.assert_array_equal(a, ra)
    np.testing.assert_allclose(m, rm)
    ja, jm = ransac._greedy(jnp.asarray(sim), jnp.asarray(cand), valid[None])
    np.testing.assert_array_equal(a, np.asarray(ja))
    np.testing.assert_array_equal(m, np.asarray(jm))
    # No candidates at all: nothing matched.
    a0, m0 = native.greedy_native(
        np.zeros((2, 3, 0)), np.zeros((3, 0), np.int32), np.zeros((3, 0), bool)
    )
    np.testing.assert_array_equal(np.asarray(a0), -1)


@pytest.fixture(scope="module")
def frames():
    arrays, frames = localization_frames(np.random.default_rng(31), 8, 3, noise_px=(0.0, 0.0))
    from tests.pose.test_ransac import scene_model

    return scene_model(arrays), frames


@pytest.mark.parametrize("dt,tol", [(np.float64, 1e-9), (np.float32, 2e-4)])
def test_prescore_native_is_zero_at_the_truth_and_agrees_with_jax(frames, dt, tol):
    scene, fs = frames
    q = ransac._scene_arrays(scene, dt)
    for f in fs:
        det = f["detections"]
        frame = ransac.prepare_frame(det, scene, dt, ransac.padded_count(len(det), 3))
        hyp, _ = ransac.select_hypotheses(frame.det_ok, frame.cand, frame.cand_ok, 256)
        centers = frame.E.center[hyp.dets, hyp.choices]
        Kd = np.asarray(CAMERA_K, dt)
        Rs, ts, v = p3p(ransac._bearings(jnp.asarray(centers), Kd), q.center[hyp.objects])
        poses = ransac._Poses(
            jnp.concatenate([Rs.reshape(-1, 3, 3), jnp.asarray(f["R"], dt)[None]]),
            jnp.concatenate([ts.reshape(-1, 3), jnp.asarray(f["t"], dt)[None]]),
            jnp.concatenate([(v & hyp.ok[:, None]).reshape(-1), jnp.ones(1, bool)]),
            jnp.concatenate([jnp.repeat(hyp.objects, 4, axis=0), hyp.objects[:1]]),
        )
        got = np.asarray(native.prescore_native(
            *poses, q, Kd, frame.E, frame.det_ok, frame.cand, frame.cand_ok
        ))  # fmt: skip
        twin = np.asarray(ransac._prescore(poses, frame, q, jnp.asarray(Kd)))
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(twin))
        fin = np.isfinite(got)
        assert fin.sum() > 10
        np.testing.assert_allclose(got[fin], twin[fin], atol=tol)
        # Exact ellipses, true pose: every detection's best BC is 1 (but for false positives).
        n_fp = int((f["truth"] < 0).sum()) if "truth" in f else 0
        assert got[-1] <= n_fp + 1e3 * tol


def test_localize_native_and_xla_agree(frames):
    scene, fs = frames
    for dtype in ("float64", "float32"):
        cfg = LocalizeConfig(dtype=dtype, budget=256)
        for f in fs:
            a = localize(f["detections"], scene, CAMERA_K, config=cfg)
            b = localize(
                f["detections"], scene, CAMERA_K, config=dataclasses.replace(cfg, kernels="xla")
            )
            assert a.ok and b.ok
            np.testing.assert_array_equal(a.inliers, b.inliers)
            # float32: the two P3P implementations round differently (~1e-4 in R).
            f32 = dtype == "float32"
            assert a.score == pytest.approx(b.score, abs=2e-3 if f32 else 1e-9)
            assert float(rotation_error_deg(a.R, b.R)) < (0.02 if f32 else 1e-6)
            assert float(position_error(a.R, a.t, f["R"], f["t"])) < 0.5


def test_config_and_build_errors(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="kernels must be 'auto', 'native' or 'xla', got 'gpu'"):
        LocalizeConfig(kernels="gpu")
    assert LocalizeConfig(kernels="native").use_native()
    assert not LocalizeConfig(kernels="xla").use_native()
    monkeypatch.setattr(library, "_compiler", lambda: None)  # the build is jaxell.native's
    with pytest.raises(native.NativeBuildError, match="no C.. compiler found"):
        native.build(tmp_path / "a")
    monkeypatch.undo()
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    with pytest.raises(native.NativeBuildError, match="not private to this user"):
        native.build(shared)
    private = tmp_path / "private"
    private.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(private)
    with pytest.raises(native.NativeBuildError, match="not private to this user"):
        native.build(tmp_path / "link")  # a symbolic link could be swapped after the check
    # A fresh folder builds (the compiler runs) and a second call reuses the library.
    lib = native.build(tmp_path / "fresh")
    assert lib.exists() and native.build(tmp_path / "fresh") == lib
    assert not [p for p in (tmp_path / "fresh").iterdir() if p != lib]  # no temporary left


@pytest.mark.skipif(shutil.which("c++") is None, reason="no c++")
def test_bad_source_gives_the_compiler_message(tmp_path, monkeypatch):
    bad = tmp_path / "bad.cc"
    bad.write_text("this is not C++\n")
    monkeypatch.setattr(library, "_SOURCES", (bad,))
    with pytest.raises(native.NativeBuildError, match="failed"):
        native.build(tmp_path / "out")


def test_minimal_sets_in_c_are_numpys():
    """The C enumeration gives ``select_hypotheses`` the NumPy path's sets, in its order, on
    frames below, between and above the budget's thresholds (exhaustive, subset of all,
    rejection-sampled indices)."""
    seen = set()
    for n_obj in (5, 10, 20):
        from tests.pose.test_ransac import scene_model

        arrays, fs = localization_frames(np.random.default_rng(n_obj), n_obj, 6)
        scene = scene_model(arrays)
        for f in fs:
            frame = ransac.prepare_frame(f["detections"], scene, np.float32)
            total = ransac._set_index(frame.det_ok, frame.cand_ok).total
            for budget in (16, 256, 1024):
                seen.add(0 if total <= budget else 1 if total <= 2 * budget else 2)
                args = (frame.det_ok, frame.cand, frame.cand_ok, budget, 3)
                a, na = ransac.select_hypotheses(*args, native=False)
                b, nb = ransac.select_hypotheses(*args, native=True)
                assert na == nb
                for x, y in zip(a, b, strict=True):
                    np.testing.assert_array_equal(x, y)
    assert seen == {0, 1, 2}
    with pytest.raises(ValueError, match="outside"):
        native.minimal_sets(np.array([2, 2, 2]), np.zeros((3, 2), np.int32), np.array([8]))
    with pytest.raises(ValueError, match=r"n_cand must be in \[0, 2\]"):
        native.minimal_sets(np.array([2, 3, 2]), np.zeros((3, 2), np.int32))
