"""One object of a BOP dataset prepared as the paper does (its LINEMOD experiments, Sec. 5).

Per object: its views (``jaxell.data.object_views``, world = the object's model frame) are
split ~50/50 into train and test (``split_frames``); its ellipsoid is reconstructed from the
ellipses inscribed in the boxes of 3 well-spread training views (``spread_views``,
``reconstruct_from_boxes``); every view is labelled by projecting it (``labelled``); and the
camera position of a test view follows by P1E from an ellipse and the orientation perturbed
by U(−deg, deg) per Euler angle (``noisy_orientations``, ``evaluate_positions``), scored by
``jaxell.metrics.summarise_positions``. ``split_object`` is the whole preparation;
``linemod_dataset`` finds (or generates) the dataset and ``resolve_objects`` turns the names a
user types into ``obj_id``s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxell.data.views import ObjectView, object_views
from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    camera_center,
    ellipse_from_box,
    ellipse_iou,
    euler_rotations,
    project_ellipsoid,
    projection_matrix,
    reconstruct_ellipsoid,
)
from jaxell.metrics import PositionResult, add, position_error, proj_2d
from jaxell.pose import position_from_ellipse

__all__ = [
    "split_frames",
    "spread",
    "spread_views",
    "reconstruct_from_boxes",
    "project_labels",
    "labelled",
    "ObjectSplit",
    "split_object",
    "noisy_orientations",
    "model_sample",
    "evaluate_positions",
    "resolve_objects",
    "linemod_dataset",
    "finite_or_none",
    "FRAME_FIELDS",
    "position_frames_json",
    "position_result_json",
]


def split_frames(n: int, seed, test_fraction: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A seeded random split of ``range(n)`` into sorted train and test indices (~50/50)."""
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_test = int(round(n * test_fraction))
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


def spread(points, k: int, first: int) -> list[int]:
    """``min(k, N)`` indices of well-spread ``points (N, d)``: greedy farthest point from
    ``first`` (each next one the farthest from those chosen)."""
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or not 0 <= first < len(points):
        raise ValueError(f"points must be (N, d) and first in [0, N), got {points.shape}, {first}")
    chosen = [first]
    while len(chosen) < min(k, len(points)):
        d = np.linalg.norm(points[:, None] - points[chosen][None], axis=-1).min(axis=1)
        chosen.append(int(np.argmax(d)))
    return chosen


def spread_views(views: Sequence[ObjectView], k: int = 3) -> list[int]:
    """``k`` views whose directions from the object (the world origin) are far apart, from the
    most visible one: reconstruction needs diverse viewpoints."""
    dirs = np.stack([np.asarray(camera_center(v.R, v.t)) for v in views])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return spread(dirs, k, int(np.argmax([v.visib_fract for v in views])))


def reconstruct_from_boxes(views: Sequence[ObjectView]) -> Ellipsoid:
    """The paper's scene-model step for one object: ellipses inscribed in the boxes of ≥ 3
    views → ``reconstruct_ellipsoid`` (NumPy fields)."""
    boxes = np.stack([v.box for v in views])
    P = np.stack([np.asarray(projection_matrix(v.K, v.R, v.t)) for v in views])
    q, _ = reconstruct_ellipsoid(ellipse_from_box(boxes), P)
    return Ellipsoid(*(np.asarray(x) for x in (q.center, q.axes, q.rotation)))


def _repeat(ellipsoid: Ellipsoid, n: int) -> Ellipsoid:
    fields = (ellipsoid.center, ellipsoid.axes, ellipsoid.rotation)
    return Ellipsoid(*(np.broadcast_to(x, (n,) + np.shape(x)) for x in fields))


def project_labels(ellipsoid: Ellipsoid, views: Sequence[ObjectView]) -> tuple[Ellipse, np.ndarray]:
    """The training labels: ``ellipsoid`` projected into every view ``(N,)``, and validity."""
    P = np.stack([np.asarray(projection_matrix(v.K, v.R, v.t)) for v in views])
    e, ok = project_ellipsoid(_repeat(ellipsoid, len(views)), P)
    return Ellipse(*(np.asarray(x) for x in (e.center, e.axes, e.angle))), np.asarray(ok)


