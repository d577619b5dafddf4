"""Camera positions from one object over training seeds: what the position experiments share.

``experiments.linemod_position`` (the paper's Tables 2–4), ``ellipsoid_influence`` and
``detection_noise`` run one procedure. The object: ``position_object`` prepares it as
``split_object`` does, with its labels, its test views' noisy orientations and model points
(a ``PositionObject``; ``with_ellipsoid`` relabels it with another ellipsoid, e.g. one of
``deformed``'s ``ELLIPSOID_VARIANTS``). The networks: one per training seed
(``training_seeds``, ``seed_configs``), trained by ``train_seeds`` into runs named by
``seed_runs`` (``<name>``, ``<name>-seed<s>``; a folder of such runs is reused), each a
``SeedNetwork``. The positions: ``seed_positions`` predicts each test ellipse with every
network and gives the per-frame errors of P1E per method (predicted, one run per seed; the
``BASELINES``, one run), as JSON cached between runs (``cached_entry``, ``ellipsoid_json``).

The intervals: ``position_intervals`` gives each metric of a ``PositionResult`` of ``S`` seeds
× ``N`` frames (``joined_results``) as ``jaxell.metrics.with_interval`` does, ``(interval,
replicates)``, the bootstrap seeded by the object so that its methods are paired
(``PositionObject.intervals``; ``method_intervals`` for the stored runs of every method);
``interval_table`` and ``jaxell.metrics.difference_table`` give them and the paired differences
as strict JSON. Over objects (``summarise_objects``): ``averaged`` (the objects' replicates
averaged) and ``replicate_difference`` (a difference that keeps its replicates). The reports:
``markdown_intervals``, ``verdict_line`` (a difference in words) and ``position_error_figure``
(cumulative error curves).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxell.data.views import ObjectView
from jaxell.geometry import Ellipse, Ellipsoid, ellipse_from_box
from jaxell.metrics import (
    POSITION_METRICS,
    PositionResult,
    interval,
    interval_text,
    position_frames,
    strict,
    verdicts,
    with_interval,
)
from jaxell.pipeline.objects import (
    evaluate_positions,
    labelled,
    model_sample,
    noisy_orientations,
    position_frames_json,
    position_result_json,
    project_labels,
    split_object,
)
from jaxell.pipeline.training import PendingRun, predict_views, train_object, validation_iou

__all__ = [
    "training_seeds",
    "seed_configs",
    "seed_runs",
    "cached_entry",
    "settings_key",
    "NOT_SETTINGS",
    "PositionObject",
    "position_object",
    "with_ellipsoid",
    "SeedNetwork",
    "train_seeds",
    "SeedPositions",
    "BASELINES",
    "seed_positions",
    "joined_results",
    "position_intervals",
    "method_intervals",
    "interval_table",
    "averaged",
    "replicate_difference",
    "summarise_objects",
    "ELLIPSOID_VARIANTS",
    "deformed",
    "ellipsoid_json",
    "ellipsoid_from_json",
    "markdown_intervals",
    "verdict_line",
    "position_error_figure",
]


def training_seeds(seed: int, n: int) -> list[int]:
    """The ``n`` training seeds ``seed … seed+n−1`` (``--seed``, ``--seeds``)."""
    return [seed + k for k in range(n)]


def seed_configs(preset: str, seed: int, n: int, **fields) -> list:
    """The ``TrainConfig`` of ``preset`` with ``fields`` (``jaxell.nn.train.training_config``:
    ``epochs=…``, ``batch_size=…``, …) for each of the training seeds ``training_seeds(seed,
    n)``."""
    from jaxell.nn.train import training_config

    return [training_config(preset, seed=s, **fields) for s in training_seeds(seed, n)]


def seed_runs(name: str, seeds: Sequence[int]) -> list[str]:
    """The run folders of one network per training seed: ``name`` for the first seed,
    ``name-seed<s>`` for the others (the names other experiments reuse)."""
    return [name if k == 0 else f"{name}-seed{s}" for k, s in enumerate(seeds)]


#: Arguments that do not change what a cached result holds (where it is written, progress
#: bars, the processes of a multi-process run).
NOT_SETTINGS = frozenset({"out", "no_progress", "coordinator", "num_processes", "process_id"})


def settings_key(args, ignore: Sequence[str] = ()) -> dict:
    """An experiment's parsed arguments (an ``argparse.Namespace``) as a cache key: every one
    but ``NOT_SETTINGS`` and ``ignore``, paths made absolute, as JSON holds them. A cached
    result stored with it is reused only by a run with the same data and settings."""
    skip = NOT_SETTINGS | set(ignore)
    d = {k: str(Path(v).absolute()) if isinstance(v, Path) else v
         for k, v in sorted(vars(args).items()) if k not in skip}  # fmt: skip
    return json.loads(json.dumps(d))


def cached_entry(path, expected: Mapping) -> dict | None:
    """The JSON entry at ``path`` if it exists and holds every ``key: value`` of ``expected``
    (the settings it was computed for, compared as JSON stores them: a tuple is a list), else
    None."""
    path = Path(path)
    if path.is_file():
        entry = json.loads(path.read_text())
        if all(entry.get(k) == v for k, v in json.loads(json.dumps(dict(expected))).items()):
            return entry
    return None


@dataclasses.dataclass(frozen=True)
class PositionObject:
    """One object prepared for camera positions from one ellipse: its ``train`` views with
    their ``train_labels`` ``(M,)``, its ``test`` views with ``test_labels`` ``(N,)`` (the
    ``ellipsoid`` projected), the test views' noisy orientations ``R_noisy (N, 3, 3)``, the model
    ``points (P, 3)`` (m) and ``diameter`` (m), and ``seed``, that of the split, the noise and
    the validation split of every network."""

    obj_id: int
    seed: int
    ellipsoid: Ellipsoid
    train: list[ObjectView]
    train_labels: Ellipse
    test: list[ObjectView]
    test_labels: Ellipse
    R_noisy: np.ndarray
    points: np.ndarray
    diameter: float

    @property
    def boxes(self) -> np.ndarray:
        """The test views' boxes ``(N, 4)`` xyxy, pixels."""
        return np.stack([v.box for v in self.test])

    @property
    def inscribed(self) -> Ellipse:
        """The ellipses inscribed in the test boxes ``(N,)``: the baseline."""
        return ellipse_from_box(self.boxes)

    def positions(self, ellipses: Ellipse) -> PositionResult:
        """``evaluate_positions`` of the test views' ``ellipses (N,)``."""
        return evaluate_positions(ellipses, self.ellipsoid, self.test, self.R_noisy,
                                  self.points, self.test_labels)  # fmt: skip

    def frames(self, runs: Sequence[Ellipse]) -> list[dict]:
        """Per run (training seed), ``position_frames_json`` of its test ellipses ``(N,)``."""
        return [position_frames_json(self.positions(e)) for e in runs]

    def intervals(self, runs: Sequence[Ellipse], metrics: Sequence[str] = POSITION_METRICS):
        """``position_intervals`` of the positions from the test ellipses of each run (training
        seed), the bootstrap seeded by ``obj_id`` (the methods of an object are paired)."""
        r, seeds = joined_results([self.positions(e) for e in runs])
        return position_intervals(r, seeds, self.diameter, self.obj_id, metrics)


