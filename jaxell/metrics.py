"""Pose metrics, with the BOP / PVNet definitions. Poses are world→camera ``(R, t)``.

- ``rotation_error_deg``: the angle of ``R_est R_gtᵀ``, in degrees.
- ``position_error``: distance between the camera centres ``−Rᵀ t``, metres.
- ``add``: mean distance between model points moved by the two poses (Hinterstoisser et al.,
  ACCV 2012); a pose is usually accepted when below 10 % of the object's diameter.
- ``adds``: ADD for symmetric objects, with the closest moved point instead of the same one.
- ``proj_2d``: mean distance between the projections of the model points (Brachmann et al.,
  CVPR 2016; PVNet's "2D projection" metric, accepted below 5 px).

All take leading batch dimensions (same rank) and work in the dtype they are given.

Tables of them (NumPy, per-frame errors where a failed frame counts as an infinite error):
``PositionResult`` and ``summarise_positions``, the paper's camera-position table (Tables 2–4,
``POSITION_METRICS``); ``summarise_poses``, medians and fractions within (metres, degrees)
thresholds of 6-DoF poses.

Intervals (95 % percentile bootstrap over training seeds × test frames): ``bootstrap``
resamples a ``(seeds, frames)`` table of per-frame values; ``interval`` reduces replicates to
``{"mean", "lo", "hi"}``; ``position_frames`` turns a ``PositionResult`` into the per-frame values
behind each ``POSITION_METRICS`` entry; ``within_noise`` says whether an interval of a
difference holds 0.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxell.geometry import camera_center

__all__ = [
    "rotation_error_deg",
    "position_error",
    "add",
    "adds",
    "proj_2d",
    "POSITION_METRICS",
    "PositionResult",
    "summarise_positions",
    "summarise_poses",
    "BOOTSTRAP_REPLICATES",
    "bootstrap",
    "interval",
    "position_frames",
    "within_noise",
    "interval_text",
    "verdicts",
    "difference_table",
]


def rotation_error_deg(R_est: Float[Array, "*b 3 3"], R_gt: Float[Array, "*b 3 3"]):
    """Geodesic angle between two rotations, degrees ``(...)``.

    ``atan2(sin θ, cos θ)`` with ``sin θ = |D − Dᵀ|_F / 2√2`` and ``cos θ = (tr D − 1) / 2`` for
    ``D = R_est R_gtᵀ``: accurate at 0° and 180°, where ``arccos`` of the trace is not.
    """
    D = R_est @ jnp.swapaxes(R_gt, -1, -2)
    s = jnp.sqrt(jnp.sum((D - jnp.swapaxes(D, -1, -2)) ** 2, axis=(-1, -2))) / (
        2.0 * math.sqrt(2.0)
    )
    c = 0.5 * (D[..., 0, 0] + D[..., 1, 1] + D[..., 2, 2] - 1.0)
    return jnp.degrees(jnp.arctan2(s, c))


def position_error(R_est, t_est, R_gt, t_gt):
    """Distance between the camera centres ``(...)``, metres."""
    d = camera_center(R_est, t_est) - camera_center(R_gt, t_gt)
    return jnp.sqrt(jnp.sum(d * d, axis=-1))


def _move(R, t, X):
    return jnp.einsum("...ij,...nj->...ni", R, X) + t[..., None, :]


def add(R_est, t_est, R_gt, t_gt, points: Float[Array, "*b n 3"]):
    """ADD: mean ``|(R_est X + t_est) − (R_gt X + t_gt)|`` over model points ``(...)``."""
    d = _move(R_est, t_est, points) - _move(R_gt, t_gt, points)
    return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1)), axis=-1)


def adds(R_est, t_est, R_gt, t_gt, points: Float[Array, "*b n 3"]):
    """ADD-S: mean over ground-truth points of the distance to the closest estimated point.

    Quadratic in the number of points (``n × n`` distances): subsample large models.
    """
    a = _move(R_est, t_est, points)
    b = _move(R_gt, t_gt, points)
    d2 = jnp.sum((b[..., :, None, :] - a[..., None, :, :]) ** 2, axis=-1)
    return jnp.mean(jnp.sqrt(jnp.min(d2, axis=-1)), axis=-1)


def proj_2d(R_est, t_est, R_gt, t_gt, K: Float[Array, "*b 3 3"], points: Float[Array, "*b n 3"]):
    """Mean reprojection distance (pixels) of the model points between the two poses."""

    def project(R, t):
        h = jnp.einsum("...ij,...nj->...ni", K, _move(R, t, points))
        return h[..., :2] / h[..., 2:3]

    d = project(R_est, t_est) - project(R_gt, t_gt)
    return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1)), axis=-1)


# ----------------------------------------------------------------------------- tables

#: The metrics of the paper's position tables, in ``summarise_positions``' output.
POSITION_METRICS = (
    "proj_5", "proj_10", "proj_15", "proj_20", "add_10", "add_15", "add_25",
    "median_position_error_m", "mean_iou",
)  # fmt: skip


@dataclasses.dataclass
class PositionResult:
    """Per test frame ``(N,)``: position error (m), 2D projection error (px), ADD (m), IoU of
    the ellipse used with the projected ellipsoid, and whether a position was found (an
    invalid frame has infinite errors)."""

    position_error: np.ndarray
    proj_2d: np.ndarray
    add: np.ndarray
    iou: np.ndarray
    valid: np.ndarray


def summarise_positions(r: PositionResult, diameter: float) -> dict[str, float]:
    """The paper's table entries (``POSITION_METRICS``; fractions in [0, 1]) of per-frame
    results: 2D projection error below 5, 10, 15, 20 px; ADD below 10, 15, 25 % of the
    object's ``diameter`` (m); the median position error (m) and the mean IoU."""
    out = {f"proj_{k}": float(np.mean(r.proj_2d < k)) for k in (5, 10, 15, 20)}
    out.update({f"add_{k}": float(np.mean(r.add < k / 100 * diameter)) for k in (10, 15, 25)})
    out["median_position_error_m"] = float(np.median(r.position_error))
    out["mean_iou"] = float(np.mean(r.iou))
    return out


