"""Bad input and faults in ``jaxell.nn``: the trainer, its checkpoints, ``load_network``.

Faults are simulated: a save is interrupted after each of its file operations in turn (the
process "dies" there: the exception stops it), and whatever is left must resume from the
newest complete checkpoint; metrics lines cut by a crash must not stop a resume; a checkpoint
of another network shape must be refused by name. No training step runs here (the resumed
runs have no epoch left), so nothing is compiled but the optimiser's initialisation.
"""
# ruff: noqa: E501  (one case per line: the tables read as tables)

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxell.nn.train as train_mod
from jaxell.nn.augment import EllipseData
from jaxell.nn.predict import load_network
from jaxell.nn.train import TrainConfig, Trainer, newest_checkpoint, recover_checkpoint, train
from tests.nn._toy import TINY, toy

CFG = TrainConfig(model=TINY, epochs=1, batch_size=8, eval_every=1)


def _bump(trainer, k: float):
    """Make the parameters recognisable: every leaf + k."""
    trainer.state = {
        **trainer.state,
        "params": jax.tree.map(lambda a: a + k, trainer.state["params"]),
    }


def _first_leaf(trainer) -> float:
    return float(np.asarray(jax.tree.leaves(trainer.state["params"])[0]).ravel()[0])


class _Crash(BaseException):
    """The process dies here (BaseException: nothing in the save may catch it)."""


def _crash_after(n: int, monkeypatch):
    """Count the save's own file operations (renames, atomic JSON writes, removals made by
    ``jaxell.nn.train``; orbax's, some on its own threads, are left alone) and crash before the
    ``n``-th one. Returns the list of operations done."""
    calls = []

    def wrap(fn):
        def inner(*a, **k):
            if sys._getframe(1).f_globals.get("__name__") != "jaxell.nn.train":
                return fn(*a, **k)
            if len(calls) == n:
                raise _Crash
            calls.append(fn.__name__)
            return fn(*a, **k)

        return inner

    monkeypatch.setattr(Path, "rename", wrap(Path.rename))
    monkeypatch.setattr(train_mod, "write_json_atomic", wrap(train_mod.write_json_atomic))
    monkeypatch.setattr(train_mod.shutil, "rmtree", wrap(shutil.rmtree))
    return calls


def test_a_save_interrupted_anywhere_resumes_from_the_newest_complete_checkpoint(
    tmp_path, monkeypatch
):
    trainer = Trainer(CFG, steps_per_epoch=1)
    base = _first_leaf(trainer)
    path = tmp_path / "run" / "last"
    outcomes = []
    for n in range(20):
        shutil.rmtree(tmp_path / "run", ignore_errors=True)
        trainer.save(path, {"epoch": 3, "best_iou": 0.5})
        _bump(trainer, 1.0)
        with monkeypatch.context() as m:
            calls = _crash_after(n, m)
            try:
                trainer.save(path, {"epoch": 4, "best_iou": 0.6})
                finished = True
            except _Crash:
                finished = False
        _bump(trainer, -1.0)
        info = recover_checkpoint(path)
        assert info is not None, f"crash after {calls}: no checkpoint left"
        leftovers = sorted(p.name for p in path.parent.iterdir())
        assert leftovers == ["last"], leftovers
        fresh = Trainer(CFG, steps_per_epoch=1)
        fresh.restore(path)
        # The restored weights are those of the epoch the checkpoint says.
        assert _first_leaf(fresh) == pytest.approx(base + (info["epoch"] == 4), abs=1e-6)
        outcomes.append((len(calls), info["epoch"]))
        if finished:
            break
    print("file operations completed before the crash -> epoch resumed:", outcomes)
    assert finished and outcomes[-1][1] == 4
    # Epoch 4 wins as soon as its train.json exists, i.e. from the second operation on.
    assert [e for _, e in outcomes] == [3] + [4] * (len(outcomes) - 1)


def test_resume_skips_a_half_written_metrics_line_and_keeps_the_others(tmp_path):
    data = toy(8, seed=1)
    out = tmp_path / "run"
    trainer = Trainer(CFG, steps_per_epoch=1)
    m0 = {"epoch": 0, "step": 1, "loss": 0.25, "elapsed_s": 1.0}
    trainer.save(out / "last", {"epoch": 0, "best_iou": -1.0, **m0})
    (out / "metrics.jsonl").write_text(json.dumps(m0) + "\n" + '{"epoch": 1, "step": 2, "lo')
    with pytest.warns(UserWarning, match=r"metrics\.jsonl: line 2 is not a metrics record"):
        res = train(data, None, CFG, out, progress=False)
    assert res.losses == [] and [m["epoch"] for m in res.metrics] == [0]
    assert (out / "metrics.jsonl").read_text() == json.dumps(m0) + "\n"
    # A metrics file lost entirely: the checkpoint's own line is put back.
    (out / "metrics.jsonl").unlink()
    res = train(data, None, CFG, out, progress=False)
    assert [json.loads(s)["loss"] for s in (out / "metrics.jsonl").read_text().splitlines()] == [
        0.25
    ]