def _every_view(ellipsoid: Ellipsoid, views: Sequence[ObjectView]) -> Ellipse:
    labels, ok = project_labels(ellipsoid, views)
    if not ok.all():
        raise ValueError("the ellipsoid is not in front of every camera")
    return labels


def position_object(
    root,
    split: str,
    obj_id: int,
    seed: int,
    noise_deg: float,
    *,
    limit: int | None = None,
    every_view: bool = False,
) -> PositionObject:
    """``obj_id`` of the BOP dataset ``root/split`` as the position experiments prepare it:
    ``split_object`` (``seed``; ``limit``: the first views only), every view labelled by
    projecting the ellipsoid (those where it does not project dropped, as ``labelled`` does;
    ``every_view``: kept, and ``ValueError`` if there is one), the test orientations perturbed
    by U(−``noise_deg``, ``noise_deg``) degrees per Euler angle (``noisy_orientations``, seeded
    by ``[seed, obj_id]``) and ``model_sample``. ``ValueError`` if too few views are usable."""
    obj = split_object(root, split, obj_id, seed, limit=limit)
    if every_view:
        train, train_labels = obj.train, _every_view(obj.ellipsoid, obj.train)
        test, test_labels = obj.test, _every_view(obj.ellipsoid, obj.test)
    else:
        train, train_labels = labelled(obj.ellipsoid, obj.train)
        test, test_labels = labelled(obj.ellipsoid, obj.test)
    R_noisy = noisy_orientations(test, [seed, obj_id], noise_deg)
    points, diameter = model_sample(root, obj_id)
    return PositionObject(obj_id, seed, obj.ellipsoid, train, train_labels, test, test_labels,
                          R_noisy, points, diameter)  # fmt: skip


