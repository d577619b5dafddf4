import dataclasses
import json
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxell.geometry import Ellipse, ellipse_iou
from jaxell.nn.augment import AugmentConfig
from jaxell.nn.predict import Network, load_network, predict_ellipses
from jaxell.nn.train import Interrupted, train
from jaxell.testing import run_on_cpu_devices
from tests.nn._toy import OVERFIT, toy

REPO = Path(__file__).resolve().parents[2]


def test_tiny_network_overfits_a_small_synthetic_set_then_predicts(tmp_path):
    # One test, not a shared fixture: pytest-xdist would run the fixture once per worker.
    data = toy()
    out = tmp_path / "overfit"
    t0 = time.perf_counter()
    res = train(data, data, OVERFIT, out, progress=False)
    seconds = time.perf_counter() - t0
    print(f"overfit: mean IoU {res.best_iou:.4f} in {seconds:.1f} s (compile included)")
    assert res.best_iou >= 0.95
    assert seconds < 60
    assert res.losses[-1] < 1e-2 * res.losses[0]
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == list(range(OVERFIT.epochs))
    assert lines[-1]["val_mean_iou"] == pytest.approx(res.best_iou)
    assert {"loss", "images_per_s", "val_frac_iou_gt_0.8", "elapsed_s"} <= set(lines[-1])
    # Per-step diagnostics, aligned with the losses; each epoch's line holds their mean and max.
    steps = len(res.losses) // OVERFIT.epochs
    for k in ("grad_norm", "out_grad_norm"):
        v = np.asarray(res.diagnostics[k])
        assert v.shape == (len(res.losses),) and np.all(np.isfinite(v)) and np.all(v > 0)
        assert lines[-1][k] == pytest.approx(v[-steps:].mean())
        assert lines[-1][f"{k}_max"] == pytest.approx(v[-steps:].max())
    assert (out / "best" / "train.json").is_file() and (out / "last" / "train.json").is_file()

    # Prediction in image pixels, from the checkpoint and from the trainer's own state.
    net = load_network(out / "best")
    twin = Network.from_trainer(res.trainer)
    ious = []
    for i in range(4):
        # Two boxes on the frame (its own and a shifted copy), two candidate networks.
        boxes = np.stack([data.boxes[i], data.boxes[i] + [3, -2, 3, -2]])
        pred = predict_ellipses(data.images[i], boxes, [net, twin])
        assert pred.shape == (2, 2)
        np.testing.assert_allclose(pred.center[:, 0], pred.center[:, 1], atol=1e-4)
        np.testing.assert_allclose(pred.axes[:, 0], pred.axes[:, 1], atol=1e-4)
        lab = data.ellipses[i]
        e = Ellipse.create(pred.center[0, 0], pred.axes[0, 0], pred.angle[0, 0])
        ious.append(float(ellipse_iou(e, Ellipse.create(lab.center, lab.axes, lab.angle))))
    assert np.mean(ious) >= 0.9, ious
    with pytest.raises(ValueError, match="no jaxell checkpoint"):
        load_network(out)


def _params(res):
    return jax.tree.leaves(res.trainer.params_numpy())