def test_an_interrupted_save_between_the_renames_resumes_not_from_zero(tmp_path):
    """The reported fault: dead between ``last → last.old`` and ``last.tmp → last``."""
    data = toy(8, seed=1)
    out = tmp_path / "run"
    trainer = Trainer(CFG, steps_per_epoch=1)
    trainer.save(out / "last", {"epoch": 0, "best_iou": -1.0})
    (out / "last").rename(out / "last.old")
    trainer.save(out / "staged", {"epoch": 0, "best_iou": -1.0})
    (out / "staged").rename(out / "last.tmp")
    (out / "metrics.jsonl").write_text(json.dumps({"epoch": 0, "loss": 1.0}) + "\n")
    res = train(data, None, CFG, out, progress=False)
    assert res.losses == []  # epoch 0 was done: nothing to run, nothing started over
    assert sorted(p.name for p in out.iterdir()) == ["last", "metrics.jsonl"]


@pytest.mark.parametrize(
    "change, field",
    [({"input_size": 48}, r"model\.input_size: 32 in the checkpoint, 48 now"),
     ({"width": 0.25}, r"model\.width: 0\.125 in the checkpoint, 0\.25 now")],
)  # fmt: skip
def test_resume_with_another_network_shape_is_refused(tmp_path, change, field):
    out = tmp_path / "run"
    Trainer(CFG, steps_per_epoch=1).save(out / "last", {"epoch": 0, "best_iou": -1.0})
    other = dataclasses.replace(CFG, model=dataclasses.replace(TINY, **change))
    with pytest.raises(
        ValueError, match=r"last: the checkpoint was trained with another configuration \(" + field
    ):
        train(toy(8, seed=1), None, other, out, progress=False)
    # More epochs is a legitimate resume.
    longer = dataclasses.replace(CFG, epochs=1, checkpoint_every=5)
    Trainer(longer, steps_per_epoch=1).restore(out / "last")


def test_load_network_faults(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothere: checkpoint folder not found"):
        load_network(tmp_path / "nothere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no jaxell checkpoint at .*empty"):
        load_network(tmp_path / "empty")
    trainer = Trainer(CFG, steps_per_epoch=1)
    trainer.save(tmp_path / "best", {"epoch": 0, "best_iou": 0.9})
    (tmp_path / "best").rename(tmp_path / "best.tmp")  # a save interrupted before its swap
    net = load_network(tmp_path / "best")
    assert net.config == TINY
    assert not (tmp_path / "best").exists()  # reading moved nothing
    info = json.loads((tmp_path / "best.tmp" / "train.json").read_text())
    info["config"]["model"]["depth"] = 12
    (tmp_path / "best.tmp" / "train.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"train\.json: not a jaxell training configuration"):
        load_network(tmp_path / "best")
    assert newest_checkpoint(tmp_path / "nothere") is None


def _data_with(**fields):
    d = toy(8, seed=2)
    return dataclasses.replace(d, **fields) if fields else d


TRAIN_CASES = [
    (lambda d: train(d, None, {"epochs": 1}), r"config must be a TrainConfig, got dict"),
    (lambda d: train([d], None, CFG), r"train_data must be an EllipseData, got list"),
    (lambda d: train(d, "val.npz", CFG), r"val_data must be an EllipseData, got str"),
    (lambda d: train(EllipseData(d.images, d.boxes, type(d.ellipses)(d.ellipses.center * np.nan, d.ellipses.axes, d.ellipses.angle)), None, CFG),
     r"train_data\.ellipses\.center has non-finite values"),
    (lambda d: train(d.subset(np.arange(4)), None, CFG), r"batch_size 8 exceeds the 4 training samples"),
    (lambda d: TrainConfig(seed=-1), r"seed must be an integer >= 0, got -1"),
    (lambda d: TrainConfig(lr=0.0), r"lr must be a positive number, got 0\.0"),
    (lambda d: TrainConfig(epochs=0), r"epochs must be an integer >= 1, got 0"),
]  # fmt: skip


@pytest.mark.parametrize("call, message", TRAIN_CASES)
def test_trainer_arguments(call, message):
    with pytest.raises(ValueError, match=message):
        call(_data_with())