def with_ellipsoid(o: PositionObject, ellipsoid: Ellipsoid) -> PositionObject:
    """``o`` with another ``ellipsoid`` (unbatched): the same views and orientations, every view
    relabelled by projecting it; ``ValueError`` if it is not in front of every camera."""
    return dataclasses.replace(
        o, ellipsoid=ellipsoid, train_labels=_every_view(ellipsoid, o.train),
        test_labels=_every_view(ellipsoid, o.test),
    )  # fmt: skip


class SeedNetwork(NamedTuple):
    """One training seed's network: the ``network``, its best validation IoU (None when
    reused or not validated), the folder of its ``checkpoint``, and the ``PendingRun`` a
    process of a multi-process run leaves to process 0 (else None)."""

    network: object
    best_iou: float | None
    checkpoint: Path
    pending: PendingRun | None = None


def train_seeds(
    views: Sequence[ObjectView],
    labels: Ellipse,
    configs: Sequence,
    runs,
    name: str,
    *,
    seed,
    reuse=None,
    progress: bool = False,
) -> list[SeedNetwork]:
    """One network per ``TrainConfig`` of ``configs`` (a training seed each, ``config.seed``),
    trained by ``train_object`` on ``views`` with ``labels (M,)`` into ``runs/<run>``, the runs
    named by ``seed_runs(name, …)`` (a finished run is resumed). ``seed``: of the validation
    split, the same for every network. ``reuse``: a folder of runs named alike; a run whose
    ``best`` checkpoint is there is loaded instead of trained. ``ValueError`` if the views do
    not fill a batch."""
    from jaxell.nn.predict import load_network

    out = []
    for cfg, run in zip(configs, seed_runs(name, [c.seed for c in configs]), strict=True):
        given = None if reuse is None else Path(reuse) / run / "best"
        if given is not None and (given / "train.json").is_file():
            out.append(SeedNetwork(load_network(given), None, given))
            continue
        t = train_object(views, labels, cfg, Path(runs) / run, seed=seed, progress=progress)
        iou = validation_iou(t.result.best_iou)
        out.append(SeedNetwork(t.network, iou, Path(runs) / run / "best", t.pending))
    return out


class SeedPositions(NamedTuple):
    """One object's networks, a training seed each (``SeedNetwork``), the ellipses each
    predicts on the test views (``Ellipse (N,)`` per seed), and the per-frame errors of every
    method, ``{method: [position_frames_json of a run]}``: ``"predicted"`` one run per seed,
    each baseline one run."""

    networks: list[SeedNetwork]
    predicted: list[Ellipse]
    frames: dict[str, list[dict]]


#: The baselines ``seed_positions`` can score: the ellipse inscribed in the box, and the
#: projected ellipsoid itself (the label: the floor left by the orientation noise alone).
BASELINES = ("inscribed", "projected")


def seed_positions(
    o: PositionObject,
    configs: Sequence,
    runs,
    name: str,
    *,
    tta: int = 1,
    images=None,
    baselines: Sequence[str] = ("inscribed",),
    progress: bool = False,
) -> SeedPositions:
    """The paper's experiment on one object: a network per training config (``train_seeds``
    into ``runs``, named after ``name``), the ellipse of each test box predicted by each
    (``predict_views``: ``tta`` test-time views; ``images``: the test RGB images if in memory),
    and the P1E positions from them and from each of ``baselines`` (``BASELINES``)."""
    nets = train_seeds(o.train, o.train_labels, configs, runs, name, seed=o.seed,
                       progress=progress)  # fmt: skip
    pred = [predict_views(o.test, n.network, images, tta=tta) for n in nets]
    base = {"inscribed": o.inscribed, "projected": o.test_labels}
    frames = {"predicted": o.frames(pred), **{b: o.frames([base[b]]) for b in baselines}}
    return SeedPositions(nets, pred, frames)


