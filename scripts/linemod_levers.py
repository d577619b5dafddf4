"""Issue 12's lever measurements on the main job's objects (docs/results/linemod_position.md).

    python scripts/linemod_levers.py errors                     # the main job's networks
    python scripts/linemod_levers.py errors --checkpoint last --tta 1 --views train
    python scripts/linemod_levers.py train rot180 ape --rotation-deg 180

Both run on the main job's synthetic data (``--data``, default ``data/synth_linemod``: what
``python -m experiments.linemod_position`` rendered) and its split (``--seed``).

``errors``: every object's network of a finished main job (``--runs``) predicts the test
ellipses again (``--tta`` views) and their errors are split: median centre error (image
pixels), median and mean of the relative scale error ``√(ab / a*b*) − 1`` (a, b the axes; *
the projected ellipsoid), and ADD-10 % / proj-5 px as predicted, with the predicted ellipse
rescaled to the true area, and with it moved to the true centre: what is left when one part
is exact. ``--views train`` scores the training views instead (the fit, not the test).

``train``: one object's network with a variant of the ``cpu`` recipe (``--epochs``,
``--select``, ``--rotation-deg``, ``--zoom``, ``--weight-decay``, ``--clean-epochs``,
``--area-weight``, ``--train-seed``) on the main job's split, into ``--out/NAME/OBJECT``,
then the same scores at 1 and 9 test-time views: one JSON line, printed and appended to
``--out/levers.jsonl``.

``paired NEW OLD``: two finished runs (``results/…`` folders) of the same data and split,
compared on the same test frames — the main job's (``objects/*.json``: ADD-10 % and proj-5 px
per seed, frames pooled over the objects) or ``full_pose``'s (``localization_predicted.json``:
valid fraction and median position error per test group) — NEW − OLD with a 95 % paired
bootstrap interval (``jaxell.metrics.paired_difference``).

``ensemble``: the networks of two training seeds of a finished main job (``--runs``: ``OBJ`` and
``OBJ-seed1``) averaged: each predicts the same 9 test-time views of each box and the 18 are
averaged as the test-time views are; ADD-10 % / proj-5 px / IoU per object for seed 0, seed 1
and both, then the paired difference both − seed 0.

``snapshots``: snapshot ensembles (Garipov et al.'s fast geometric ensembles) after the main
job's training: from each object's finished network, ``--cycles`` cycles of ``--cycle`` epochs
of the cpu recipe's training, the learning rate on a cosine from ``--lr`` to 0 (Adam restarted),
a snapshot after each; the network, each snapshot, the snapshots averaged and all averaged
(as ``ensemble`` averages), then the paired difference all − the network.

    python scripts/linemod_levers.py paired NEW/results/full_pose OLD/results/full_pose
    python scripts/linemod_levers.py ensemble --runs results/linemod_position/runs
    python scripts/linemod_levers.py snapshots --lr 1e-4 --cycle 20 --cycles 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _objects(args):
    from jaxell.pipeline import linemod_dataset

    _, objects, _ = linemod_dataset(None, args.objects, synthetic_root=args.data,
                                    default=("ape", "cat", "driller", "duck", "iron"),
                                    images=args.images, progress=False)  # fmt: skip
    return objects


def _scores(o, views, labels, net, tta: int, images=None) -> dict:
    """The split of one network's errors on ``views`` (see the module docstring)."""
    from jaxell.geometry import Ellipse
    from jaxell.metrics import summarise_positions
    from jaxell.pipeline import evaluate_positions, noisy_orientations
    from jaxell.pipeline.training import predict_views

    p = predict_views(views, net, images, tta=tta)
    R = o.R_noisy if views is o.test else noisy_orientations(views, [o.seed, o.obj_id], 2.0)
    score = lambda e: summarise_positions(
        evaluate_positions(e, o.ellipsoid, views, R, o.points, labels), o.diameter)  # fmt: skip
    axes, true_axes = np.asarray(p.axes), np.asarray(labels.axes)
    scale = np.sqrt(np.prod(axes, 1) / np.prod(true_axes, 1)) - 1
    s = score(p)
    exact_scale = score(Ellipse(p.center, axes / (1 + scale)[:, None], p.angle))
    exact_centre = score(Ellipse(labels.center, p.axes, p.angle))
    centre = np.linalg.norm(np.asarray(p.center) - np.asarray(labels.center), axis=1)
    return {
        "add_10": s["add_10"], "proj_5": s["proj_5"], "mean_iou": s["mean_iou"],
        "centre_px": float(np.median(centre)),
        "scale_pct": float(np.median(np.abs(scale)) * 100),
        "scale_bias_pct": float(np.mean(scale) * 100),
        "add_10_exact_scale": exact_scale["add_10"],
        "proj_5_exact_centre": exact_centre["proj_5"],
    }  # fmt: skip