def summarise_poses(
    position_error, rotation_error_deg, within: tuple[tuple[float, float], ...] = ((0.2, 20.0),)
) -> dict:
    """Medians of per-frame errors ``(N,)`` (metres, degrees; ``inf`` or NaN for a frame
    without a pose) and the fraction of frames within each ``(metres, degrees)`` of
    ``within``: ``{"frames", "median_position_error_m", "median_rotation_error_deg",
    "within": [fractions]}``; a median is ``inf`` when over half the frames failed."""
    pe = np.asarray(position_error, np.float64)
    re = np.asarray(rotation_error_deg, np.float64)
    if pe.shape != re.shape or pe.ndim != 1:
        raise ValueError(f"errors must be two (N,) arrays, got {pe.shape} and {re.shape}")
    pe, re = np.where(np.isnan(pe), np.inf, pe), np.where(np.isnan(re), np.inf, re)
    return {
        "frames": len(pe),
        "median_position_error_m": float(np.median(pe)) if len(pe) else float("nan"),
        "median_rotation_error_deg": float(np.median(re)) if len(re) else float("nan"),
        "within": [float(np.mean((pe < m) & (re < d))) if len(pe) else 0.0 for m, d in within],
    }


# ----------------------------------------------------------------------------- intervals

#: Bootstrap replicates of every interval (at 95 %, the percentile method's Monte-Carlo error
#: is then ~1 % of the interval's width).
BOOTSTRAP_REPLICATES = 2000


