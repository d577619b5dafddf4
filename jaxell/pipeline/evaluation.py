"""Full 6-DoF localisation on a test set: the paper's virtual-scene protocol (Table 1).

A ``PoseTestSet`` is what such an evaluation needs: the scene model, each instance's training
views, the test frames with their true visible objects and a group per frame. ``room_test_set``
builds it from a synthetic ``room`` (distinct trajectories: three near ones train, a fourth near
one is the in-distribution test, the far one the far test; ``trajectory_split``) and
``sevenscenes_test_set`` from a 7-Scenes scene and its scene model. ``simulate_test_detections``
gives each test frame a detector's output (seeded by the frame's name), ``localize_test_set``
localises every frame with the predicted or the inscribed ellipses and scores it against the
truth, ``localize_runs`` does so per training seed and method and resumes from its cache, and
``group_summaries`` gives each group's headline (valid fraction, median errors) with 95 %
bootstrap intervals over training seeds × test frames and the paired difference of the methods
(``jaxell.metrics.with_interval`` / ``paired_difference``).

Frame records (``localize_test_set``'s rows) are JSON: ``name``, ``group``, ``detections``,
``ok``, ``solver``, ``reason``, ``position_error_m``, ``rotation_error_deg`` (None without a
pose), ``valid`` (< ``VALID_M`` and < ``VALID_DEG``), world→camera ``R``, ``t`` and
``predict_ms``, ``localize_ms``.
"""

from __future__ import annotations

import dataclasses
import json
import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "METHODS",
    "PoseTestSet",
    "VALID_DEG",
    "VALID_M",
    "group_summaries",
    "localize_runs",
    "localize_test_set",
    "pose_difference",
    "pose_summary",
    "pose_table",
    "pose_verdicts",
    "read_test_detections",
    "room_test_set",
    "sevenscenes_test_set",
    "simulate_test_detections",
    "split_description",
    "trajectory_split",
]

#: A localisation is valid within this position (m) and orientation (degrees) error.
VALID_M, VALID_DEG = 0.20, 20.0
#: The compared ellipses: each candidate instance's network, or the box's inscribed ellipse.
METHODS = ("predicted", "inscribed")