def test_resume_after_an_interruption_gives_the_same_weights(tmp_path):
    data = toy(16, seed=3)
    cfg = dataclasses.replace(
        OVERFIT,
        epochs=3,
        batch_size=8,
        eval_every=3,
        augment=AugmentConfig(p=0.5),
        seed=7,
        checkpoint_every=1,
    )
    full = train(data, data, cfg, tmp_path / "a", progress=False)

    def stop_after_1(epoch, metrics):
        if epoch == 1:
            raise Interrupted

    with pytest.raises(Interrupted):
        train(data, data, cfg, tmp_path / "b", progress=False, on_epoch_end=stop_after_1)
    done = [json.loads(s)["epoch"] for s in (tmp_path / "b/metrics.jsonl").read_text().splitlines()]
    assert done == [0, 1]
    resumed = train(data, data, cfg, tmp_path / "b", progress=False)
    assert len(resumed.losses) == 2  # only epoch 2 ran
    for a, b in zip(_params(full), _params(resumed), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    la = [json.loads(s) for s in (tmp_path / "a/metrics.jsonl").read_text().split("\n") if s]
    lb = [json.loads(s) for s in (tmp_path / "b/metrics.jsonl").read_text().split("\n") if s]
    assert [m["epoch"] for m in lb] == [0, 1, 2]
    np.testing.assert_allclose([m["loss"] for m in la], [m["loss"] for m in lb], rtol=1e-6)
    assert la[-1]["val_mean_iou"] == pytest.approx(lb[-1]["val_mean_iou"], abs=1e-6)


def test_select_last_makes_the_last_epoch_the_network(tmp_path):
    # The resume test's run (one compilation for both): with select="last" the "best"
    # checkpoint holds the last epoch's weights, with or without a validation set.
    data = toy(16, seed=3)
    cfg = dataclasses.replace(OVERFIT, epochs=3, batch_size=8, eval_every=3, seed=7,
                              augment=AugmentConfig(p=0.5), checkpoint_every=1,
                              select="last")  # fmt: skip
    res = train(data, None, cfg, tmp_path / "a", progress=False)
    assert res.best_iou is None
    lines = [json.loads(s) for s in (tmp_path / "a/metrics.jsonl").read_text().splitlines()]
    assert [m.get("best") for m in lines] == [False, False, True]
    best, last = (load_network(tmp_path / "a" / k) for k in ("best", "last"))
    for a, b in zip(jax_leaves(best), jax_leaves(last), strict=True):
        np.testing.assert_array_equal(a, b)
    assert json.loads((tmp_path / "a/best/train.json").read_text())["epoch"] == 2
    # Validated: scored, but the network is still the last epoch's (its IoU is best_iou).
    scored = train(data, data, dataclasses.replace(cfg, eval_every=1), None, progress=False)
    assert scored.best_iou == scored.metrics[-1]["val_mean_iou"]
    assert scored.best_info["epoch"] == 2
    for a, b in zip(jax.tree.leaves(scored.best_state["params"]), _params(scored), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    with pytest.raises(ValueError, match="select must be one of"):
        dataclasses.replace(cfg, select="best")


def test_weight_decay_is_adamw_decoupled_from_the_gradient():
    # One step from the same weights on the same batch: Adam's update is the same, so AdamW's
    # weights differ by exactly −lr · weight_decay · w (optax.adamw, decoupled).
    from jaxell.nn.augment import make_batch
    from jaxell.nn.train import Trainer

    data = toy(16, seed=3)
    base = dataclasses.replace(OVERFIT, epochs=3, batch_size=8, eval_every=3, seed=7,
                               augment=AugmentConfig(p=0.5), checkpoint_every=1)  # fmt: skip
    crops, labels, _, valid = make_batch(data, np.arange(8), 32, np.random.default_rng(0))
    after = []
    for wd in (0.0, 0.1):
        t = Trainer(dataclasses.replace(base, weight_decay=wd), steps_per_epoch=2)
        w0 = jax.tree.leaves(t.params_numpy())
        t.step(crops, labels, valid)
        after.append(jax.tree.leaves(t.params_numpy()))
    for w, a, b in zip(w0, *after, strict=True):
        # float32 weights: their difference is exact to ~1e-8 (the rounding of w itself)
        np.testing.assert_allclose(b - a, -base.lr * 0.1 * w, rtol=1e-3, atol=2e-8)
    with pytest.raises(ValueError, match="weight_decay"):
        dataclasses.replace(base, weight_decay=-1e-4)


def test_area_weight_adds_a_positive_term_linear_in_its_weight():
    # The first step's loss from the same weights on the same batch is affine in
    # area_weight: loss(3) − loss(1.5) = loss(1.5) − loss(0) > 0 (log_area_loss ≥ 0, and
    # the initial network's areas are wrong).
    from jaxell.nn.augment import make_batch
    from jaxell.nn.train import Trainer

    data = toy(16, seed=3)
    base = dataclasses.replace(OVERFIT, epochs=3, batch_size=8, eval_every=3, seed=7,
                               augment=AugmentConfig(p=0.5), checkpoint_every=1)  # fmt: skip
    crops, labels, _, valid = make_batch(data, np.arange(8), 32, np.random.default_rng(0))
    loss = {
        w: float(Trainer(dataclasses.replace(base, area_weight=w), 2).step(crops, labels, valid))
        for w in (0.0, 1.5, 3.0)
    }
    assert loss[1.5] - loss[0.0] > 1e-4
    np.testing.assert_allclose(loss[3.0] - loss[1.5], loss[1.5] - loss[0.0], rtol=1e-4)
    with pytest.raises(ValueError, match="area_weight"):
        dataclasses.replace(base, area_weight=-1.0)


def test_clean_epochs_train_the_last_epochs_without_augmentation():
    # The resume test's run (one compilation): clean_epochs=3 of 3 is the run without
    # augmentation, step for step; clean_epochs=1 is the augmented run until its last epoch.
    from jaxell.nn.augment import NO_AUGMENT

    data = toy(16, seed=3)
    cfg = dataclasses.replace(OVERFIT, epochs=3, batch_size=8, eval_every=3, seed=7,
                              augment=AugmentConfig(p=0.5), checkpoint_every=1)  # fmt: skip
    run = lambda c: train(data, None, c, None, progress=False).losses
    augmented, plain = run(cfg), run(dataclasses.replace(cfg, augment=NO_AUGMENT))
    assert run(dataclasses.replace(cfg, clean_epochs=3)) == plain
    last_clean = run(dataclasses.replace(cfg, clean_epochs=1))
    assert last_clean[:4] == augmented[:4] and last_clean[4:] != augmented[4:]
    with pytest.raises(ValueError, match="clean_epochs"):
        dataclasses.replace(cfg, clean_epochs=4)


def jax_leaves(net):
    return [np.asarray(x) for x in jax.tree.leaves((net.params, net.stats))]


_SHARDED = textwrap.dedent(
    """
    import dataclasses, json
    import jax
    from jaxell.nn.augment import AugmentConfig
    from jaxell.nn.train import train
    from tests.nn._toy import OVERFIT, toy

    assert len(jax.devices()) == 2, jax.devices()
    data = toy(16, seed=5)
    # The paper's learning rate: Adam's first steps are ~lr·sign(g), so the summation-order
    # rounding of two devices moves near-zero gradients by up to lr; a large rate amplifies it.
    cfg = dataclasses.replace(OVERFIT, epochs=3, batch_size=8, lr=5e-5,
                              augment=AugmentConfig(p=0.5))
    one = train(data, None, cfg, None, devices=jax.devices()[:1], progress=False)
    two = train(data, None, cfg, None, progress=False)
    leaf = jax.tree.leaves(two.trainer.state["params"])[0]
    print(json.dumps({
        "one": one.losses, "two": two.losses,
        "param_devices": len(leaf.sharding.device_set),
        "replicated": leaf.sharding.is_fully_replicated,
        "batch_sharded": two.trainer.sharded.spec == jax.sharding.PartitionSpec("data"),
    }))
    """
)


def test_data_parallel_over_two_devices_follows_the_same_trajectory():
    out = run_on_cpu_devices(_SHARDED, devices=2)
    assert out["param_devices"] == 2 and out["replicated"]
    assert out["batch_sharded"]
    assert len(out["one"]) == len(out["two"]) == 6
    np.testing.assert_allclose(out["two"][0], out["one"][0], rtol=1e-5)
    np.testing.assert_allclose(out["two"], out["one"], rtol=1e-3)
    assert out["one"][-1] < out["one"][0]  # it is training


def test_prefetch_keeps_order_and_hands_over_errors():
    from jaxell.nn.train import _Prefetch

    pre = _Prefetch(lambda b: b * b, 5)
    assert [pre.get() for _ in range(5)] == [0, 1, 4, 9, 16]
    pre.close()

    def boom(b):
        if b == 2:
            raise RuntimeError("bad frame")
        return b

    pre = _Prefetch(boom, 5)
    assert pre.get() == 0 and pre.get() == 1
    with pytest.raises(RuntimeError, match="bad frame"):
        pre.get()
    pre.close()
    # Closing early, with the producer blocked on a full queue, does not hang.
    pre = _Prefetch(lambda b: b, 100, depth=1)
    pre.close()
    assert not pre.thread.is_alive()


def test_shared_backbone_learns_each_objects_labels(tmp_path):
    """One network, two object heads, the same 8 frames: object 1's label is object 0's with
    its semi-axes × 0.6 (same centre and angle). Each head must learn its own object's label
    (one full batch of both objects per step, as the overfitting test)."""
    from jaxell.nn.augment import EllipseData

    data = toy(8)
    small = Ellipse(data.ellipses.center, data.ellipses.axes * 0.6, data.ellipses.angle)
    both = EllipseData.concatenate([data, EllipseData(data.images, data.boxes, small)])
    np.testing.assert_array_equal(both.object_ids(), [0] * 8 + [1] * 8)
    assert both.subset([3, 12]).object_ids().tolist() == [0, 1]
    cfg = dataclasses.replace(OVERFIT, model=dataclasses.replace(OVERFIT.model, objects=2))
    train(both, None, cfg, tmp_path / "shared", progress=False)
    net = load_network(tmp_path / "shared" / "last")
    assert net.config.objects == 2
    heads = [net.for_object(0), net.for_object(1)]
    for i in range(8):
        pred = predict_ellipses(data.images[i], data.boxes[i : i + 1], heads)
        for k, lab in enumerate((data.ellipses[i], small[i])):
            e = Ellipse.create(pred.center[0, k], pred.axes[0, k], pred.angle[0, k])
            assert float(ellipse_iou(e, Ellipse.create(lab.center, lab.axes, lab.angle))) > 0.9
    with pytest.raises(ValueError, match="head"):
        net.for_object(2)