def labelled(ellipsoid: Ellipsoid, views: Sequence[ObjectView]):
    """The views where ``ellipsoid`` projects to an ellipse, and those projections ``(M,)``."""
    labels, ok = project_labels(ellipsoid, views)
    return [v for v, k in zip(views, ok, strict=True) if k], labels[ok]


@dataclasses.dataclass(frozen=True)
class ObjectSplit:
    """One object prepared as the paper does: its views split ~50/50 into ``train`` and
    ``test``, and the ``ellipsoid`` reconstructed from the boxes of 3 well-spread training
    views."""

    train: list[ObjectView]
    test: list[ObjectView]
    ellipsoid: Ellipsoid


def split_object(
    root, split: str, obj_id: int, seed, min_frames: int = 10, limit: int | None = None
) -> ObjectSplit:
    """``ObjectSplit`` of ``obj_id`` in the BOP dataset ``root/split`` (its own scene folder if
    it has one, as in LINEMOD, else every scene); ``limit`` keeps the first views only.
    ``ValueError`` naming the object and the folder if fewer than ``min_frames`` are usable."""
    from jaxell.data import BopDataset

    root = Path(root)
    own = (root / split / f"{obj_id:06d}").is_dir()
    ds = BopDataset(root, split, scenes=[obj_id]) if own else BopDataset(root, split)
    views = object_views(ds, obj_id)[:limit]
    if len(views) < min_frames:
        raise ValueError(
            f"object {obj_id}: only {len(views)} usable frames in {root / split} "
            f"(at least {min_frames} needed)"
        )
    tr, te = split_frames(len(views), seed)
    train = [views[i] for i in tr]
    test = [views[i] for i in te]
    ellipsoid = reconstruct_from_boxes([train[i] for i in spread_views(train, 3)])
    return ObjectSplit(train, test, ellipsoid)


def noisy_orientations(views: Sequence[ObjectView], seed, deg: float) -> np.ndarray:
    """The true world→camera rotations of ``views`` perturbed by ``R_z(γ) R_y(β) R_x(α)``
    with α, β, γ ~ U(−deg, deg) drawn from ``seed`` (e.g. ``[seed, obj_id]``), ``(N, 3, 3)``."""
    if not deg >= 0:
        raise ValueError(f"deg must be >= 0, got {deg}")
    angles = np.radians(np.random.default_rng(seed).uniform(-deg, deg, (3, len(views))))
    return euler_rotations(*angles) @ np.stack([v.R for v in views])


def model_sample(root, obj_id: int, n: int = 2000) -> tuple[np.ndarray, float]:
    """At most ``n`` model points of ``obj_id`` (a fixed random subset, metres) and its
    diameter (m), for ADD and the 2D projection error."""
    from jaxell.data.bop import model_points, models_info

    pts = model_points(root, obj_id)
    if len(pts) > n:
        pts = pts[np.random.default_rng(0).choice(len(pts), n, replace=False)]
    return pts, models_info(root)[obj_id].diameter


def evaluate_positions(
    ellipses: Ellipse,
    ellipsoid: Ellipsoid,
    views: Sequence[ObjectView],
    R_noisy: np.ndarray,
    model_points: np.ndarray,
    labels: Ellipse,
) -> PositionResult:
    """Camera positions by P1E from ``ellipses (N,)`` and the orientations ``R_noisy (N, 3, 3)``,
    scored against the true poses of ``views``; ``iou`` is that of ``ellipses`` with
    ``labels``. A view where P1E finds no position counts as an infinite error."""
    n = len(views)
    K = np.stack([v.K for v in views])
    R = np.stack([v.R for v in views])
    t = np.stack([v.t for v in views])
    C, ok = position_from_ellipse(ellipses, _repeat(ellipsoid, n), K, R_noisy)
    C, ok = np.asarray(C), np.asarray(ok)
    t_est = -np.einsum("nij,nj->ni", R_noisy, C)
    pts = jnp.asarray(np.broadcast_to(model_points, (n,) + model_points.shape))
    pe = np.array(position_error(R_noisy, t_est, R, t))
    p2 = np.array(proj_2d(R_noisy, t_est, R, t, K, pts))
    ad = np.array(add(R_noisy, t_est, R, t, pts))
    iou = np.array(ellipse_iou(ellipses, labels))
    bad = ~ok
    pe[bad], p2[bad], ad[bad] = np.inf, np.inf, np.inf
    return PositionResult(pe, p2, ad, iou, ok)