def errors(args) -> None:
    from jaxell.nn.predict import load_network
    from jaxell.pipeline import position_object

    rows = {}
    for obj_id, name in _objects(args):
        o = position_object(args.data, "test", obj_id, args.seed, 2.0)
        net = load_network(args.runs / name / args.checkpoint)
        test = args.views == "test"
        views, labels = (o.test, o.test_labels) if test else (o.train, o.train_labels)
        rows[name] = _scores(o, views, labels, net, args.tta)
        print(json.dumps({"object": name, **{k: round(v, 4) for k, v in rows[name].items()}}),
              flush=True)  # fmt: skip
    mean = {k: float(np.mean([r[k] for r in rows.values()])) for k in next(iter(rows.values()))}
    print(json.dumps({"object": "mean", **{k: round(v, 4) for k, v in mean.items()}}))


def _difference(new, old, stat: str = "mean") -> dict:
    """NEW's and OLD's ``stat`` of per-frame values on the same frames, and NEW − OLD with its
    paired interval."""
    from jaxell.metrics import paired_difference, with_interval

    d = paired_difference(with_interval(new, stat), with_interval(old, stat))
    return {"new": float(getattr(np, stat)(new)), "old": float(getattr(np, stat)(old)),
            **{k: round(v, 4) for k, v in d.items()}}  # fmt: skip


def paired(args) -> None:
    new, old = args.new, args.old
    if (new / "localization_predicted.json").is_file():
        frames = [json.loads((r / "localization_predicted.json").read_text())["frames"]
                  for r in (new, old)]  # fmt: skip
        if [f["name"] for f in frames[0]] != [f["name"] for f in frames[1]]:
            raise SystemExit("the two runs localised different frames")
        # A frame without a pose is not valid and its error is infinite.
        pick = lambda fs, k, g, fail: np.array([f[k] if f["ok"] else fail for f in fs
                                                if f["group"] == g], np.float64)  # fmt: skip
        for g in sorted({f["group"] for f in frames[0]}):
            valid = [pick(fs, "valid", g, 0.0) for fs in frames]
            err = [pick(fs, "position_error_m", g, np.inf) for fs in frames]
            print(json.dumps({"group": g, "valid": _difference(*valid),
                              "median_position_error_m": _difference(*err, "median")}))  # fmt: skip
        return
    add, proj = {}, {}
    for path in sorted((new / "objects").glob("*.json")):
        a, b = (json.loads((r / "objects" / path.name).read_text()) for r in (new, old))
        d = a["diameter_m"]
        for s, (fa, fb) in enumerate(zip(a["frames"]["predicted"], b["frames"]["predicted"],
                                            strict=True)):  # fmt: skip
            add.setdefault(s, []).append([np.asarray(f["add_m"]) < 0.1 * d for f in (fa, fb)])
            proj.setdefault(s, []).append([np.asarray(f["proj_2d_px"]) < 5 for f in (fa, fb)])
    pool = lambda m, k, seeds: np.concatenate([x[k] for s in seeds for x in m[s]]).astype(float)
    for s in [*add, "all"]:
        seeds = list(add) if s == "all" else [s]
        d = {k: _difference(pool(m, 0, seeds), pool(m, 1, seeds))
             for k, m in (("add_10", add), ("proj_5", proj))}  # fmt: skip
        print(json.dumps({"seed": s, **d}))


class _Views:
    """One object's test boxes, 9 test-time views each, through several networks: ``score(ids)``
    averages the views of networks ``ids`` as the test-time views are averaged (the
    area-keeping mean) and returns per-frame ADD-10 / proj-5 hits and the scores."""

    def __init__(self, o, nets):
        from jaxell.data import read_rgb
        from jaxell.nn.predict import _tta_views

        s = nets[0].config.input_size
        views = [_tta_views(read_rgb(v.image_path), v.box.reshape(1, 4), s, 9) for v in o.test]
        crops = np.concatenate([v[0] for v in views])
        self.back = np.concatenate([v[1] for v in views])  # (B, 9, 3, 3)
        self.outs = [net(crops) for net in nets]  # (B·9,) each
        self.o = o

    def score(self, ids) -> tuple:
        from jaxell.geometry import Ellipse
        from jaxell.metrics import summarise_positions
        from jaxell.nn.predict import _tta_mean

        B, o = len(self.o.test), self.o
        field = lambda f: np.concatenate(
            [np.reshape(getattr(self.outs[i], f), (B, 9, -1)) for i in ids], 1
        ).reshape((B * 9 * len(ids),) + np.shape(getattr(self.outs[0], f))[1:])
        e = Ellipse(*(field(f) for f in ("center", "axes", "angle")))
        r = o.positions(_tta_mean(e, np.concatenate([self.back] * len(ids), 1)))
        sm = summarise_positions(r, o.diameter)
        hits = (np.asarray(r.add) < 0.1 * o.diameter, np.asarray(r.proj_2d) < 5)
        return hits, [round(sm[k], 4) for k in ("add_10", "proj_5", "mean_iou")]