def bootstrap(values, statistic=None, n: int = BOOTSTRAP_REPLICATES, seed: int = 0) -> np.ndarray:
    """``n`` bootstrap replicates ``(n,)`` of ``statistic`` over ``values (S, N)``: ``S``
    training seeds × ``N`` test frames (``(N,)``: one seed).

    Two-stage resampling: seeds with replacement, then frames with replacement, the same frame
    indices for every seed of a replicate (the seeds are evaluated on the same frames). The
    frame indices depend on ``(seed, N)`` only, not on ``S``: two methods evaluated on the same
    frames (one trained with several seeds, one without training) get the same frames in
    replicate ``i``, so the difference of their replicates is a paired bootstrap.
    ``statistic(x (n, S·N)) → (n,)``; default ``np.mean`` over axis 1. Infinite values (a
    frame without a pose) are kept: fractions and medians handle them.
    """
    v = np.asarray(values, np.float64)
    v = v[None] if v.ndim == 1 else v
    if v.ndim != 2 or v.shape[1] == 0 or v.shape[0] == 0:
        raise ValueError(f"values must be (seeds, frames) with both >= 1, got {v.shape}")
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    S, N = v.shape
    frames = np.random.default_rng([seed, 0]).integers(0, N, (n, N))
    seeds = np.random.default_rng([seed, 1]).integers(0, S, (n, S))
    sample = v[seeds[:, :, None], frames[:, None, :]].reshape(n, S * N)
    stat = (lambda x: np.mean(x, axis=1)) if statistic is None else statistic
    return np.asarray(stat(sample), np.float64)


def interval(replicates, estimate: float, level: float = 0.95) -> dict[str, float]:
    """``{"mean", "lo", "hi"}``: ``estimate`` and the percentile interval of its
    ``replicates (n,)`` at ``level``, as order statistics (so that infinite replicates, a
    median over frames that mostly failed, give an infinite bound rather than NaN)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    r = np.sort(np.asarray(replicates, np.float64).reshape(-1))
    if not len(r) or np.isnan(r).any():
        raise ValueError(f"replicates must be non-empty and not NaN, got {len(r)} values")
    n = len(r)
    lo = r[int(np.floor(n * (1 - level) / 2))]
    hi = r[max(int(np.ceil(n * (1 + level) / 2)) - 1, 0)]
    return {"mean": float(estimate), "lo": float(lo), "hi": float(hi)}


def within_noise(diff: dict[str, float]) -> bool:
    """Whether the interval ``{"lo", "hi"}`` of a difference of two methods holds 0 (a tie)."""
    return bool(diff["lo"] <= 0.0 <= diff["hi"])


def position_frames(r: PositionResult, diameter: float) -> dict[str, tuple[np.ndarray, str]]:
    """Per ``POSITION_METRICS`` entry, the per-frame values ``(N,)`` and the statistic
    (``"mean"`` or ``"median"``) whose value over the frames is ``summarise_positions``'s."""
    out = {f"proj_{k}": (np.asarray(r.proj_2d) < k, "mean") for k in (5, 10, 15, 20)}
    out.update({f"add_{k}": (np.asarray(r.add) < k / 100 * diameter, "mean")
                for k in (10, 15, 25)})  # fmt: skip
    out["median_position_error_m"] = (np.asarray(r.position_error, np.float64), "median")
    out["mean_iou"] = (np.asarray(r.iou, np.float64), "mean")
    return {k: (v.astype(np.float64), stat) for k, (v, stat) in out.items()}


#: The statistics over frames of the headline metrics, applied to each bootstrap replicate
#: ``(n, S·N) → (n,)``.
STATISTICS = {"mean": lambda x: np.mean(x, axis=1), "median": lambda x: np.median(x, axis=1)}


def with_interval(values, statistic: str = "mean", seed: int = 0) -> tuple[dict, np.ndarray]:
    """A headline metric of per-frame ``values (S, N)`` (``S`` training seeds × ``N`` test
    frames; ``(N,)``: one seed): ``(interval, replicates)``, the ``statistic`` (``"mean"`` or
    ``"median"``) over all ``S·N`` values with its 95 % bootstrap interval ``{"mean", "lo",
    "hi"}`` (``"mean"`` holds the estimate, whatever the statistic), and its ``bootstrap``
    replicates ``(n,)``. Two methods given the same ``seed`` and ``N`` are paired
    (``paired_difference``)."""
    if statistic not in STATISTICS:
        raise ValueError(f"statistic must be one of {list(STATISTICS)}, got {statistic!r}")
    v = np.asarray(values, np.float64)
    f = STATISTICS[statistic]
    rep = bootstrap(v, f, seed=seed)
    return interval(rep, float(f(v.reshape(1, -1))[0])), rep