def finite_or_none(values) -> list:
    """Floats for strict JSON: an infinite or NaN value (a frame without a pose) is None."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(values, np.float64)]


#: The per-frame fields of a ``PositionResult`` kept in JSON (``position_frames_json``).
FRAME_FIELDS = ("position_error_m", "proj_2d_px", "add_m", "iou")


def position_frames_json(r: PositionResult) -> dict[str, list]:
    """``r``'s per-frame errors as strict JSON lists (``FRAME_FIELDS``; None: no position)."""
    fields = (r.position_error, r.proj_2d, r.add, r.iou)
    return {k: finite_or_none(v) for k, v in zip(FRAME_FIELDS, fields, strict=True)}


def position_result_json(runs: Sequence[dict]) -> tuple[PositionResult, int]:
    """The inverse of ``position_frames_json`` for ``S`` runs (training seeds) on the same
    frames: their ``PositionResult (S·N,)``, seeds concatenated, and ``S``."""
    arr = {k: np.array([[np.inf if v is None else v for v in r[k]] for r in runs], np.float64)
           for k in FRAME_FIELDS}  # fmt: skip
    pe, p2, ad, iou = (arr[k].reshape(-1) for k in FRAME_FIELDS)
    return PositionResult(pe, p2, ad, iou, np.isfinite(pe)), len(runs)


def resolve_objects(root, requested, synthetic: bool, default=None) -> list[tuple[int, str]]:
    """``(obj_id, name)`` of the objects a user asked for in the BOP dataset ``root``.

    ``requested``: names (jaxell's synthetic LINEMOD names, e.g. ``"driller"``) or obj_ids,
    ``["all"]``, or None for ``default`` (names; None: every object of ``root``). Synthetic
    objects are named by their LINEMOD name, real ones ``obj_XX``. ``ValueError`` naming an
    unknown object and the known ones.
    """
    from jaxell.data.bop import models_info
    from jaxell.data.synth import objects as lib

    ids = sorted(models_info(root))
    names = {}
    for i in ids:
        if synthetic:
            try:
                name = lib.by_id(i)
            except (KeyError, ValueError):
                continue
            if name in lib.LINEMOD_NAMES:
                names[i] = name
        else:
            names[i] = f"obj_{i:02d}"
    if requested is None:
        requested = list(default) if default is not None else [str(i) for i in ids]
    if list(requested) == ["all"]:
        return [(i, names.get(i, str(i))) for i in ids if i in names]
    out = []
    for r in requested:
        if str(r).isdigit():
            if int(r) not in ids:
                raise ValueError(f"object {r}: not in {root}/models (known obj_ids: {ids})")
            out.append((int(r), names.get(int(r), str(r))))
        else:
            hit = [i for i, n in names.items() if n == r]
            if not hit:
                raise ValueError(f"unknown object {r!r}; known: {sorted(names.values())}")
            out.append((hit[0], str(r)))
    return out


def linemod_dataset(
    data,
    requested,
    *,
    synthetic_root,
    default: Sequence[str],
    images: int,
    seed: int = 0,
    split: str = "test",
    scale: float = 1.0,
    progress: bool = True,
) -> tuple[Path, list[tuple[int, str]], bool]:
    """The LINEMOD-like BOP dataset an experiment runs on and the objects to run.

    ``data``: a real BOP root, or None for jaxell's synthetic one, generated (or completed)
    into ``synthetic_root`` with ``images`` images (``scale`` × 640×480) per object, for the
    ``requested`` objects (``default`` when None). **Returns:** ``(root, [(obj_id, name)],
    synthetic)``. ``ValueError`` naming a root that is not a BOP dataset or an unknown object.
    """
    synthetic = data is None
    root = Path(synthetic_root if synthetic else data)
    if not synthetic and not (root / "models" / "models_info.json").is_file():
        raise ValueError(f"{root}: no models/models_info.json, not a BOP dataset root")
    if synthetic:
        from jaxell.data.synth import generate

        wanted = list(default) if requested is None else list(requested)
        generate(
            "linemod", root, objects=None if wanted == ["all"] else wanted, images=images,
            seed=seed, split=split, scale=scale, progress=progress,
        )  # fmt: skip
    return (
        root,
        resolve_objects(root, requested, synthetic, default if synthetic else None),
        synthetic,
    )
