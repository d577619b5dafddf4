"""Bad input to ``jaxell.pose`` (``localize``, ``localize_batch``, ``LocalizeConfig``, ``p3p``)
and float32 far from the origin.

The validation cases are refused before any kernel runs (no compilation). The re-centring test
localises one geo-referenced frame: in float32, the answer must be the float64 one, while the
same kernels without re-centring (the internal ``_localize``) miss by decimetres.
"""
# ruff: noqa: E501  (one case per line: the tables read as tables)

import dataclasses

import numpy as np
import pytest

from jaxell.data.scene import SceneModel
from jaxell.detections import Detections
from jaxell.geometry import Ellipse, Ellipsoid, project_ellipsoid, projection_matrix
from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose import p3p, ransac
from jaxell.pose.ransac import LocalizeConfig, localize, localize_batch
from jaxell.testing import CAMERA_K, localization_frames

K = CAMERA_K


@pytest.fixture(scope="module")
def world():
    (centers, axes, rots, cats), frames = localization_frames(
        np.random.default_rng(11), 6, 2, noise_px=(0.0, 0.0), miss_rate=0.0, false_positives=(0, 0)
    )
    scene = SceneModel(Ellipsoid(centers, axes, rots), cats, np.arange(6) + 10,
                       {int(c): f"cat{c}" for c in np.unique(cats)}, np.array([0.0, 0.0, 1.0]))  # fmt: skip
    return scene, frames


CONFIG_CASES = [
    ({"budget": 0}, r"LocalizeConfig\.budget must be an integer >= 1, got 0"),
    ({"budget": 10.5}, r"LocalizeConfig\.budget must be an integer >= 1, got 10\.5"),
    ({"top_k": 0}, r"LocalizeConfig\.top_k must be an integer >= 1, got 0"),
    ({"dtype": "banana"}, r"LocalizeConfig\.dtype must be 'float32' or 'float64', got 'banana'"),
    ({"dtype": "float16"}, r"LocalizeConfig\.dtype must be 'float32' or 'float64', got 'float16'"),
    ({"inlier_iou": 2.0}, r"LocalizeConfig\.inlier_iou must be in \[0, 1\], got 2\.0"),
    ({"refine": "yes"}, r"LocalizeConfig\.refine must be True or False, got 'yes'"),
    ({"seed": 1.5}, r"LocalizeConfig\.seed must be an integer, got 1\.5"),
]


@pytest.mark.parametrize("kwargs, message", CONFIG_CASES)
def test_localize_config(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LocalizeConfig(**kwargs)


def _call_cases():
    """(name, f(scene, detections) -> None, message); each must raise before any work."""
    R2 = 2 * np.eye(3)
    return [
        (
            "K zeros",
            lambda s, d: localize(d, s, np.zeros((3, 3))),
            r"K must be \[\[fx, s, cx\], \[0, fy, cy\], \[0, 0, 1\]\] with fx, fy > 0",
        ),
        (
            "K fx < 0",
            lambda s, d: localize(d, s, K * [[-1, 1, 1], [1, 1, 1], [1, 1, 1]]),
            r"K must be .*fx, fy > 0, got \[\[-",
        ),
        (
            "K 2x2",
            lambda s, d: localize(d, s, np.eye(2)),
            r"K must be a finite 3x3 matrix, got float64 \(2, 2\)",
        ),
        ("K NaN", lambda s, d: localize(d, s, K * np.nan), r"K must be a finite 3x3 matrix"),
        (
            "K strings",
            lambda s, d: localize(d, s, K.astype(str)),
            r"K must be a finite 3x3 matrix, got <U",
        ),
        (
            "orientation 2R",
            lambda s, d: localize(d, s, K, orientation=R2),
            r"orientation must be a rotation matrix .*det = 8\.000",
        ),
        (
            "orientation shape",
            lambda s, d: localize(d, s, K, orientation=np.stack([np.eye(3)] * 2)),
            r"orientation must be one 3x3 rotation, got \(2, 3, 3\)",
        ),
        (
            "empty scene",
            lambda s, d: localize(
                d,
                dataclasses.replace(
                    s,
                    ellipsoids=Ellipsoid(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3))),
                    category_ids=[],
                    object_ids=[],
                ),
                K,
            ),
            r"scene has no objects",
        ),
        (
            "scene a dict",
            lambda s, d: localize(d, {"ellipsoids": 1}, K),
            r"scene must be a jaxell SceneModel, got dict",
        ),
        (
            "detections a list",
            lambda s, d: localize([d], s, K),
            r"detections must be jaxell Detections, got list",
        ),
        (
            "config a dict",
            lambda s, d: localize(d, s, K, config={"budget": 8}),
            r"config must be a LocalizeConfig, got dict",
        ),
        (
            "too few ellipses",
            lambda s, d: localize(dataclasses.replace(d, ellipses=d.ellipses[:, :1]), s, K),
            r"detections\.ellipses has 1 hypotheses per detection, but detection \d's category \d has [2-9] instances",
        ),
        (
            "batch empty",
            lambda s, d: localize_batch([], s, K),
            r"frames must be a non-empty list of Detections",
        ),
        (
            "batch not a list",
            lambda s, d: localize_batch(d, s, K),
            r"frames must be a non-empty list of Detections",
        ),
        (
            "batch item",
            lambda s, d: localize_batch([d, "x"], s, K),
            r"frames\[1\] must be jaxell Detections, got str",
        ),
        ("batch K", lambda s, d: localize_batch([d], s, np.zeros((3, 3))), r"K must be \[\[fx"),
        (
            "batch < 3 usable",
            lambda s, d: localize_batch(
                [Detections(d.boxes[:2], d.categories[:2], d.scores[:2], d.ellipses[:2])], s, K
            ),
            r"frames \[0\] have fewer",
        ),
    ]


