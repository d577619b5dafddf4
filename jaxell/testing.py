"""Random problem generators shared by the tests and the benchmarks (NumPy, seeded).

These make the hard cases explicit, so that a test and a benchmark that claim accuracy on
"disjoint, nested, nearly equal, tiny vs large and very eccentric" pairs use the same ones.
"""

from __future__ import annotations

import numpy as np

from jaxell.geometry import axis_angle, look_at

#: Kinds of ellipse pairs produced by :func:`ellipse_pairs`.
PAIR_KINDS = (
    "random",
    "disjoint",
    "nested",
    "nearly_equal",
    "tiny_vs_large",
    "eccentric",
    "tangent",
)


def _random_ellipses(rng: np.random.Generator, n: int, lo: float = 2.0, hi: float = 80.0):
    center = rng.uniform(0.0, 640.0, (n, 2))
    axes = np.exp(rng.uniform(np.log(lo), np.log(hi), (n, 2)))
    angle = rng.uniform(-np.pi, np.pi, n)
    return center, axes, angle


def ellipse_pairs(rng: np.random.Generator, n: int, kind: str):
    """``n`` pairs of ellipses of one ``kind`` (see ``PAIR_KINDS``), in pixel-like units.

    Returns two tuples ``(center (n, 2), axes (n, 2), angle (n,))`` of float64 arrays.
    """
    c1, a1, t1 = _random_ellipses(rng, n)
    c2, a2, t2 = _random_ellipses(rng, n)
    if kind == "random":
        c2 = (
            c1
            + rng.normal(0.0, 1.0, (n, 2))
            * (a1.max(1, keepdims=True) + a2.max(1, keepdims=True))
            * 0.5
        )
    elif kind == "disjoint":
        direction = rng.normal(size=(n, 2))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        gap = rng.uniform(1.01, 3.0, (n, 1))
        c2 = c1 + direction * gap * (a1.max(1, keepdims=True) + a2.max(1, keepdims=True))
    elif kind == "nested":
        a2 = a1 * rng.uniform(0.05, 0.45, (n, 1))
        c2 = c1 + rng.uniform(-0.3, 0.3, (n, 2)) * a1.min(1, keepdims=True)
    elif kind == "nearly_equal":
        a2 = a1 * (1.0 + rng.normal(0.0, 0.01, (n, 2)))
        t2 = t1 + rng.normal(0.0, 0.01, n)
        c2 = c1 + rng.normal(0.0, 0.01, (n, 2)) * a1.min(1, keepdims=True)
    elif kind == "tiny_vs_large":
        a1 = np.exp(rng.uniform(np.log(100.0), np.log(400.0), (n, 2)))
        a2 = np.exp(rng.uniform(np.log(0.2), np.log(4.0), (n, 2)))
        # Put the tiny one near the large one's boundary, inside, outside or across it.
        s = rng.uniform(0.0, 2 * np.pi, n)
        u = np.stack([np.cos(s), np.sin(s)], 1)
        R = _rot(t1)
        boundary = c1 + np.einsum("nij,nj->ni", R, a1 * u)
        c2 = boundary + rng.normal(0.0, 2.0, (n, 2))
    elif kind == "eccentric":
        a1[:, 1] = a1[:, 0] / 50.0
        a2[:, 1] = a2[:, 0] / rng.choice([1.0, 5.0, 50.0], n)
        c2 = c1 + rng.normal(0.0, 0.3, (n, 2)) * a1[:, :1]
    elif kind == "tangent":
        # Circle-ellipse pairs that touch from outside or inside, to within 1e-3 of the size.
        a2 = np.repeat(a2[:, :1], 2, axis=1)
        t2 = np.zeros(n)
        s = rng.uniform(0.0, 2 * np.pi, n)
        R = _rot(t1)
        u = np.stack([np.cos(s), np.sin(s)], 1)
        p = c1 + np.einsum("nij,nj->ni", R, a1 * u)
        # Outward normal of ellipse 1 at p.
        nrm = np.einsum("nij,nj->ni", R, u / a1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        side = rng.choice([-1.0, 1.0], n)[:, None]
        r = a2[:, :1]
        c2 = p + side * nrm * r * (1.0 + rng.uniform(-1e-3, 1e-3, (n, 1)))
    else:
        raise ValueError(f"kind must be one of {PAIR_KINDS}, got {kind!r}")
    return (c1, a1, t1), (c2, a2, t2)


def _rot(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def polygon_iou(e1, e2, vertices: int = 2000) -> np.ndarray:
    """IoU of ellipse pairs by shapely polygons with ``vertices`` vertices each (the oracle).

    ``e1`` and ``e2`` are ``(center (n, 2), axes (n, 2), angle (n,))`` tuples.
    """
    import shapely

    t = np.linspace(0.0, 2 * np.pi, vertices, endpoint=False)
    u = np.stack([np.cos(t), np.sin(t)], -1)

    def polys(e):
        c, a, th = e
        pts = c[:, None, :] + np.einsum("nij,kj->nki", _rot(th) * a[:, None, :], u)
        return shapely.polygons(pts)

    p1, p2 = polys(e1), polys(e2)
    inter = shapely.area(shapely.intersection(p1, p2))
    union = shapely.area(p1) + shapely.area(p2) - inter
    return inter / union


# ----------------------------------------------------------------------------- scenes


def random_rotations(rng: np.random.Generator, shape=()) -> np.ndarray:
    """Uniform random rotations ``shape + (3, 3)`` (from unit quaternions)."""
    q = rng.normal(size=tuple(shape) + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def room_scene(rng: np.random.Generator, n_objects: int, n_categories: int | None = None):
    """Ellipsoids of a room-sized scene: ``(centers (n, 3), axes (n, 3), rotations (n, 3, 3),
    categories (n,))``. Objects of 10–50 cm on a 6 m × 6 m floor, 0–1.5 m high; categories
    repeat (``n_categories`` defaults to ``max(2, n // 2)``); up is +z."""
    n_categories = n_categories or max(2, n_objects // 2)
    centers = np.stack(
        [
            rng.uniform(-3, 3, n_objects),
            rng.uniform(-3, 3, n_objects),
            rng.uniform(0.1, 1.5, n_objects),
        ],
        -1,
    )
    categories = rng.integers(0, n_categories, n_objects)
    base = rng.uniform(0.1, 0.5, (n_categories, 3))
    axes = base[categories] * rng.uniform(0.9, 1.1, (n_objects, 3))
    # Objects stand upright, with a random heading.
    yaw = rng.uniform(-np.pi, np.pi, n_objects)
    c, s = np.cos(yaw), np.sin(yaw)
    zeros, ones = np.zeros(n_objects), np.ones(n_objects)
    rotations = np.stack(
        [
            np.stack([c, -s, zeros], -1),
            np.stack([s, c, zeros], -1),
            np.stack([zeros, zeros, ones], -1),
        ],
        -2,
    )
    return centers, axes, rotations, categories


def camera_looking_at_scene(rng: np.random.Generator, centers, distance=(2.0, 6.0), roll_deg=0.0):
    """A camera 1–2 m high, ``distance`` from the scene's centre, looking at a random object."""
    target = centers[rng.integers(len(centers))] + rng.normal(0, 0.2, 3)
    az = rng.uniform(-np.pi, np.pi)
    d = rng.uniform(*distance)
    eye = np.array([np.cos(az) * d, np.sin(az) * d, rng.uniform(1.0, 2.0)])
    R, t = look_at(eye, target)
    if roll_deg:
        r = np.radians(roll_deg)
        Rr = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1.0]])
        R, t = Rr @ R, Rr @ t
    return R, t


def perturb_ellipses(rng: np.random.Generator, center, axes, angle, sigma_px: float):
    """Ellipse parameters with Gaussian noise: ``sigma_px`` on centre and semi-axes, and on the
    angle the rotation that moves the end of the major axis by ``sigma_px``."""
    center = center + rng.normal(0, sigma_px, np.shape(center))
    axes = np.maximum(axes + rng.normal(0, sigma_px, np.shape(axes)), 0.5)
    angle = angle + rng.normal(0, 1.0, np.shape(angle)) * sigma_px / np.max(axes, axis=-1)
    return center, axes, angle


def perturb_pose(rng: np.random.Generator, R, t, angle_deg: float, distance_m: float):
    """The pose with its orientation turned by exactly ``angle_deg`` about a random axis and its
    camera centre moved by exactly ``distance_m`` in a random direction."""
    dR = axis_angle(rng.normal(size=3), np.radians(angle_deg))
    C = -R.T @ t
    move = rng.normal(size=3)
    C2 = C + move / np.linalg.norm(move) * distance_m
    R2 = dR @ R
    return R2, -R2 @ C2


def p3p_problems(rng: np.random.Generator, n: int):
    """``n`` well-conditioned P3P problems: three points 1–10 m in front of a camera with a
    random pose, seen within a ±45° cone.

    Returns ``bearings (n, 3, 3)`` (unit, camera frame), ``points (n, 3, 3)`` (world) and the
    true world→camera ``R (n, 3, 3)``, ``t (n, 3)``.
    """
    R = random_rotations(rng, (n,))
    t = rng.normal(0.0, 2.0, (n, 3))
    dirs = np.concatenate([rng.uniform(-1.0, 1.0, (n, 3, 2)), np.ones((n, 3, 1))], axis=-1)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    Xc = dirs * rng.uniform(1.0, 10.0, (n, 3, 1))
    X = np.einsum("nji,nkj->nki", R, Xc - t[:, None, :])  # X = Rᵀ (Xc − t)
    return dirs, X, R, t


#: A 640×480 camera with f = 600 px used by the synthetic frames.
CAMERA_K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


def refinement_frames(rng, n_frames: int, n_objects: int = 5, noise_px: float = 2.0):
    """Frames for pose refinement: ``n_objects`` ellipsoids (10–50 cm) in a 2 × 2 × 1 m volume
    seen from 3–5 m, all projections valid and inside the image; detections with
    ``noise_px`` noise (``perturb_ellipses``); starts turned by 5° and moved by 10 cm.

    Returns ``(ellipses (F, n), ellipsoids (F, n), R, t, R0, t0)`` with jax arrays.
    """
    import jax.numpy as jnp

    from jaxell.geometry import Ellipse, Ellipsoid, project_ellipsoid, projection_matrix

    out = {k: [] for k in ("centers", "axes", "rots", "R", "t", "e", "R0", "t0")}
    while len(out["R"]) < n_frames:
        centers = rng.uniform([-1, -1, 0], [1, 1, 1], (n_objects, 3))
        axes = rng.uniform(0.1, 0.5, (n_objects, 3))
        rots = random_rotations(rng, (n_objects,))
        az, d = rng.uniform(-np.pi, np.pi), rng.uniform(3.0, 5.0)
        eye = np.array([np.cos(az) * d, np.sin(az) * d, rng.uniform(0.5, 2.5)])
        R, t = look_at(eye, centers.mean(0) + rng.normal(0, 0.1, 3))
        q = Ellipsoid.create(centers, axes, rots)
        P = np.asarray(projection_matrix(CAMERA_K, R, t))
        e, ok = project_ellipsoid(q, np.broadcast_to(P, (n_objects, 3, 4)))
        c = np.asarray(e.center)
        inside = (c[:, 0] > 0) & (c[:, 0] < 640) & (c[:, 1] > 0) & (c[:, 1] < 480)
        if not (np.asarray(ok).all() and inside.all()):
            continue
        ce, ae, an = perturb_ellipses(rng, c, np.asarray(e.axes), np.asarray(e.angle), noise_px)
        R0, t0 = perturb_pose(rng, R, t, 5.0, 0.10)
        for k, v in zip(out, (centers, axes, rots, R, t, (ce, ae, an), R0, t0), strict=True):
            out[k].append(v)
    ell = Ellipse.create(*(np.stack([x[i] for x in out["e"]]) for i in range(3)))
    qs = Ellipsoid.create(np.stack(out["centers"]), np.stack(out["axes"]), np.stack(out["rots"]))
    stack = lambda k: jnp.asarray(np.stack(out[k]))
    return ell, qs, stack("R"), stack("t"), stack("R0"), stack("t0")


def localization_frames(
    rng: np.random.Generator,
    n_objects: int,
    n_frames: int,
    *,
    noise_px=(1.0, 3.0),
    miss_rate: float = 0.1,
    false_positives=(1, 2),
    distance=(5.0, 8.0),
    min_detections: int = 3,
):
    """A room scene and frames of detections for localisation tests and benchmarks.

    Scene: ``room_scene`` (repeated categories, up = +z). Each frame: a camera
    ``camera_looking_at_scene``; detections are the projections of the visible ellipsoids (centre
    inside the 640×480 image) with Gaussian noise of U(``noise_px``) px, each missed with
    probability ``miss_rate``, plus U{``false_positives``} false positives (random boxes of a
    random scene category, with their inscribed ellipses). The predicted ellipses are given for
    every candidate instance (the same ellipse: a network of the category sees the same crop).

    Returns ``(scene arrays (centers, axes, rotations, categories), frames)``; each frame is a dict
    with ``detections`` (``jaxell.Detections``), ``R``, ``t`` and ``truth`` (the true object index
    per detection, −1 for a false positive).
    """
    from jaxell.detections import Detections
    from jaxell.geometry import (
        Ellipse,
        Ellipsoid,
        ellipse_bbox,
        project_ellipsoid,
        projection_matrix,
    )

    centers, axes, rots, cats = room_scene(rng, n_objects)
    q = Ellipsoid.create(centers, axes, rots)
    M = int(np.bincount(cats).max())
    frames = []
    while len(frames) < n_frames:
        R, t = camera_looking_at_scene(rng, centers, distance)
        P = np.asarray(projection_matrix(CAMERA_K, R, t))
        e, ok = project_ellipsoid(q, np.broadcast_to(P, (n_objects, 3, 4)))
        c = np.asarray(e.center)
        vis = np.asarray(ok) & (c[:, 0] > 0) & (c[:, 0] < 640) & (c[:, 1] > 0) & (c[:, 1] < 480)
        keep = vis & (rng.random(n_objects) >= miss_rate)
        idx = np.flatnonzero(keep)
        sigma = rng.uniform(*noise_px)
        ce, ae, an = perturb_ellipses(
            rng, c[idx], np.asarray(e.axes)[idx], np.asarray(e.angle)[idx], sigma
        )
        n_fp = int(rng.integers(false_positives[0], false_positives[1] + 1))
        wh = rng.uniform(20, 120, (n_fp, 2))
        x0 = rng.uniform([0, 0], [640, 480] - wh, (n_fp, 2))
        fp_boxes = np.concatenate([x0, x0 + wh], -1)
        fp_c, fp_a = 0.5 * (fp_boxes[:, :2] + fp_boxes[:, 2:]), 0.5 * wh
        center = np.concatenate([ce, fp_c])
        ax = np.concatenate([ae, fp_a])
        ang = np.concatenate([an, np.zeros(n_fp)])
        if len(idx) < min_detections:
            continue
        ell = Ellipse.create(center, ax, ang)
        boxes = np.asarray(ellipse_bbox(ell))
        cat = np.concatenate([cats[idx], rng.choice(cats, n_fp)])
        truth = np.concatenate([idx, np.full(n_fp, -1)])
        order = rng.permutation(len(truth))
        rep = lambda x, o=order: np.repeat(x[o][:, None], M, axis=1)
        det = Detections(
            boxes[order],
            cat[order],
            rng.uniform(0.5, 1.0, len(order)),
            Ellipse.create(rep(center), rep(ax), rep(ang)),
        )
        frames.append({"detections": det, "R": R, "t": t, "truth": truth[order]})
    return (centers, axes, rots, cats), frames


#: A similarity ``(s, R, T)``, ``X_truth = s R X + T``, between a reconstruction's frame (SfM's)
#: and the truth's, to test alignments with.
SIMILARITY = (0.37, axis_angle(np.array([0.3, -1.0, 0.4]), 1.1), np.array([1.0, -2.0, 0.5]))


def pose_in_frame(R, t, similarity=SIMILARITY):
    """A truth-frame world→camera pose ``(R, t)`` in the frame ``X`` where ``X_truth = s R0 X +
    T0`` (``similarity = (s, R0, T0)``): rotation ``R R0``, centre ``R0ᵀ (C − T0) / s`` (the
    depth scale does not change the image)."""
    s, R0, T0 = similarity
    Rs, C = R @ R0, R0.T @ (-R.T @ t - T0) / s
    return Rs, -Rs @ C


def bop_frame(i: int, R, t, objects=(), root="/data/room/test/000001"):
    """A ``BopFrame`` of scene 1, image ``i`` (``root/rgb/<i>.png``, 640×480, ``CAMERA_K``)
    with the world→camera pose ``(R, t)`` and the annotated ``objects``."""
    from pathlib import Path

    from jaxell.data.bop import BopFrame

    path = Path(root) / "rgb" / f"{i:06d}.png"
    return BopFrame(1, i, path, None, CAMERA_K, 640, 480, 1.0, tuple(objects), R, t)


def run_on_cpu_devices(code: str, devices: int = 2, timeout: float = 300) -> dict:
    """Run the Python source ``code`` in a new process of ``devices`` CPU devices
    (``XLA_FLAGS=--xla_force_host_platform_device_count``; the device count is fixed at a
    process's start) with this checkout importable, and return the JSON object its last line
    of output prints. ``AssertionError`` with the end of its stderr if it fails."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = dict(
        os.environ,
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        PYTHONPATH=str(repo),
        JAX_PLATFORMS="cpu",
    )
    r = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=repo, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])
