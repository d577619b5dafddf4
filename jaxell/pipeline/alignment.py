"""A reconstruction in its own frame (SfM's: up to a similarity) against the truth's frame.

Where the truth is known (jaxell's synthetic scenes), a user's scene can be scored in metres:

- ``truth_cameras``: the frames' true cameras, named by file name as SfM names them;
- ``align_cameras``: the least-squares similarity from the registered cameras' centres to the
  true ones (``jaxell.geometry.umeyama``) and how well it fits (residuals, scale, rotations,
  intrinsics);
- ``reconstruction_errors``: per object, the aligned ellipsoid against the one the same boxes
  give with the true cameras (centre, axes, IoU of their projections into held-out views);
- ``alignment_table``, ``reconstruction_table``: both as Markdown tables.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from jaxell.data.types import CalibratedImage
from jaxell.geometry import Ellipsoid

__all__ = [
    "truth_cameras",
    "align_cameras",
    "reconstruction_errors",
    "alignment_table",
    "reconstruction_table",
]


def truth_cameras(frames: Sequence) -> dict[str, CalibratedImage]:
    """``{file name: CalibratedImage}``: the true camera of each ``BopFrame`` (``cam_*_w2c``),
    named by its image's file name (``image_path.name``), as ``run_sfm`` names it."""
    return {f.image_path.name: f.calibrated(name=f.image_path.name) for f in frames}


def align_cameras(
    cameras: Mapping[str, CalibratedImage], truth: Mapping[str, CalibratedImage]
) -> tuple[tuple[float, np.ndarray, np.ndarray], dict[str, float]]:
    """The similarity ``X ↦ s R X + t`` from the frame of ``cameras`` to the frame of
    ``truth`` (``{name: CalibratedImage}``; every name of ``cameras`` in ``truth``), fitted to
    the camera centres (≥ 3, not collinear), and how well it fits.

    **Returns:** ``((s, R (3, 3), t (3,) metres), stats)``; ``stats``: ``scale_sfm_to_m``
    (``s``), the centres' residual RMS and max (``centre_residual_rms_m``, ``…_max_m``), the
    median and max of ``|s d / d_true − 1|`` over the pairs of cameras more than 10 cm apart
    (``scale_error_median``, ``…_max``; 0 without such a pair), the median angle between the
    aligned and true rotations (``rotation_residual_median_deg``) and ``max |K − K_true|``
    (``intrinsics_error_max_px``).
    """
    from jaxell.geometry import umeyama
    from jaxell.metrics import rotation_error_deg

    names = sorted(cameras)
    A = np.stack([cameras[n].center for n in names])
    B = np.stack([truth[n].center for n in names])
    s, Ra, b = umeyama(A, B)
    res = np.linalg.norm(s * A @ Ra.T + b - B, axis=1)
    i, j = np.triu_indices(len(names), 1)
    d_s = np.linalg.norm(A[i] - A[j], axis=1)
    d_t = np.linalg.norm(B[i] - B[j], axis=1)
    keep = d_t > 0.1  # pairs too close give noisy ratios
    scale_err = np.abs(s * d_s[keep] / d_t[keep] - 1)
    R_al = np.stack([cameras[n].R @ Ra.T for n in names])
    R_tr = np.stack([truth[n].R for n in names])
    rot = np.asarray(rotation_error_deg(R_al, R_tr))
    K_err = np.abs(np.stack([cameras[n].K - truth[n].K for n in names])).max()
    stats = {
        "scale_sfm_to_m": float(s),
        "centre_residual_rms_m": float(np.sqrt(np.mean(res**2))),
        "centre_residual_max_m": float(res.max()),
        "scale_error_median": float(np.median(scale_err)) if keep.any() else 0.0,
        "scale_error_max": float(scale_err.max()) if keep.any() else 0.0,
        "rotation_residual_median_deg": float(np.median(rot)),
        "intrinsics_error_max_px": float(K_err),
    }
    return (s, Ra, b), stats