@pytest.mark.parametrize("case", _call_cases(), ids=lambda c: c[0])
def test_localize_arguments(world, case, monkeypatch):
    scene, frames = world
    # Any kernel call would be work done on bad input: make it an error.
    monkeypatch.setattr(ransac, "_compiled", lambda *a, **k: pytest.fail("kernel reached"))
    _, call, message = case
    with pytest.raises(ValueError, match=message):
        call(scene, frames[0]["detections"])


def test_a_nan_predicted_ellipse_is_refused_by_name(world):
    """Before: the frame failed as 'no hypothesis gave a pose with its objects in front'."""
    _, frames = world
    d = frames[0]["detections"]
    center = np.asarray(d.ellipses.center).copy()
    center[2, 1] = np.nan
    with pytest.raises(
        ValueError, match=r"Detections\.ellipses\.center has non-finite values at \(2, 1, 0\)"
    ):
        Detections(
            d.boxes, d.categories, d.scores, Ellipse(center, d.ellipses.axes, d.ellipses.angle)
        )


P3P_CASES = [
    (lambda y, X: p3p(y * np.nan, X), r"bearings has non-finite values"),
    (
        lambda y, X: p3p(y * [[1], [0], [1]], X),
        r"bearings must be non-zero rays; the ray at index \(1,\) is zero",
    ),
    (lambda y, X: p3p(y, X[:2]), r"points must have shape \(\.\.\., 3, 3\), got \(2, 3\)"),
    (
        lambda y, X: p3p(np.stack([y] * 2), np.stack([X] * 3)),
        r"bearings \(2, 3, 3\) and points \(3, 3, 3\) have incompatible batch shapes",
    ),
    (lambda y, X: p3p(y.astype(str), X), r"bearings must be numeric"),
    (lambda y, X: p3p(y, X, n_cubic=-1), r"n_cubic must be an integer >= 0, got -1"),
]


@pytest.mark.parametrize("call, message", P3P_CASES)
def test_p3p_arguments(call, message):
    y = np.array([[0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [-0.1, -0.1, 1.0]])
    X = np.array([[0.5, 0.0, 5.0], [0.0, 0.5, 5.0], [-0.5, -0.5, 5.0]])
    with pytest.raises(ValueError, match=message):
        call(y, X)


def test_float32_projection_far_from_the_origin_is_refused():
    """At 1e8 m float32 cannot hold a 0.3 m ellipsoid: it was 'valid' and 351 px off."""
    far = np.array([1e8, 0.0, 5.0])
    q = Ellipsoid(far[None], np.full((1, 3), 0.3), np.eye(3)[None])
    R = np.eye(3)
    P = np.asarray(projection_matrix(K, R, -R @ (far - [0, 0, 5.0])), np.float64)
    e, ok = project_ellipsoid(q, P[None])  # float64 (the test config enables x64): fine
    assert bool(ok[0]) and np.allclose(e.center, K[:2, 2], atol=1e-6)
    q32 = Ellipsoid(*(np.asarray(x, np.float32) for x in (q.center, q.axes, q.rotation)))
    with pytest.raises(ValueError, match=r"float32 cannot project this ellipsoid: its coordinates"):
        project_ellipsoid(q32, P[None].astype(np.float32))


def test_geo_referenced_scene_gives_the_float64_answer_in_float32(world):
    """A scene in UTM-like coordinates (4.5e5, 5.4e6, 120 m): the default float32 localisation
    must find the camera the float64 one finds, to well within the noise-free P3P error."""
    scene, frames = world
    f = frames[0]
    offset = np.array([451_234.5, 5_432_109.25, 120.0])
    utm = dataclasses.replace(
        scene,
        ellipsoids=Ellipsoid(
            scene.ellipsoids.center + offset, scene.ellipsoids.axes, scene.ellipsoids.rotation
        ),
    )
    R, t = f["R"], f["t"] - f["R"] @ offset  # the same camera in UTM coordinates
    cfg32 = LocalizeConfig(budget=256)
    got = localize(f["detections"], utm, K, config=cfg32)
    ref = localize(f["detections"], utm, K, config=dataclasses.replace(cfg32, dtype="float64"))
    assert got.ok and ref.ok
    err32 = float(position_error(got.R, got.t, R, t))
    err64 = float(position_error(ref.R, ref.t, R, t))
    # Without re-centring, the same float32 kernels on the UTM scene.
    raw = ransac._localize(f["detections"], utm, K, None, cfg32, np.dtype(np.float32))
    err_raw = float(position_error(raw.R, raw.t, R, t)) if raw.ok else np.inf
    print(f"UTM scene: camera error float32 {err32:.4f} m, float64 {err64:.4f} m, "
          f"float32 without re-centring {err_raw:.3f} m")  # fmt: skip
    assert abs(err32 - err64) < 1e-3 and err32 < 0.1
    assert float(rotation_error_deg(got.R, ref.R)) < 0.05
    assert err_raw > 0.1  # what re-centring fixes


def test_a_scene_float32_cannot_hold_is_refused(world):
    scene, frames = world
    c = scene.ellipsoids.center.copy()
    c[0] += [3e6, 0.0, 0.0]  # one object 3000 km away from the others
    wide = dataclasses.replace(
        scene, ellipsoids=Ellipsoid(c, scene.ellipsoids.axes, scene.ellipsoids.rotation)
    )
    with pytest.raises(
        ValueError,
        match=r"float32 cannot hold that to 1 % of an object \(use LocalizeConfig\(dtype='float64'\)\)",
    ):
        localize(frames[0]["detections"], wide, K)
