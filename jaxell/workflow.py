"""The paper's per-object procedure as library functions, shared by the experiments.

From a BOP dataset (real LINEMOD or jaxell's synthetic one): the frames of one object
(``object_frames``), three well-spread views (``spread_views``), the ellipsoid reconstructed
from the ellipses inscribed in their boxes (``reconstruct_from_boxes``), the training labels by
projection (``project_labels``), the training data of the regressor (``ellipse_data``), and the
camera-position evaluation of the paper's Tables 2–4 (``evaluate_positions``).

World frame = the object's model frame: BOP's ``cam_R_m2c``/``cam_t_m2c`` are then the
world→camera poses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxell.data._files import read_image
from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    camera_center,
    ellipse_from_box,
    ellipse_iou,
    project_ellipsoid,
    projection_matrix,
    reconstruct_ellipsoid,
)
from jaxell.metrics import add, position_error, proj_2d
from jaxell.pose import position_from_ellipse

__all__ = [
    "ObjectFrame",
    "object_frames",
    "split_frames",
    "spread_views",
    "reconstruct_from_boxes",
    "project_labels",
    "ellipse_data",
    "euler_noise",
    "PositionResult",
    "evaluate_positions",
    "summarise_positions",
    "POSITION_METRICS",
    "umeyama",
    "train_regressor",
    "predict_frames",
    "ObjectSplit",
    "split_object",
    "labelled",
    "noisy_orientations",
    "model_sample",
]


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectFrame:
    """One view of one object: the image, its intrinsics, the world(=model)→camera pose,
    the object's visible box (xyxy pixels, what a detector reports) and its visible mask."""

    image_path: Path
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    box: np.ndarray
    mask_path: Path | None
    visib_fract: float


def object_frames(dataset, obj_id: int, min_visib: float = 0.5) -> list[ObjectFrame]:
    """Every frame of ``dataset`` (``jaxell.data.BopDataset``) where ``obj_id`` is annotated with
    a visible box and at least ``min_visib`` of it visible."""
    out = []
    for f in dataset:
        for o in f.objects:
            if o.obj_id != obj_id or o.bbox_visib is None:
                continue
            vis = 1.0 if o.visib_fract is None else float(o.visib_fract)
            if vis < min_visib:
                continue
            out.append(
                ObjectFrame(
                    f.image_path,
                    f.K,
                    o.R,
                    o.t,
                    np.asarray(o.bbox_visib, float),
                    o.mask_visib_path,
                    vis,
                )
            )
    return out