def paired_difference(a: tuple[dict, np.ndarray], b: tuple[dict, np.ndarray]) -> dict | None:
    """``a − b`` of two ``with_interval`` results on the same frames and bootstrap seed:
    ``{"mean", "lo", "hi"}`` from the differences of their replicates; None where it has no
    interval (an estimate or replicate not finite: two infinite medians)."""
    (ia, ra), (ib, rb) = a, b
    if len(ra) != len(rb):
        raise ValueError(f"replicates differ in number: {len(ra)} and {len(rb)}")
    with np.errstate(invalid="ignore"):
        d, est = ra - rb, ia["mean"] - ib["mean"]
    return interval(d, est) if np.all(np.isfinite(d)) and np.isfinite(est) else None


def difference_table(a, b, metrics=None) -> dict:
    """``{metric: a − b}``: the ``paired_difference`` of two methods' ``with_interval`` results
    ``{metric: (interval, replicates)}`` on the same frames and bootstrap seed, as strict JSON,
    for each of ``metrics`` (default: ``a``'s); None where it has no interval or either method
    lacks the metric."""
    keys = list(a) if metrics is None else list(metrics)
    return {k: strict(paired_difference(a[k], b[k])) if k in a and k in b else None for k in keys}


def verdict(label: str, diff: dict | None, a: str, b: str, higher_is_better: bool = True) -> str:
    """``diff`` (``a − b``, ``paired_difference``) in words: ``"<label> +0.100 [+0.050,
    +0.150]: <a> better"``, ``"…: <b> better"`` or ``"…: tie (within noise)"`` when its
    interval holds 0."""
    if diff is None:
        return f"{label}: no interval (a median is infinite)"
    if within_noise(diff):
        words = "tie (within noise)"
    else:
        words = f"{a} better" if (diff["mean"] > 0) == higher_is_better else f"{b} better"
    return f"{label} {diff['mean']:+.3f} [{diff['lo']:+.3f}, {diff['hi']:+.3f}]: {words}"


def verdicts(diff: dict, compared, a: str, b: str) -> str:
    """``diff`` (``{metric: a − b}``, each ``paired_difference`` or None) in words for each
    ``(metric, label, higher_is_better)`` of ``compared``: ``verdict``s joined by ``"; "``."""
    return "; ".join(verdict(label, diff[k], a, b, higher) for k, label, higher in compared)


def interval_text(d: dict | None, spec: str = ".3f", missing: str = "–") -> str:
    """An interval ``{"mean", "lo", "hi"}`` as a table cell, ``"0.870 [0.850, 0.890]"`` in the
    format ``spec``; a None or infinite value (an infinite median, None in strict JSON) is
    ``∞``; no interval at all (None) is ``missing``."""
    if d is None:
        return missing
    num = lambda v: "∞" if v is None or not np.isfinite(v) else format(v, spec)
    return f"{num(d['mean'])} [{num(d['lo'])}, {num(d['hi'])}]"


def interval_scope(seeds: int, frames: str = "test frames") -> str:
    """What an interval is over, for a report: ``"training seeds × test frames"`` when
    ``seeds > 1``, else ``"test frames (one training seed)"``."""
    return f"training seeds × {frames}" if seeds > 1 else f"{frames} (one training seed)"


def strict(d: dict | None) -> dict | None:
    """An interval for strict JSON: an infinite or NaN value (a median over mostly failed
    frames) becomes None."""
    if d is None:
        return None
    return {k: (float(v) if np.isfinite(v) else None) for k, v in d.items()}