def _compare(hits: dict, new: str, old: str) -> dict:
    """``new`` − ``old`` of pooled per-frame hits (``{label: [(add, proj) per object]}``), and
    ``new``'s values, with intervals."""
    from jaxell.metrics import with_interval

    pool = lambda label, k: np.concatenate([h[k] for h in hits[label]]).astype(np.float64)
    diff = {k: _difference(pool(new, i), pool(old, i)) for i, k in enumerate(("add_10", "proj_5"))}
    got = {k: with_interval(pool(new, i))[0] for i, k in enumerate(("add_10", "proj_5"))}
    return {new: got, f"{new} - {old}": diff}


def ensemble(args) -> None:
    from jaxell.nn.predict import load_network
    from jaxell.pipeline import position_object

    hits = {k: [] for k in ("seed 0", "seed 1", "both")}
    for obj_id, name in _objects(args):
        o = position_object(args.data, "test", obj_id, args.seed, 2.0)
        nets = [load_network(args.runs / run / "best") for run in (name, f"{name}-seed1")]
        views, row = _Views(o, nets), {}
        for label, ids in (("seed 0", [0]), ("seed 1", [1]), ("both", [0, 1])):
            h, row[label] = views.score(ids)
            hits[label].append(h)
        print(json.dumps({"object": name, **row}), flush=True)
    print(json.dumps(_compare(hits, "both", "seed 0")))


def snapshots(args) -> None:
    """From each object's finished network, ``--cycles`` cycles of ``--cycle`` epochs of the
    cpu recipe's training with a cosine from ``--lr`` to 0 (Adam restarted, other batch
    draws), a snapshot after each; every snapshot and their average with the network."""
    import dataclasses

    import jax

    from jaxell.nn.augment import make_batch
    from jaxell.nn.predict import Network, load_network
    from jaxell.nn.train import Trainer, _batch_rng, _compiled, _epoch_order, training_config
    from jaxell.pipeline import position_object
    from jaxell.pipeline.training import ellipse_data

    cfg = dataclasses.replace(training_config("cpu"), epochs=args.cycle, lr=args.lr)
    hits = {k: [] for k in ("network", "snapshots", "all")}
    for obj_id, name in _objects(args):
        o = position_object(args.data, "test", obj_id, args.seed, 2.0)
        data = ellipse_data(o.train, o.train_labels, masks=False)
        n, bs, size = len(data), cfg.batch_size, cfg.model.input_size
        steps = n // bs
        nets = [load_network(args.runs / name / "best")]
        trainer = Trainer(cfg, steps)
        init_opt = _compiled(cfg, steps, trainer.devices)["init_opt"]
        t0 = time.perf_counter()
        for k in range(args.cycles):
            # Host copies: the step donates its state's buffers.
            host = jax.tree.map(np.array, (nets[-1].params, nets[-1].stats))
            params, stats = jax.device_put(host, trainer.replicated)
            trainer.state = {"params": params, "stats": stats, "opt": init_opt(params)}
            seed = 1000 + k
            for epoch in range(args.cycle):
                order = _epoch_order(seed, epoch, n)
                for b in range(steps):
                    idx, rng = order[b * bs : (b + 1) * bs], _batch_rng(seed, epoch, b)
                    crops, lab, _, valid = make_batch(data, idx, size, rng, cfg.augment)
                    trainer.step(crops, lab, valid)
            state = jax.device_get((trainer.state["params"], trainer.state["stats"]))
            nets.append(Network(cfg.model, *state))
        views, row = _Views(o, nets), {"train_s": round(time.perf_counter() - t0)}
        K = len(nets)
        for i in range(K):
            h, row[f"net {i}"] = views.score([i])
            if i == 0:
                hits["network"].append(h)
        for label, ids in (("snapshots", list(range(1, K))), ("all", list(range(K)))):
            h, row[label] = views.score(ids)
            hits[label].append(h)
        print(json.dumps({"object": name, **row}), flush=True)
    print(json.dumps({"lr": args.lr, "cycle": args.cycle, "cycles": args.cycles,
                      **_compare(hits, "all", "network")}))  # fmt: skip