def joined_results(runs: Sequence[PositionResult]) -> tuple[PositionResult, int]:
    """``S`` runs (training seeds) on the same ``N`` frames as one ``PositionResult (S·N,)``,
    seeds concatenated, and ``S`` (as ``position_result_json`` reads them)."""
    fields = [f.name for f in dataclasses.fields(PositionResult)]
    joined = {k: np.concatenate([np.asarray(getattr(r, k)) for r in runs]) for k in fields}
    return PositionResult(**joined), len(runs)


def position_intervals(
    r: PositionResult,
    seeds: int,
    diameter: float,
    seed: int,
    metrics: Sequence[str] = POSITION_METRICS,
) -> dict[str, tuple[dict, np.ndarray]]:
    """Per metric, ``with_interval`` ``(interval, replicates)`` of ``r (S·N,)``: ``seeds`` runs
    on the same ``N`` frames, seeds concatenated. ``metrics``: of ``POSITION_METRICS``
    (``position_frames``; ``diameter`` in metres) and ``"p1e_solved"``, the fraction of frames
    with a position. ``seed``: the bootstrap's (the object's: methods given the same one are
    paired)."""
    values = position_frames(r, diameter)
    values["p1e_solved"] = (np.asarray(r.valid).astype(np.float64), "mean")
    return {k: with_interval(values[k][0].reshape(seeds, -1), values[k][1], seed=seed)
            for k in metrics}  # fmt: skip


def method_intervals(
    frames: Mapping[str, Sequence[dict]],
    diameter: float,
    seed: int,
    metrics: Sequence[str] = POSITION_METRICS,
) -> dict[str, dict[str, tuple[dict, np.ndarray]]]:
    """``position_intervals`` of every method of ``frames`` (``{method: [position_frames_json
    of one run per seed]}``), ``{method: {metric: (interval, replicates)}}``."""
    return {m: position_intervals(*position_result_json(runs), diameter, seed, metrics)
            for m, runs in frames.items()}  # fmt: skip


def interval_table(got: Mapping[str, tuple[dict, np.ndarray]]) -> dict[str, dict | None]:
    """``{metric: interval}`` of ``position_intervals``' output, strict JSON (``strict``: an
    infinite bound is None)."""
    return {k: strict(v[0]) for k, v in got.items()}


def averaged(results: Sequence[tuple[dict, np.ndarray]]) -> tuple[dict, np.ndarray]:
    """The mean of ``with_interval`` results of several objects (with the same number of
    replicates): the estimates averaged, and the interval of their replicates averaged."""
    rep = np.mean([r for _, r in results], axis=0)
    return interval(rep, float(np.mean([i["mean"] for i, _ in results]))), rep


def replicate_difference(a: tuple[dict, np.ndarray], b: tuple[dict, np.ndarray]):
    """``a − b`` of two paired ``with_interval`` results as ``(interval, replicates)``, so that
    differences average over objects (``averaged``); unlike ``paired_difference`` an infinite
    bound is kept. ``ValueError`` where a replicate is undefined (two infinite medians)."""
    (ia, ra), (ib, rb) = a, b
    return interval(ra - rb, ia["mean"] - ib["mean"]), ra - rb


def summarise_objects(got: Mapping[str, Mapping], a: str, b: str) -> dict:
    """The intervals of several objects, ``got[name][method][metric]`` (``method_intervals``):
    ``{"objects": {name: {method: {metric: interval}}}, "mean": {method: {metric: …}},
    "difference": {name or "mean": {metric: …}}}``, the mean over objects ``averaged`` and the
    paired differences ``a − b`` (``replicate_difference``; their mean averaged)."""
    names = list(got)
    methods = list(got[names[0]])
    metrics = list(got[names[0]][methods[0]])
    objects = {n: {m: {k: v[0] for k, v in got[n][m].items()} for m in methods} for n in names}
    mean = {m: {k: averaged([got[n][m][k] for n in names])[0] for k in metrics} for m in methods}
    diff = {n: {k: replicate_difference(got[n][a][k], got[n][b][k]) for k in metrics}
            for n in names}  # fmt: skip
    difference = {n: {k: d[0] for k, d in diff[n].items()} for n in names}
    difference["mean"] = {k: averaged([diff[n][k] for n in names])[0] for k in metrics}
    return {"objects": objects, "mean": mean, "difference": difference}