def _repeat(q: Ellipsoid, n: int) -> Ellipsoid:
    """An unbatched `Ellipsoid` repeated ``n`` times (strict rank promotion: no broadcasting)."""
    fields = (q.center, q.axes, q.rotation)
    return Ellipsoid(*(np.broadcast_to(np.asarray(x), (n, *np.shape(x))) for x in fields))


def reconstruction_errors(
    aligned: Ellipsoid,
    truth: Ellipsoid,
    scene,
    frames: Sequence,
    names: Mapping[int, str],
    min_visib: float,
) -> dict[str, dict]:
    """Per object of ``scene`` (``SceneModel``), its ellipsoid ``aligned (N,)`` (moved to the
    truth frame) against ``truth (N,)`` (the same boxes reconstructed with the true cameras),
    keyed by ``str(object_id)``: ``name`` (``names[category_id]``), ``centre_error_m``,
    ``axis_error_m`` and ``axis_error_rel`` (max over the sorted semi-axes), ``axes_truth_m``
    (sorted), and ``projection_iou_mean``, the mean IoU of the two projections by the true
    cameras of the ``BopFrame``s ``frames`` where the object is at least ``min_visib``
    visible and both project (NaN in none), over ``test_views`` such frames.
    """
    from jaxell.geometry import ellipse_iou, project_ellipsoid

    out = {}
    P = np.stack([f.calibrated(name=f.image_path.name).P for f in frames])
    for n, oid in enumerate(scene.object_ids):
        a = np.sort(np.asarray(aligned.axes[n]))
        b = np.sort(np.asarray(truth.axes[n]))
        e1, ok1 = project_ellipsoid(_repeat(aligned[n], len(P)), P)
        e2, ok2 = project_ellipsoid(_repeat(truth[n], len(P)), P)
        vis = np.array(
            [any(o.gt_index == oid and (o.visib_fract or 0) >= min_visib for o in f.objects)
             for f in frames]
        )  # fmt: skip
        sel = np.asarray(ok1) & np.asarray(ok2) & vis
        iou = np.asarray(ellipse_iou(e1, e2))[sel]
        out[str(int(oid))] = {
            "name": names[int(scene.category_ids[n])],
            "centre_error_m": float(np.linalg.norm(aligned.center[n] - truth.center[n])),
            "axis_error_m": float(np.abs(a - b).max()),
            "axis_error_rel": float(np.abs(a / b - 1).max()),
            "axes_truth_m": b.tolist(),
            "projection_iou_mean": float(iou.mean()) if len(iou) else float("nan"),
            "test_views": int(sel.sum()),
        }
    return out


def alignment_table(s: Mapping) -> list[str]:
    """The lines of a Markdown table of ``align_cameras``'s stats ``s`` with the number of
    ``registered`` of ``train_images`` and their ``registration_rate``."""
    return [
        "| registered | rate | scale (m per SfM unit) | scale error median / max "
        "| centre residual RMS / max (m) | rotation residual median (°) | max \\|ΔK\\| (px) |",
        "|---|---|---|---|---|---|---|",
        f"| {s['registered']}/{s['train_images']} | {s['registration_rate']:.2f} "
        f"| {s['scale_sfm_to_m']:.4f} | {s['scale_error_median']:.2e} / {s['scale_error_max']:.2e}"
        f" | {s['centre_residual_rms_m']:.4f} / {s['centre_residual_max_m']:.4f} "
        f"| {s['rotation_residual_median_deg']:.3f} | {s['intrinsics_error_max_px']:.2f} |",
    ]


def reconstruction_table(errors: Mapping[str, Mapping]) -> list[str]:
    """The lines of a Markdown table of ``reconstruction_errors``, one row per object."""
    lines = [
        "| object | name | centre error (m) | axis error (m) | axis error (rel.) "
        "| projection IoU (test views) | views |",
        "|---|---|---|---|---|---|---|",
    ]
    for oid, e in errors.items():
        lines.append(
            f"| {oid} | {e['name']} | {e['centre_error_m']:.4f} | {e['axis_error_m']:.4f} "
            f"| {e['axis_error_rel']:.4f} | {e['projection_iou_mean']:.4f} | {e['test_views']} |"
        )
    return lines