def split_frames(n: int, seed: int, test_fraction: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A seeded random split of ``range(n)`` into sorted train and test indices (~50/50)."""
    perm = np.random.default_rng(seed).permutation(n)
    n_test = int(round(n * test_fraction))
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


def spread_views(frames: Sequence[ObjectFrame], k: int = 3) -> list[int]:
    """``k`` views whose directions from the object are far apart (greedy farthest point on the
    sphere of viewing directions, starting from the most visible view): reconstruction needs
    diverse viewpoints."""
    dirs = np.stack([np.asarray(camera_center(f.R, f.t)) for f in frames])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    chosen = [int(np.argmax([f.visib_fract for f in frames]))]
    while len(chosen) < k:
        cos = dirs @ dirs[chosen].T
        chosen.append(int(np.argmin(cos.max(axis=1))))
    return chosen


def reconstruct_from_boxes(frames: Sequence[ObjectFrame]) -> Ellipsoid:
    """The paper's scene-model step for one object: ellipses inscribed in the boxes of ≥ 3
    views → ``reconstruct_ellipsoid`` (float64; ``ValueError`` if degenerate)."""
    boxes = np.stack([f.box for f in frames])
    P = np.stack([np.asarray(projection_matrix(f.K, f.R, f.t)) for f in frames])
    q, _ = reconstruct_ellipsoid(ellipse_from_box(boxes), P)
    return Ellipsoid(*(np.asarray(x) for x in (q.center, q.axes, q.rotation)))


def project_labels(
    ellipsoid: Ellipsoid, frames: Sequence[ObjectFrame]
) -> tuple[Ellipse, np.ndarray]:
    """The training labels: the ellipsoid projected into every frame, and validity."""
    P = np.stack([np.asarray(projection_matrix(f.K, f.R, f.t)) for f in frames])
    n = len(frames)
    qb = Ellipsoid(
        *(
            np.broadcast_to(x, (n,) + x.shape)
            for x in (ellipsoid.center, ellipsoid.axes, ellipsoid.rotation)
        )
    )
    e, ok = project_ellipsoid(qb, P)
    return Ellipse(*(np.asarray(x) for x in (e.center, e.axes, e.angle))), np.asarray(ok)


def ellipse_data(frames: Sequence[ObjectFrame], labels: Ellipse, masks: bool = True):
    """``jaxell.nn.EllipseData`` of these frames (images and masks read from disk)."""
    from jaxell.nn.augment import EllipseData

    images = [read_image(f.image_path) for f in frames]
    images = [np.repeat(im[..., None], 3, -1) if im.ndim == 2 else im[..., :3] for im in images]
    mk = None
    if masks and all(f.mask_path is not None for f in frames):
        mk = [read_image(f.mask_path) > 0 for f in frames]
    boxes = np.stack([f.box for f in frames])
    return EllipseData(images, boxes, labels, mk)


def euler_noise(rng: np.random.Generator, n: int, deg: float) -> np.ndarray:
    """``n`` rotations ``R_z(γ) R_y(β) R_x(α)`` with α, β, γ ~ U(−deg, deg) independently."""
    a, b, c = np.radians(rng.uniform(-deg, deg, (3, n)))
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    z, o = np.zeros(n), np.ones(n)
    Rx = np.stack(
        [np.stack([o, z, z], -1), np.stack([z, ca, -sa], -1), np.stack([z, sa, ca], -1)], -2
    )
    Ry = np.stack(
        [np.stack([cb, z, sb], -1), np.stack([z, o, z], -1), np.stack([-sb, z, cb], -1)], -2
    )
    Rz = np.stack(
        [np.stack([cc, -sc, z], -1), np.stack([sc, cc, z], -1), np.stack([z, z, o], -1)], -2
    )
    return Rz @ Ry @ Rx


#: The metrics of the paper's position tables, in ``summarise_positions``' output.
POSITION_METRICS = (
    "proj_5", "proj_10", "proj_15", "proj_20", "add_10", "add_15", "add_25",
    "median_position_error_m", "mean_iou",
)  # fmt: skip


@dataclasses.dataclass
class PositionResult:
    """Per test frame: position error (m), 2D projection error (px), ADD (m), IoU of the
    ellipse used with the projected ellipsoid, and whether P1E returned a position."""

    position_error: np.ndarray
    proj_2d: np.ndarray
    add: np.ndarray
    iou: np.ndarray
    valid: np.ndarray


def evaluate_positions(
    ellipses: Ellipse,
    ellipsoid: Ellipsoid,
    frames: Sequence[ObjectFrame],
    R_noisy: np.ndarray,
    model_points: np.ndarray,
    labels: Ellipse,
) -> PositionResult:
    """Camera positions by P1E from ``ellipses (N,)`` with the orientations ``R_noisy (N, 3, 3)``,
    scored against the true poses of ``frames``. An invalid P1E counts as an infinite error."""
    n = len(frames)
    K = np.stack([f.K for f in frames])
    R = np.stack([f.R for f in frames])
    t = np.stack([f.t for f in frames])
    qb = Ellipsoid(
        *(
            np.broadcast_to(x, (n,) + x.shape)
            for x in (ellipsoid.center, ellipsoid.axes, ellipsoid.rotation)
        )
    )
    C, ok = position_from_ellipse(ellipses, qb, K, R_noisy)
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


def summarise_positions(r: PositionResult, diameter: float) -> dict[str, float]:
    """The paper's table entries (fractions in [0, 1]) from per-frame results."""
    out = {f"proj_{k}": float(np.mean(r.proj_2d < k)) for k in (5, 10, 15, 20)}
    out.update({f"add_{k}": float(np.mean(r.add < k / 100 * diameter)) for k in (10, 15, 25)})
    out["median_position_error_m"] = float(np.median(r.position_error))
    out["mean_iou"] = float(np.mean(r.iou))
    return out


def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``dst ≈ s R src + t`` minimising the squared error (Umeyama 1991).

    **Arguments:** `src`, `dst`: ``(N, 3)`` corresponding points (N ≥ 3, not all collinear);
    `with_scale`: False fixes ``s = 1`` (a rigid motion).
    **Returns:** ``(s, R (3, 3), t (3,))``. Used to bring an SfM reconstruction, defined up to
    a similarity, into a reference frame from its camera centres. ``ValueError`` on bad shapes
    or degenerate points.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if len(src) < 3 or not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError(f"umeyama needs >= 3 finite point pairs, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    if S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("umeyama: the points are (nearly) collinear; the rotation is undefined")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.mean(np.sum(a * a, axis=1))) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def train_regressor(
    frames: Sequence[ObjectFrame], labels: Ellipse, config, run_dir, seed: int, progress=False
):
    """One object's regressor trained on ``frames`` with ``labels (N,)`` as the paper does: a
    sixth of the frames (seeded) validates and picks the best checkpoint. ``config``: a
    ``jaxell.nn.train.TrainConfig``; the run lives in ``run_dir`` (resumed if there);
    ``progress``: a progress bar per step.
    **Returns:** ``(network of the best checkpoint, TrainResult)``."""
    from jaxell.nn.predict import load_network
    from jaxell.nn.train import train

    data = ellipse_data(frames, labels, masks=config.masking == "mask")
    rng = np.random.default_rng(seed)
    val_idx = np.sort(rng.permutation(len(data))[: max(4, len(data) // 6)])
    fit_idx = np.setdiff1d(np.arange(len(data)), val_idx)
    result = train(data.subset(fit_idx), data.subset(val_idx), config, run_dir, progress=progress)
    return load_network(Path(run_dir) / "best"), result


def predict_frames(frames: Sequence[ObjectFrame], network, images=None) -> Ellipse:
    """The ellipse ``network`` predicts from each frame's box crop, image pixels ``(N,)``.
    ``images``: the frames' RGB images if already in memory (else read from disk)."""
    from jaxell.nn.predict import predict_ellipses

    if images is None:
        images = [read_image(f.image_path)[..., :3] for f in frames]
    parts = [
        predict_ellipses(im, f.box[None], network) for im, f in zip(images, frames, strict=True)
    ]
    return Ellipse(*(np.concatenate([np.asarray(getattr(p, k))[:, 0] for p in parts])
                     for k in ("center", "axes", "angle")))  # fmt: skip


@dataclasses.dataclass(frozen=True)
class ObjectSplit:
    """One object of a BOP dataset prepared as the paper does: its frames split ~50/50 into
    ``train`` and ``test``, and the ``ellipsoid`` reconstructed from the boxes of 3 well-spread
    training views."""

    train: list[ObjectFrame]
    test: list[ObjectFrame]
    ellipsoid: Ellipsoid


def split_object(
    root: Path, split: str, obj_id: int, seed: int, min_frames: int = 10, limit: int | None = None
) -> ObjectSplit:
    """``ObjectSplit`` of ``obj_id`` in the BOP dataset ``root/split`` (its own scene folder if
    it has one, as in LINEMOD, else every scene); ``limit`` keeps the first frames only.
    ``SystemExit`` naming the object and the folder if fewer than ``min_frames`` are usable."""
    from jaxell.data import BopDataset

    root = Path(root)
    own = (root / split / f"{obj_id:06d}").is_dir()
    ds = BopDataset(root, split, scenes=[obj_id]) if own else BopDataset(root, split)
    frames = object_frames(ds, obj_id)[:limit]
    if len(frames) < min_frames:
        raise SystemExit(
            f"object {obj_id}: only {len(frames)} usable frames in {root / split} "
            f"(at least {min_frames} needed)"
        )
    tr, te = split_frames(len(frames), seed)
    train = [frames[i] for i in tr]
    test = [frames[i] for i in te]
    ellipsoid = reconstruct_from_boxes([train[i] for i in spread_views(train, 3)])
    return ObjectSplit(train, test, ellipsoid)


def labelled(ellipsoid: Ellipsoid, frames: Sequence[ObjectFrame]):
    """The frames where ``ellipsoid`` projects to an ellipse, and those projections ``(M,)``."""
    labels, ok = project_labels(ellipsoid, frames)
    return [f for f, k in zip(frames, ok, strict=True) if k], labels[ok]


def noisy_orientations(frames: Sequence[ObjectFrame], seed, deg: float) -> np.ndarray:
    """The true world→camera rotations of ``frames`` perturbed by U(−deg, deg) per Euler angle
    (``euler_noise`` seeded by ``seed``, e.g. ``[seed, obj_id]``), ``(N, 3, 3)``."""
    noise = euler_noise(np.random.default_rng(seed), len(frames), deg)
    return noise @ np.stack([f.R for f in frames])


def model_sample(root: Path, obj_id: int, n: int = 2000) -> tuple[np.ndarray, float]:
    """At most ``n`` model points of ``obj_id`` (a fixed random subset) and its diameter, for
    ADD and the 2D projection error."""
    from jaxell.data.bop import model_points, models_info

    pts = model_points(root, obj_id)
    if len(pts) > n:
        pts = pts[np.random.default_rng(0).choice(len(pts), n, replace=False)]
    return pts, models_info(root)[obj_id].diameter