#: The ellipsoids of the paper's study of the ellipsoid's influence (Sec. 5.2, ``deformed``).
ELLIPSOID_VARIANTS = ("reconstructed", "scaled", "scaled+rotated")


def deformed(q: Ellipsoid, variant: str, pct: float, deg: float) -> Ellipsoid:
    """The ellipsoid ``q`` (unbatched) of a variant of ``ELLIPSOID_VARIANTS``: ``q`` itself;
    its semi-axes scaled by (1 + p, 1 − p, 1), p = ``pct`` / 100; or scaled by (1 − p, 1 + p,
    1) and turned by ``deg`` degrees about the diagonal of its axes (not a symmetry axis)."""
    from jaxell.geometry import axis_angle

    p = pct / 100
    c, a, R = (np.asarray(x, np.float64) for x in (q.center, q.axes, q.rotation))
    if variant == "reconstructed":
        return Ellipsoid(c, a, R)
    if variant == "scaled":
        return Ellipsoid(c, a * np.array([1 + p, 1 - p, 1.0]), R)
    if variant == "scaled+rotated":
        turn = axis_angle(R.sum(axis=1), np.radians(deg))
        return Ellipsoid(c, a * np.array([1 - p, 1 + p, 1.0]), turn @ R)
    raise ValueError(f"variant must be one of {ELLIPSOID_VARIANTS}, got {variant!r}")


def ellipsoid_json(q: Ellipsoid) -> dict[str, list]:
    """An unbatched ellipsoid as JSON: ``{"center", "axes", "rotation"}`` lists (metres)."""
    return {k: np.asarray(getattr(q, k)).tolist() for k in ("center", "axes", "rotation")}


def ellipsoid_from_json(d: Mapping) -> Ellipsoid:
    """The inverse of ``ellipsoid_json``: an ``Ellipsoid`` of NumPy float64 fields."""
    return Ellipsoid(*(np.asarray(d[k], np.float64) for k in ("center", "axes", "rotation")))


def markdown_intervals(
    rows: Mapping[str, Mapping[str, dict]], first: str, metrics: Sequence[str] = POSITION_METRICS
) -> str:
    """A Markdown table of intervals ``{row: {metric: interval}}``, one column per metric (an
    ``jaxell.metrics.interval_text`` each), the first one headed ``first``."""
    lines = [f"| {first} | " + " | ".join(metrics) + " |", "|---" * (len(metrics) + 1) + "|"]
    for name, m in rows.items():
        lines.append(f"| {name} | " + " | ".join(interval_text(m[k]) for k in metrics) + " |")
    return "\n".join(lines)


def verdict_line(title: str, diff: Mapping, compared: Sequence[tuple], a: str, b: str) -> str:
    """``"- **<title>**: <verdict>; <verdict>."``: ``diff[metric]`` (``a − b``) in words
    (``jaxell.metrics.verdict``) for each ``(metric, label, higher is better)`` of
    ``compared``."""
    return f"- **{title}**: {verdicts(diff, compared, a, b)}."


def position_error_figure(errors: Mapping[str, np.ndarray], path, title: str) -> None:
    """Cumulative curves of position errors ``{label: (N,)}`` (m; infinite: no position), in
    centimetres up to the 95th percentile of the finite ones, written to ``path`` (PNG)."""
    from jaxell.viz import cumulative_plot

    curves = {k: 100 * np.asarray(v) for k, v in errors.items()}
    finite = np.concatenate(list(curves.values()))
    xmax = float(np.percentile(finite[np.isfinite(finite)], 95))
    cumulative_plot(curves, path, "camera position error (cm)", xmax=xmax, title=title)