@dataclasses.dataclass(eq=False)
class PoseTestSet:
    """What localisation needs: the ``scene`` model, each instance's training views ``train``
    (``{object_id: [ObjectView]}``), the ``test`` images (``CalibratedImage``), their true
    visible objects ``test_views`` (``[[ObjectView]]``, for simulated detections; empty
    without truth boxes), each test frame's ``groups`` entry (``in_distribution``/``far``, or
    the 7-Scenes sequence) and facts for the report (``info``)."""

    scene: object
    train: dict
    test: list
    test_views: list
    groups: list
    info: dict

    def every(self, max_test: int) -> PoseTestSet:
        """At most ``max_test`` test frames, evenly spaced (a short run still sees each
        trajectory)."""
        step = -(-len(self.test) // max_test)
        return dataclasses.replace(self, test=self.test[::step],
                                   test_views=self.test_views[::step],
                                   groups=self.groups[::step])  # fmt: skip


def trajectory_split(im_ids: Sequence[int]) -> tuple[list[str], dict]:
    """Each room view's role, ``"train"``, ``"in_distribution"`` or ``"far"``, and the
    trajectories (``jaxell.data.synth.scenes.room_trajectory``) of each role: the near
    trajectories train but the last, which is the in-distribution test; far ones are the far
    test. Views of one trajectory alone: its first half trains, its second half tests."""
    from jaxell.data.synth.scenes import room_trajectory

    traj = [room_trajectory(i) for i in im_ids]
    near = sorted({k for k, kind in traj if kind == "near"})
    if len({k for k, _ in traj}) < 2:
        half = len(im_ids) // 2
        roles = ["train" if n < half else "in_distribution" for n in range(len(im_ids))]
        return roles, {"train": [0], "in_distribution": [0], "far": []}
    test_near = near[-1] if len(near) > 1 else None
    roles = [
        "far" if kind == "far" else "in_distribution" if k == test_near else "train"
        for k, kind in traj
    ]
    ks = lambda role: sorted({k for (k, _), r in zip(traj, roles, strict=True) if r == role})
    return roles, {r: ks(r) for r in ("train", "in_distribution", "far")}


def room_test_set(
    root: Path,
    images: int,
    objects: Sequence[int] | None = None,
    recon_views: int = 3,
    min_visib: float = 0.3,
    seed: int = 0,
) -> PoseTestSet:
    """The synthetic room at ``root`` (its first ``images`` views, ``trajectory_split``): one
    ellipsoid per instance (``objects``, default all) from ``recon_views`` training views'
    boxes (``scene_from_views``), training views ≥ 50 % visible, test views' objects ≥
    ``min_visib`` visible. Raises ValueError naming unknown or unmodellable instances (of
    ``objects``)."""
    from jaxell.data import BopDataset, frame_views
    from jaxell.data.synth.objects import by_id
    from jaxell.pipeline.scenes import scene_from_views

    frames = sorted(BopDataset(root, "test", scenes=[1]), key=lambda f: f.im_id)
    frames = [f for f in frames if f.im_id < images]
    roles, trajectories = trajectory_split([f.im_id for f in frames])
    test = [(f, r) for f, r in zip(frames, roles, strict=True) if r != "train"]
    centres = np.stack([-f.R_w2c.T @ f.t_w2c for f in frames])
    dist = np.linalg.norm(centres[:, :2] - centres[:, :2].mean(0), axis=1)
    ids = sorted({o.gt_index for f in frames for o in f.objects})
    if objects is not None:
        unknown = set(objects) - set(ids)
        if unknown:
            raise ValueError(f"unknown instance ids {sorted(unknown)}; known: {ids}")
        ids = [i for i in ids if i in set(objects)]
    train = {i: [] for i in ids}
    for f in (f for f, r in zip(frames, roles, strict=True) if r == "train"):
        for v in frame_views(f, 0.5):
            if v.object_id in train:
                train[v.object_id].append(v)
    labels = {c: by_id(c) for c in {o.obj_id for f in frames for o in f.objects}}
    scene, _, skipped = scene_from_views(train, recon_views, labels, np.array([0.0, 0, 1]))
    if skipped:
        raise ValueError(
            f"instances {skipped} are visible in too few training views for {recon_views} "
            "annotations (use more images or leave them out)"
        )
    role_of = np.array(roles)
    span = lambda role: ([float(dist[role_of == role].min()), float(dist[role_of == role].max())]
                         if (role_of == role).any() else None)  # fmt: skip
    info = {
        "data": f"synthetic room ({root}, seed {seed}, {len(frames)} views)",
        "train_views": roles.count("train"),
        "trajectories": trajectories,
        "distance_m": {r: span(r) for r in ("train", "in_distribution", "far")},
    }
    return PoseTestSet(
        scene, train, [f.calibrated() for f, _ in test],
        [[v for v in frame_views(f, min_visib) if v.object_id in train] for f, _ in test],
        [r for _, r in test], info,
    )  # fmt: skip


def sevenscenes_test_set(folder: Path, scene_model: Path, objects=None) -> PoseTestSet:
    """A 7-Scenes scene ``folder`` with its ``scene_model`` JSON: training views labelled by
    projection (``annotate``) with the label's box clipped to the image as the crop box
    (``label_views``); test frames = the test split's frames, grouped by sequence (no true
    boxes: detections must come from a file)."""
    from jaxell.data import SceneModel, SevenScenes, annotate
    from jaxell.data.views import label_views

    scene = SceneModel.load(scene_model)
    root, name = folder.parent, folder.name
    cams = SevenScenes(root, name, "train").calibrated_images()
    test = [f.calibrated() for f in SevenScenes(root, name, "test")]
    ids = list(scene.object_ids) if objects is None else list(objects)
    train = {int(i): [] for i in ids}
    for v in label_views(annotate(scene, cams), {c.name: c for c in cams}):
        if v.object_id in train:
            train[v.object_id].append(v)
    groups = [c.name.split("/")[0] for c in test]
    info = {"data": f"7-Scenes {folder}", "train_views": len(cams)}
    return PoseTestSet(scene, train, test, [[] for _ in test], groups, info)


def simulate_test_detections(ts: PoseTestSet, seed: int, jitter: float, miss: float, fp: float):
    """Each test frame's detections simulated from its true views (``simulate_detections``;
    the generator seeded by ``seed`` and the frame's name, so a frame's detections do not
    depend on the other frames); false positives draw from the scene's categories."""
    from jaxell.pipeline.simulate import simulate_detections

    cats = np.unique(ts.scene.category_ids)
    dets = []
    for c, views in zip(ts.test, ts.test_views, strict=True):
        rng = np.random.default_rng([seed, zlib.crc32(c.name.encode())])
        noise = {"jitter": jitter, "miss": miss, "fp": fp}
        dets.append(simulate_detections(views, c.width, c.height, cats, rng, **noise))
    return dets


def read_test_detections(ts: PoseTestSet, path: Path, bbox_format: str = "xyxy") -> list:
    """Each test frame's detections from a detections file (``load_detections``; a frame the
    file does not name has none)."""
    from jaxell.detections import Detections, find_detections, load_detections

    table = load_detections(path, bbox_format)
    found = [find_detections(table, c.name) for c in ts.test]
    return [Detections(np.zeros((0, 4)), [], []) if d is None else d for d in found]


def localize_test_set(ts: PoseTestSet, dets, nets, config, method: str, tta: int = 1):
    """Every test frame localised with one ``method`` of ``METHODS`` (``predicted``: each
    detection's ellipses from its candidate instances' networks ``nets``, ``tta`` test-time
    views; ``inscribed``: the boxes') in one ``localize_frames`` call (compiled first: the
    timing excludes compilation) and scored against the frame's camera. In a multi-process run
    each process takes its share of the frames. Returns ``(rows, timing)``: one frame record
    per test frame (module docstring) and ``localize_frames``'s timing."""
    from tqdm import tqdm

    from jaxell.data import read_rgb
    from jaxell.metrics import position_error, rotation_error_deg
    from jaxell.pipeline import distributed as dist
    from jaxell.pipeline.ellipses import with_predicted_ellipses
    from jaxell.pipeline.localization import localize_frames, merge_timings

    mine = dist.shard(len(ts.test))
    inputs, predict_ms = [], []
    for i in tqdm(mine, desc=method, unit="frame"):
        c, d = ts.test[i], dets[i]
        t0 = time.perf_counter()
        if method == "predicted" and len(d):
            d = with_predicted_ellipses(read_rgb(c.path), d, ts.scene, nets, tta)
        predict_ms.append(1000 * (time.perf_counter() - t0))
        inputs.append(d)
    K = np.stack([ts.test[i].K for i in mine]).reshape(-1, 3, 3)
    locs, timing = localize_frames(inputs, ts.scene, K, config, warmup=True, distributed=False)
    rows = []
    for i, d, loc, pm, lm in zip(mine, inputs, locs, predict_ms, timing.pop("ms"), strict=True):
        c = ts.test[i]
        pe = float(position_error(loc.R, loc.t, c.R, c.t)) if loc.ok else None
        re = float(rotation_error_deg(loc.R, c.R)) if loc.ok else None
        rows.append({
            "name": c.name, "group": ts.groups[i], "detections": len(d), "ok": bool(loc.ok),
            "solver": loc.solver, "reason": loc.reason, "position_error_m": pe,
            "rotation_error_deg": re, "valid": bool(loc.ok and pe < VALID_M and re < VALID_DEG),
            "R": loc.R.tolist() if loc.ok else None, "t": loc.t.tolist() if loc.ok else None,
            "predict_ms": pm, "localize_ms": lm,
        })  # fmt: skip
    return dist.gather(rows, len(ts.test)), merge_timings(dist.allgather(timing))


def localize_runs(ts: PoseTestSet, dets, nets: dict, config, tta: int, out: Path, key: dict):
    """``localize_test_set`` for each method and training seed (``nets``: ``{seed: networks}``
    in order; the inscribed ellipses need no network: one run), each cached in ``out`` as
    ``localization_<method>[-seed<s>].json`` and reused while its ``key`` (what the rows
    depend on besides the networks: detections, RANSAC settings …) is unchanged. Returns
    ``({method: [rows per seed]}, {method: timing})``."""
    from jaxell.io import write_json_atomic
    from jaxell.pipeline import distributed as dist

    seeds = list(nets)
    runs, timings = {m: [] for m in METHODS}, {}
    for method in METHODS:
        for k, seed in enumerate(seeds if method == "predicted" else seeds[:1]):
            cache = out / (f"localization_{method}.json" if k == 0
                           else f"localization_{method}-seed{seed}.json")  # fmt: skip
            got = json.loads(cache.read_text()) if dist.is_writer() and cache.is_file() else {}
            got = dist.broadcast(got)
            if got.get("key") != key:
                rows, timing = localize_test_set(ts, dets, nets[seed], config, method, tta)
                got = {"key": key, "frames": rows, "timing": timing}
                if dist.is_writer():
                    write_json_atomic(cache, got)
            runs[method].append(got["frames"])
            timings.setdefault(method, got["timing"])
    return runs, timings


# ----------------------------------------------------------------------------- headline

#: The per-frame values behind each headline metric, and their statistic over frames.
_HEADLINE = (
    ("valid_20cm_20deg", "valid", "mean"),
    ("median_position_error_m", "position_error_m", "median"),
    ("median_rotation_error_deg", "rotation_error_deg", "median"),
)


def _headline(runs: list[list[dict]]) -> dict:
    """``with_interval`` of each headline metric over seeds × frames (a failed frame: an
    infinite error); methods on the same frames are paired."""
    from jaxell.metrics import with_interval

    def value(r, key):
        if key == "valid":
            return float(r["valid"])
        return np.inf if r[key] is None else r[key]

    table = lambda key: np.array([[value(r, key) for r in rows] for rows in runs], np.float64)
    return {name: with_interval(table(key), stat) for name, key, stat in _HEADLINE}


def pose_summary(runs: list[list[dict]]) -> dict:
    """One method on one group of frames, ``runs``: the frame records of each training seed.
    Headline metrics (valid fraction, median errors) as ``{"mean", "lo", "hi"}`` (``mean``:
    the value over all seeds' frames; an infinite median, over half the frames failed, is
    None), the fraction localised and median / mean timings."""
    from jaxell.metrics import strict

    rows = [r for rs in runs for r in rs]
    if not rows:
        return {"frames": 0}
    got = _headline(runs)
    out = {"frames": len(runs[0]), "seeds": len(runs),
           "localized": float(np.mean([r["ok"] for r in rows]))}  # fmt: skip
    out.update({name: strict(got[name][0]) for name, _, _ in _HEADLINE})
    out.update({
        # Batched frames share one timed call (compiled before); single frames include
        # their compilation, which the median mostly excludes.
        "localize_ms_median": float(np.median([r["localize_ms"] for r in rows])),
        "localize_ms_mean": float(np.mean([r["localize_ms"] for r in rows])),
        "predict_ms_median": float(np.median([r["predict_ms"] for r in rows])),
    })  # fmt: skip
    return out


def pose_difference(runs_a: list[list[dict]], runs_b: list[list[dict]]) -> dict:
    """Paired difference a − b of the headline metrics on the same frames, ``{"mean", "lo",
    "hi"}`` each (None where a median is infinite), and the ratio of the median position
    errors ``position_error_ratio`` (a / b, None if either is infinite)."""
    from jaxell.metrics import paired_difference

    a, b = _headline(runs_a), _headline(runs_b)
    out = {name: paired_difference(a[name], b[name]) for name, _, _ in _HEADLINE}
    pa = a["median_position_error_m"][0]["mean"]
    pb = b["median_position_error_m"][0]["mean"]
    finite = np.isfinite(pa) and np.isfinite(pb) and pb > 0
    out["position_error_ratio"] = float(pa / pb) if finite else None
    return out


def group_summaries(runs: dict, groups: Sequence[str]) -> tuple[dict, dict]:
    """``pose_summary`` of each method of ``runs`` (``{method: [rows per seed]}``) over all
    frames (``"all"``) and, with several groups, per group of ``groups``; and the
    ``pose_difference`` predicted − inscribed of each."""
    names = sorted(set(groups))
    select = lambda rs, g: [[x for x in rows if g is None or x["group"] == g] for rows in rs]
    summary, differences = {}, {}
    for g in [None, *names] if len(names) > 1 else [None]:
        name = "all" if g is None else g
        summary[name] = {m: pose_summary(select(r, g)) for m, r in runs.items()}
        if "predicted" in runs and select(runs["inscribed"], g)[0]:
            differences[name] = pose_difference(
                select(runs["predicted"], g), select(runs["inscribed"], g)
            )
    return summary, differences


def pose_verdicts(diff: dict) -> str:
    """A ``pose_difference`` predicted − inscribed in words (``jaxell.metrics.verdict``)."""
    from jaxell.metrics import verdicts

    compared = (("valid_20cm_20deg", "valid", True),
                ("median_position_error_m", "median position error", False))  # fmt: skip
    parts = [verdicts(diff, compared, "predicted", "inscribed")]
    r = diff["position_error_ratio"]
    if r is not None:
        parts.append(f"median position error ratio predicted / inscribed {r:.2f}")
    return "; ".join(parts)


def pose_table(summary: dict) -> list[str]:
    """``group_summaries``'s summary as the lines of a Markdown table."""
    from jaxell.metrics import interval_text as cell

    lines = [
        "| group | method | frames | localised | median pos. err. (m) | median rot. err. (°) "
        "| valid (<20 cm, <20°) | localise ms/frame (median) | predict ms/frame (median) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for group, per in summary.items():
        for m, s in per.items():
            if s.get("frames"):
                lines.append(
                    f"| {group} | {m} | {s['frames']} | {s['localized']:.2f} "
                    f"| {cell(s['median_position_error_m'], '.3f')} "
                    f"| {cell(s['median_rotation_error_deg'], '.2f')} "
                    f"| {cell(s['valid_20cm_20deg'], '.2f')} | {s['localize_ms_median']:.1f} "
                    f"| {s['predict_ms_median']:.1f} |"
                )
    return lines


def split_description(info: dict) -> list[str]:
    """A room test set's split (``info`` of ``room_test_set``) as report lines: each role's
    trajectories and distance range; nothing for other test sets."""
    if "distance_m" not in info:
        return []
    d, t = info["distance_m"], info["trajectories"]
    part = lambda r: (f"{r.replace('_', '-')} trajectories {t[r]} at {d[r][0]:.2f}–{d[r][1]:.2f} m"
                      if d.get(r) else None)  # fmt: skip
    said = [p for p in map(part, ("train", "in_distribution", "far")) if p]
    return [
        "Split: " + "; ".join(said) + " (horizontal distance to the cameras' centroid).",
        "",
    ]