def train_variant(args) -> None:
    from jaxell.data import read_rgb
    from jaxell.nn.predict import load_network
    from jaxell.nn.train import training_config
    from jaxell.pipeline import position_object, train_object

    ((obj_id, name),) = [o for o in _objects(args) if o[1] == args.object]
    pairs = (("select", args.select), ("weight_decay", args.weight_decay),
             ("clean_epochs", args.clean_epochs), ("area_weight", args.area_weight))  # fmt: skip
    fields = {k: v for k, v in pairs if v is not None}
    cfg = training_config("cpu", epochs=args.epochs, seed=args.train_seed, **fields)
    aug = {k: v for k, v in (("rotation_deg", args.rotation_deg), ("zoom", args.zoom))
           if v is not None}  # fmt: skip
    if aug:
        cfg = dataclasses.replace(cfg, augment=dataclasses.replace(cfg.augment, **aug))
    o = position_object(args.data, "test", obj_id, args.seed, 2.0)
    run = args.out / args.name / name
    t0 = time.perf_counter()
    t = train_object(o.train, o.train_labels, cfg, run, seed=o.seed)
    seconds = time.perf_counter() - t0
    net = load_network(run / "best")
    images = [read_rgb(v.image_path) for v in o.test]
    line = {"name": args.name, "object": name, "train_s": round(seconds),
            "fit_views": len(t.split[0]), "config": cfg.to_json()}  # fmt: skip
    for tta in (1, 9):
        got = _scores(o, o.test, o.test_labels, net, tta, images)
        line.update({f"{k}@{tta}": round(v, 4) for k, v in got.items()})
    print(json.dumps({k: v for k, v in line.items() if k != "config"}), flush=True)
    with open(args.out / "levers.jsonl", "a") as f:
        f.write(json.dumps(line) + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python scripts/linemod_levers.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--data", type=Path, default=Path("data/synth_linemod"))
    p.add_argument("--images", type=int, default=400, help="the main job's images per object")
    p.add_argument("--seed", type=int, default=0, help="the main job's split seed")
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("errors", help="split the errors of a finished main job's networks")
    e.add_argument("--runs", type=Path, default=Path("results/linemod_position/runs"))
    e.add_argument("--checkpoint", choices=["best", "last"], default="best")
    e.add_argument("--tta", type=int, default=9)
    e.add_argument("--views", choices=["test", "train"], default="test")
    e.add_argument("--objects", nargs="+")
    t = sub.add_parser("train", help="one object's network with a variant of the cpu recipe")
    t.add_argument("name", help="the variant's name (its folder under --out)")
    t.add_argument("object", help="a synthetic LINEMOD name (ape, cat, driller, duck, iron …)")
    t.add_argument("--out", type=Path, default=Path("results/levers"))
    t.add_argument("--epochs", type=int)
    t.add_argument("--select", choices=["val", "last"])
    t.add_argument("--rotation-deg", type=float)
    t.add_argument("--area-weight", type=float, help="TrainConfig.area_weight")
    t.add_argument("--zoom", type=float, help="scale augmentation: factors in [1/(1+z), 1+z]")
    t.add_argument("--weight-decay", type=float)
    t.add_argument("--clean-epochs", type=int, help="last epochs without augmentation")
    t.add_argument("--train-seed", type=int, default=0)
    c = sub.add_parser("paired", help="two finished runs on the same test frames, NEW − OLD")
    c.add_argument("new", type=Path)
    c.add_argument("old", type=Path)
    m = sub.add_parser("ensemble", help="two training seeds' networks averaged")
    m.add_argument("--runs", type=Path, default=Path("results/linemod_position/runs"))
    m.add_argument("--objects", nargs="+")
    n = sub.add_parser("snapshots", help="snapshot ensembles: restarts after the training")
    n.add_argument("--runs", type=Path, default=Path("results/linemod_position/runs"))
    n.add_argument("--objects", nargs="+")
    n.add_argument("--lr", type=float, default=3e-4, help="each cycle's first learning rate")
    n.add_argument("--cycle", type=int, default=15, help="epochs per cycle")
    n.add_argument("--cycles", type=int, default=2)
    args = p.parse_args(argv)
    if args.command == "paired":
        return paired(args)
    from jaxell.runtime import configure_cli

    configure_cli()
    if args.command == "errors":
        errors(args)
    elif args.command == "ensemble":
        ensemble(args)
    elif args.command == "snapshots":
        snapshots(args)
    else:
        args.objects = [args.object]
        args.out.mkdir(parents=True, exist_ok=True)
        train_variant(args)


if __name__ == "__main__":
    main()
