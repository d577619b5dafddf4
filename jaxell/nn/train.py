"""Training of one object's ellipse regressor: optax Adam, orbax checkpoints, resume, sharding.

    python -m jaxell.nn.train --preset cpu --out runs/obj1 --toy 240   # a synthetic object
    python -m jaxell.nn.train --preset cpu --data train.npz --val val.npz --out runs/obj1

``train(train_data, val_data, config, out_dir)`` is the library entry point the experiments
call (one call per object: networks are per object instance, as in the paper). It

- draws each epoch's order and each batch's augmentation from ``(seed, epoch, batch)`` alone,
  so a run is deterministic for its seed and a resumed run sees the same batches;
- prepares batches on a background thread (``cv2`` releases the GIL) while the device computes,
  through all the run's batches (their labels transformed beforehand, an epoch per XLA call);
- runs one jitted step (forward, loss, backward, Adam) with the batch sharded over the given
  devices and the parameters replicated (``jaxell.nn.parallel.data_parallel``; with
  batch-norm, the statistics are those of the whole global batch, so the trajectory does not
  depend on the device count);
- evaluates the validation mean IoU and the fraction of IoU > 0.8 every ``eval_every`` epochs
  (exact ``ellipse_iou``), keeps the best and the last checkpoint (orbax), and appends one JSON
  line of metrics per epoch to ``metrics.jsonl``;
- resumes from the newest complete checkpoint (``last`` or ``best``; a save interrupted at
  any point is finished or undone first, `recover_checkpoint`), keeping the metrics lines up to
  that epoch (a line cut by a crash is skipped); a checkpoint of another configuration (model
  shape, input size, schedule) is refused, not resumed.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import queue
import shutil
import threading
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxell.geometry import Ellipse, ellipse_iou
from jaxell.io import write_json_atomic, write_text_atomic
from jaxell.nn.augment import (
    MASKINGS,
    NO_AUGMENT,
    AugmentConfig,
    Backgrounds,
    EllipseData,
    batch_crops,
    batch_homographies,
    batch_labels,
    make_batch,
)
from jaxell.nn.losses import LOSS_FORMS, ellipse_loss, log_area_loss, multibin_loss
from jaxell.nn.model import PRESETS, EllipseRegressor, ModelConfig, decode, load_torchvision_vgg
from jaxell.nn.parallel import data_parallel, sum_across_devices

__all__ = [
    "TrainConfig",
    "TRAIN_PRESETS",
    "TrainResult",
    "Trainer",
    "train",
    "evaluate",
    "Interrupted",
    "recover_checkpoint",
    "newest_checkpoint",
    "check_compatible",
]


#: ``TrainConfig.select``: the best validation epoch's weights, or the last epoch's.
SELECTIONS = ("val", "last")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One object's training run.

    **Fields:**
    - `model`: the network (``jaxell.nn.model.ModelConfig``).
    - `epochs`, `batch_size` (the last incomplete batch of an epoch is dropped, as the
      reference's ``drop_last``), `lr` (Adam), `lr_halve_at` (epoch, or epochs, after which
      the rate is halved; None for a constant rate), `lr_decay`: ``"halve"`` (at
      `lr_halve_at`) or ``"cosine"`` (from `lr` to 0 over the run; `lr_halve_at` unused).
    - `eval_every`: validation period in epochs (the last epoch is always evaluated).
    - `form`: the loss (``jaxell.nn.losses.LOSS_FORMS``: an embedding of the sampling loss,
      or ``"bhattacharyya"``); the
      multibin head uses ``multibin_loss`` instead.
    - `augment`, `masking` (``"none"``, ``"ellipse"``, ``"mask"``): see ``jaxell.nn.augment``.
    - `checkpoint_every`: period of the ``last`` checkpoint in epochs (the last epoch is
      always saved), and of the ``best`` one (kept in memory from its epoch until then); a
      resumed run restarts after the latest saved epoch.
    - `seed`: initialisation, data order and augmentation.
    - `select`: which weights are the run's network (its ``best`` checkpoint): ``"val"``, the
      epoch of the best validation IoU (the reference; ``jaxell.pipeline.train_object`` then
      holds out a sixth of the views to validate), or ``"last"``, the last epoch's (every view
      trains; a validation set, if given, is still scored every `eval_every` epochs).
    - `weight_decay`: AdamW's decoupled weight decay (0: Adam, the reference).
    - `clean_epochs`: the last this many epochs train on crops without augmentation (the test
      crops' distribution; 0: augmented to the end, the reference).
    - `area_weight`: ``w`` of a term ``w · log_area_loss`` added to the loss of the sampling
      head (``jaxell.nn.losses.log_area_loss``; 0: the paper's loss alone).
    """

    model: ModelConfig = PRESETS["cpu"]
    epochs: int = 30
    batch_size: int = 16
    lr: float = 5e-5
    lr_halve_at: int | tuple[int, ...] | None = None
    lr_decay: str = "halve"
    eval_every: int = 1
    form: str = "ab"
    augment: AugmentConfig = AugmentConfig()
    masking: str = "none"
    checkpoint_every: int = 1
    seed: int = 0
    select: str = "val"
    weight_decay: float = 0.0
    clean_epochs: int = 0
    area_weight: float = 0.0

    def __post_init__(self):
        if self.masking not in MASKINGS:
            raise ValueError(f"masking must be one of {MASKINGS}, got {self.masking!r}")
        if self.lr_decay not in ("halve", "cosine"):
            raise ValueError(f"lr_decay must be 'halve' or 'cosine', got {self.lr_decay!r}")
        if self.select not in SELECTIONS:
            raise ValueError(f"select must be one of {SELECTIONS}, got {self.select!r}")
        if self.form not in LOSS_FORMS:
            raise ValueError(f"form must be one of {LOSS_FORMS}, got {self.form!r}")
        if isinstance(self.area_weight, bool) or not (
            isinstance(self.area_weight, int | float) and 0 <= self.area_weight < 1e300
        ):
            raise ValueError(f"area_weight must be a finite number >= 0, got {self.area_weight!r}")
        if self.area_weight and self.model.head != "sampling":
            raise ValueError("area_weight applies to the sampling head only")
        for name in ("epochs", "batch_size", "eval_every", "checkpoint_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        c = self.clean_epochs
        if isinstance(c, bool) or not (isinstance(c, int) and 0 <= c <= self.epochs):
            raise ValueError(f"clean_epochs must be an integer in [0, epochs], got {c!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if isinstance(self.weight_decay, bool) or not (
            isinstance(self.weight_decay, int | float) and 0 <= self.weight_decay < 1
        ):
            raise ValueError(f"weight_decay must be in [0, 1), got {self.weight_decay!r}")
        if isinstance(self.lr, bool) or not (
            isinstance(self.lr, int | float) and 0 < self.lr < 1e300
        ):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")

    def to_json(self) -> dict:
        """The fields as JSON holds them (tuples as lists), so that a configuration read back
        from a run's file compares equal to the one it was written from."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @staticmethod
    def from_json(d: dict) -> TrainConfig:
        d = dict(d)
        d["model"] = ModelConfig(**d["model"])
        aug = dict(d["augment"])
        aug["blur_sigma"] = tuple(aug["blur_sigma"])
        aug["jitter"] = tuple(aug["jitter"])
        d["augment"] = AugmentConfig(**aug)
        if isinstance(d.get("lr_halve_at"), list):
            d["lr_halve_at"] = tuple(d["lr_halve_at"])
        return TrainConfig(**d)


#: Training schedules. ``paper``: the reference's (VGG-19, 256 px, batch 16, Adam 5e-5 halved
#: after 50 of 100 epochs), for a GPU. ``cpu``: chosen by measurement on this project's 2-core
#: CPU for the main job (issue 12; 5 synthetic LINEMOD objects, 200 training / 200 test views
#: each, one network per object, mean over objects, test-time augmentation 9): VGG-11 ×0.25 on
#: 64-pixel crops with batch-norm after every convolution (``PRESETS["cpu"]``), Adam 1e-3 on a
#: cosine decay over 180 epochs: mean IoU 0.942, ADD-10 % 0.765, proj-5 px 0.968. Rows it beat
#: (shared-backbone variant, same data): no conv batch-norm 0.875 / 0.463 at 60 epochs (with it
#: 0.900 / 0.610); 120 epochs halved 0.917 / 0.629; 180 epochs halved 0.929 / 0.706; batch 32,
#: 96-pixel crops (2.2× the time), the distance and Bhattacharyya losses, no rotation
#: augmentation: within ±0.05 ADD-10 of their controls or worse. Then (2026-12-18) the last
#: epoch's weights with every training view fitting (``select="last"``) instead of the best
#: epoch on a held-out sixth: the main job 0.757 → 0.795 ADD-10 %, 0.958 → 0.970 proj-5 (with
#: the area-keeping test-time mean); rotations ±180°, weight decay 1e-4 and 20 clean last
#: epochs did not gain, nor did a term 10 · ``log_area_loss`` added to the paper's loss
#: (``area_weight``; the main job 0.795 → 0.818 ADD-10 %, over two seeds +0.014 [−0.004,
#: +0.031], a tie; ``full_pose``'s far test 0.825 → 0.725 valid, worse beyond noise) or scale
#: augmentation (``AugmentConfig.zoom`` 0.1).
#: The commands are in docs/results/linemod_position.md.
TRAIN_PRESETS = {
    "paper": TrainConfig(
        model=PRESETS["paper"], epochs=100, batch_size=16, lr=5e-5, lr_halve_at=50, eval_every=1
    ),
    "cpu": TrainConfig(
        model=PRESETS["cpu"],
        epochs=180,
        batch_size=16,
        lr=1e-3,
        lr_decay="cosine",
        eval_every=4,
        # An orbax save costs 1–2 s on this CPU, 1–2 epochs of training: every 20 epochs (a
        # resumed run repeats at most 20 epochs; the best one is written with the last).
        checkpoint_every=20,
        # The last epoch's weights, every view training: a fifth more steps per epoch, and no
        # choice among epochs by the IoU of ~33 views (docs/results/linemod_position.md, the
        # levers: the gain is the steps' more than the views').
        select="last",
    ),
}


class Interrupted(Exception):
    """Raised by an ``on_epoch_end`` callback to stop a run (the checkpoint is already saved)."""


@dataclasses.dataclass
class TrainResult:
    """What a run leaves: its per-step losses, per-epoch metrics and where the weights are."""

    losses: list[float]
    metrics: list[dict]
    #: The validation IoU of the ``best`` checkpoint's epoch (``select="last"``: the last
    #: epoch's, None without a validation set; ``"val"`` without one: −1).
    best_iou: float | None
    out_dir: Path | None
    trainer: Trainer
    #: Per-step diagnostics of the steps this call ran, aligned with ``losses``:
    #: ``grad_norm`` and ``out_grad_norm`` (see ``Trainer.step``).
    diagnostics: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    #: With ``out_dir=None``: the state of the best epoch (host arrays) and its ``train.json``
    #: entries (``epoch``, ``best_iou`` and the epoch's metrics); None when written to disk.
    best_state: dict | None = None
    best_info: dict | None = None


def _loss_values(out, labels: Ellipse, cfg: TrainConfig):
    if cfg.model.head == "sampling":
        pred = decode(out, cfg.model)
        loss = ellipse_loss(pred, labels, cfg.form)
        if cfg.area_weight:
            loss = loss + cfg.area_weight * log_area_loss(pred, labels)
        return loss
    return multibin_loss(out, labels, cfg.model.bins)


def _compiled(cfg: TrainConfig, steps_per_epoch: int, devices: tuple):
    """Graph definitions, optimiser and jitted functions for one (config, devices).

    Cached on the fields the programs depend on, so that every ``Trainer`` of the same
    network, loss and schedule in a process (another seed, augmentation, validation period or
    ``select``, a resumed run, the tests) shares one compilation.
    """
    program = dataclasses.replace(
        cfg, eval_every=1, checkpoint_every=1, seed=0, select="val", augment=AugmentConfig(),
        masking="none", batch_size=1, clean_epochs=0,
    )  # fmt: skip
    return _programs(program, steps_per_epoch, devices)


@functools.lru_cache(maxsize=16)
def _programs(cfg: TrainConfig, steps_per_epoch: int, devices: tuple):
    mesh = Mesh(np.array(devices), ("data",))
    replicated = NamedSharding(mesh, PartitionSpec())
    sharded = NamedSharding(mesh, PartitionSpec("data"))
    abstract = nnx.eval_shape(lambda: EllipseRegressor(cfg.model))
    abstract.eval()
    graph_eval = nnx.graphdef(abstract)
    abstract.train()
    graph_train = nnx.graphdef(abstract)
    halve = cfg.lr_halve_at
    halve = () if halve is None else (halve,) if isinstance(halve, int) else tuple(halve)
    if cfg.lr_decay == "cosine":
        schedule = optax.cosine_decay_schedule(cfg.lr, cfg.epochs * steps_per_epoch)
    else:
        boundaries = {e * steps_per_epoch: 0.5 for e in halve}
        schedule = optax.piecewise_constant_schedule(cfg.lr, boundaries)
    if cfg.weight_decay:  # decoupled from the gradient (AdamW), scaled by the schedule
        tx = optax.adamw(schedule, weight_decay=cfg.weight_decay)
    else:
        tx = optax.adam(schedule)

    def train_step(state, images, labels: Ellipse, valid, obj):
        # One device's shard of the batch (jaxell.nn.parallel.data_parallel): sums over its
        # samples, totalled over the devices once, with the gradients.
        x = images.astype(jnp.float32) / 255.0
        w = valid.astype(jnp.float32)

        def loss_fn(params, stats):
            model = nnx.merge(graph_train, params, stats, copy=True)
            out = model(x, obj)
            loss = jnp.sum(_loss_values(out, labels, cfg) * w)
            return loss, (nnx.split(model, nnx.Param, ...)[2], out)

        (loss, (stats, out)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state["params"], state["stats"]
        )
        # Diagnostics (they do not change the step): the global gradient norm over the
        # parameters, and the mean norm of each sample's loss gradient with respect to its
        # own network outputs (the ellipse parameters), the paper's training-stability plot.
        # The loss is per sample, so one gradient of the masked sum gives every row at once.
        out = jax.lax.stop_gradient(out)
        g_out = jax.grad(lambda o: jnp.sum(_loss_values(o, labels, cfg) * w))(out)
        out_norm = jnp.sum(jnp.sqrt(jnp.sum(g_out * g_out, axis=-1)) * w)
        # The masked mean over the whole batch: totals over the devices, in one sum.
        grads, loss, out_norm, count = sum_across_devices((grads, loss, out_norm, jnp.sum(w)))
        count = jnp.maximum(count, 1.0)
        grads = jax.tree.map(lambda g: g / count, grads)
        loss = loss / count
        diag = {"grad_norm": optax.tree.norm(grads), "out_grad_norm": out_norm / count}
        # optax mixes Python floats with int32 counts, which strict promotion (jaxell's test
        # setting) rejects; jaxell's own arithmetic stays strict.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt = tx.update(grads, state["opt"], state["params"])
            params = optax.apply_updates(state["params"], updates)
        return {"params": params, "stats": stats, "opt": opt}, loss, diag

    def predict(state, images, obj):
        model = nnx.merge(graph_eval, state["params"], state["stats"], copy=True)
        return model(images.astype(jnp.float32) / 255.0, obj)

    step = data_parallel(train_step, mesh)

    def init_opt(params):
        with jax.numpy_dtype_promotion("standard"):
            return tx.init(params)

    init_opt = jax.jit(init_opt, out_shardings=replicated)
    return dict(
        replicated=replicated,
        sharded=sharded,
        graph_train=graph_train,
        schedule=schedule,
        tx=tx,
        step=step,
        init_opt=init_opt,
        predict=_under_mesh(mesh, jax.jit(predict, out_shardings=replicated)),
    )


def _under_mesh(mesh, fn):
    """``fn`` traced and run with ``mesh`` as the context mesh (``jax.set_mesh``): the native
    convolution (``jaxell.nn.model``, ``conv="native"``) then runs per device on its shard of
    the batch (``shard_map``) rather than on the whole batch gathered to every device."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        with jax.set_mesh(mesh):
            return fn(*args, **kwargs)

    return run


def abstract_state(cfg: TrainConfig, sharding=None) -> dict:
    """Shapes and dtypes (``jax.ShapeDtypeStruct``) of a run's checkpointed state, uncompiled."""
    abstract = nnx.eval_shape(lambda: EllipseRegressor(cfg.model))
    abstract.train()
    _, params, stats = nnx.split(abstract, nnx.Param, ...)
    tx = _compiled(cfg, 1, tuple(jax.local_devices()[:1]))["tx"]
    with jax.numpy_dtype_promotion("standard"):
        opt = jax.eval_shape(tx.init, params)
    state = {"params": params, "stats": stats, "opt": opt}
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding), state)


def checkpointer():
    """orbax's ``StandardCheckpointer`` for this process.

    In a multi-process run (``jax.distributed``) a checkpoint is this process's alone (orbax
    would otherwise wait at barriers for the others), written from and read into host (NumPy)
    arrays: orbax does not serialise process-local device arrays there. jaxell writes
    checkpoints from process 0 only in such a run (``jaxell.pipeline.distributed``).
    """
    import orbax.checkpoint as ocp

    if jax.process_count() == 1:
        return ocp.StandardCheckpointer()
    p = jax.process_index()
    opts = ocp.options.MultiprocessingOptions(
        primary_host=p, active_processes={p}, barrier_sync_key_prefix=f"jaxell_{p}"
    )
    return ocp.StandardCheckpointer(multiprocessing_options=opts)


def restore_state(path, target: dict, sharding=None) -> dict:
    """A checkpointed state restored onto ``target``'s shapes (``abstract_state``), placed with
    ``sharding`` (default: the target's). ``ValueError`` naming the folder if its arrays do not
    match."""
    ckpt = checkpointer()
    try:
        if jax.process_count() == 1:
            return ckpt.restore(path, target)
        host = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), target)
        state = ckpt.restore(path, host)
    except Exception as e:  # orbax raises assorted errors with shapes, not the folder
        raise ValueError(f"{path}: cannot restore the checkpoint: {e}") from None
    finally:
        ckpt.close()
    put = (lambda a: jax.device_put(a, sharding)) if sharding is not None else jnp.asarray
    return jax.tree.map(put, state)


class Trainer:
    """A network, its optimiser state and the compiled, sharded step and evaluation."""

    def __init__(self, cfg: TrainConfig, steps_per_epoch: int, devices=None, init_weights=None):
        self.cfg = cfg
        # This process's devices: in a multi-process run each trains its own networks. By
        # default as many of them as divide the batch (one CPU device per core, see
        # jaxell.runtime, may be more devices than a batch splits into).
        if devices is None:
            local = jax.local_devices()
            devices = local[: max(k for k in range(1, len(local) + 1) if cfg.batch_size % k == 0)]
        devices = tuple(devices)
        self.devices = devices
        if cfg.batch_size % len(devices):
            raise ValueError(
                f"batch_size {cfg.batch_size} must be a multiple of the {len(devices)} devices"
            )
        fns = _compiled(cfg, steps_per_epoch, devices)
        self.replicated, self.sharded = fns["replicated"], fns["sharded"]
        self.schedule, self.tx = fns["schedule"], fns["tx"]
        self._step, self._predict = fns["step"], fns["predict"]
        model = EllipseRegressor(cfg.model, seed=cfg.seed)
        if init_weights is not None:
            load_torchvision_vgg(model, init_weights)
        model.train()
        graph, params, stats = nnx.split(model, nnx.Param, ...)
        assert graph == fns["graph_train"]
        params, stats = jax.device_put((params, stats), self.replicated)
        self.state = {"params": params, "stats": stats, "opt": fns["init_opt"](params)}

    # -- host-side wrappers ----------------------------------------------------------------

    def step(self, images, labels: Ellipse, valid, obj=None):
        """One optimisation step on a host batch; returns the loss (a device scalar). ``obj``:
        the head of each sample (``ModelConfig.objects``; default 0).

        The step's diagnostics (device scalars ``grad_norm``: global norm of the parameter
        gradient; ``out_grad_norm``: mean norm of each sample's loss gradient with respect to
        its network outputs) are left in ``self.last_diagnostics``.
        """
        put = lambda a: jax.device_put(a, self.sharded)
        labels = jax.tree.map(lambda a: put(np.asarray(a, np.float32)), labels)
        obj = np.zeros(len(images), np.int32) if obj is None else np.asarray(obj, np.int32)
        self.state, loss, self.last_diagnostics = self._step(
            self.state, put(images), labels, put(valid), put(obj)
        )
        return loss

    def predict(self, images: np.ndarray, chunk: int | None = None, obj=None) -> np.ndarray:
        """Raw network outputs ``(N, k)`` for uint8 crops ``(N, S, S, 3)``, in eval mode;
        ``obj (N,)``: the head of each crop (default 0).

        Runs in fixed-size chunks (padded; ``chunk`` rounded up to a multiple of the devices),
        so that any ``N`` reuses one compiled program.
        """
        k = len(self.devices)
        chunk = -(-(chunk or self.cfg.batch_size) // k) * k  # split evenly over the devices
        n = len(images)
        obj = np.zeros(n, np.int32) if obj is None else np.asarray(obj, np.int32)
        outs = []
        for i in range(0, n, chunk):
            part = images[i : i + chunk]
            po = obj[i : i + chunk]
            pad = chunk - len(part)
            if pad:
                part = np.concatenate([part, np.zeros((pad, *part.shape[1:]), part.dtype)])
                po = np.concatenate([po, np.zeros(pad, np.int32)])
            put = lambda a: jax.device_put(a, self.sharded)
            out = self._predict(self.state, put(part), put(po))
            outs.append(np.asarray(out)[: chunk - pad])
        return np.concatenate(outs) if outs else np.zeros((0, self.cfg.model.outputs))

    def params_numpy(self) -> dict:
        return jax.tree.map(np.asarray, nnx.to_pure_dict(self.state["params"]))

    # -- checkpoints ----------------------------------------------------------------------

    def save(self, path: Path, extra: dict, state: dict | None = None) -> None:
        """Write ``state`` (default: the current one) to the checkpoint folder ``path``,
        replacing it crash-safely.

        The new checkpoint is written beside it (``path.tmp``; complete once its
        ``train.json`` exists, written last and atomically) and swapped in by two renames,
        the previous one kept as ``path.old`` until the swap is done. A process killed at any
        point leaves at least one complete checkpoint among the three names, which
        `recover_checkpoint` (called by `train` on resume) puts back as ``path``.
        """
        path = Path(path).absolute()
        tmp, old = _siblings(path)
        _discard(tmp)
        ckpt = checkpointer()
        state = self.state if state is None else state
        ckpt.save(tmp, state if jax.process_count() == 1 else jax.device_get(state))
        ckpt.wait_until_finished()
        ckpt.close()
        write_json_atomic(tmp / "train.json", {"config": self.cfg.to_json(), **extra})
        if path.exists():
            _discard(old)
            path.rename(old)
        tmp.rename(path)
        _discard(old)

    def restore(self, path: Path) -> dict:
        """Load the checkpoint folder ``path`` (`save`'s); ``ValueError`` naming it if its
        configuration or its arrays do not match this trainer's."""
        path = Path(path).absolute()
        info = _checkpoint_info(path)
        if info is None:
            raise ValueError(f"{path}: not a complete jaxell checkpoint (no valid train.json)")
        check_compatible(info.get("config"), self.cfg, path)
        target = abstract_state(self.cfg, self.replicated)
        self.state = restore_state(path, target, self.replicated)
        return info


# ----------------------------------------------------------------------------- checkpoint files

#: Configuration fields a resumed run may change: they do not change what has been computed.
RESUMABLE_CHANGES = ("epochs", "eval_every", "checkpoint_every")


def _siblings(path: Path) -> tuple[Path, Path]:
    return path.with_name(path.name + ".tmp"), path.with_name(path.name + ".old")


def _discard(path: Path) -> None:
    """Remove a folder in one atomic step (renamed away, then deleted), so that a crash never
    leaves a half-deleted folder under a checkpoint's name."""
    for leftover in path.parent.glob(f"{path.name}.orbax-checkpoint-tmp*"):
        shutil.rmtree(leftover, ignore_errors=True)  # orbax's own unfinished write
    if path.exists():
        trash = path.with_name(f".{path.name}.trash.{os.getpid()}.{time.time_ns()}")
        path.rename(trash)
        shutil.rmtree(trash, ignore_errors=True)


def _checkpoint_info(path: Path) -> dict | None:
    """``train.json`` of a complete checkpoint folder, else None."""
    try:
        info = json.loads((path / "train.json").read_text())
    except (OSError, ValueError):
        return None
    epoch = info.get("epoch") if isinstance(info, dict) else None
    if isinstance(epoch, bool) or not isinstance(epoch, int):
        return None
    return info


def newest_checkpoint(path: str | Path) -> tuple[Path, dict] | None:
    """The newest complete checkpoint among ``path`` and the ``.tmp``/``.old`` folders an
    interrupted `Trainer.save` leaves, and its ``train.json``; None if there is none. Reads
    only (a save may be running)."""
    path = Path(path).absolute()
    found = []
    for rank, p in enumerate((path, *_siblings(path))):
        info = _checkpoint_info(p)
        if info is not None:
            found.append((info["epoch"], -rank, p, info))
    if not found:
        return None
    _, _, p, info = max(found, key=lambda f: f[:2])
    return p, info


def recover_checkpoint(path: str | Path) -> dict | None:
    """Finish or undo an interrupted `Trainer.save` of ``path``: the newest complete
    checkpoint among ``path``, ``path.tmp`` and ``path.old`` becomes ``path`` and the others
    are removed. Returns its ``train.json`` (None if no complete checkpoint exists)."""
    path = Path(path).absolute()
    hit = newest_checkpoint(path)
    tmp, old = _siblings(path)
    if hit is not None and hit[0] != path:
        _discard(path)
        hit[0].rename(path)
    for p in (tmp, old):
        _discard(p)
    for trash in path.parent.glob(f".{path.name}*.trash.*"):  # removals a crash cut short
        shutil.rmtree(trash, ignore_errors=True)
    return None if hit is None else hit[1]


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_compatible(saved, cfg: TrainConfig, path: Path) -> None:
    """``ValueError`` naming the checkpoint and the fields unless the checkpoint's saved
    configuration is ``cfg``'s, up to `RESUMABLE_CHANGES`: a network of another shape (width,
    depth, input size …) or another schedule cannot continue it."""
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: train.json holds no training configuration")
    norm = lambda d: _flat(json.loads(json.dumps(d)))
    a, b = norm(saved), norm(cfg.to_json())
    diff = [
        f"{k}: {a.get(k, '(absent)')!r} in the checkpoint, {b.get(k, '(absent)')!r} now"
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k) and k not in RESUMABLE_CHANGES
    ]
    if diff:
        raise ValueError(
            f"{path}: the checkpoint was trained with another configuration ("
            + "; ".join(diff)
            + "); resume with the same one, or start over (resume=False, --no-resume)"
        )


def _read_metrics(path: Path, upto: int) -> list[dict]:
    """The metrics lines of epochs ``<= upto``. A line cut by a crash (or otherwise not
    JSON) is skipped with a warning; every complete line is kept."""
    if not path.is_file():
        return []
    out = []
    lines = path.read_bytes().decode("utf-8", errors="replace").splitlines()
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            m = json.loads(line)
            epoch = m["epoch"]
        except (ValueError, KeyError, TypeError):
            warnings.warn(f"{path}: line {n} is not a metrics record (cut by a crash?): skipped",
                          stacklevel=3)  # fmt: skip
            continue
        if isinstance(epoch, int) and epoch <= upto:
            out.append(m)
    return out


def evaluate(trainer: Trainer, crops: np.ndarray, labels: Ellipse, obj=None) -> dict:
    """Mean IoU and fraction of IoU > 0.8 of the network's ellipses on prepared crops
    (``obj``: the head of each crop)."""
    out = trainer.predict(crops, obj=obj)
    pred = decode(jnp.asarray(out), trainer.cfg.model)
    lab = Ellipse.create(labels.center, labels.axes, labels.angle, dtype=jnp.float32)
    iou = np.asarray(ellipse_iou(pred, lab), np.float64)
    return {
        "val_mean_iou": float(iou.mean()),
        "val_frac_iou_gt_0.8": float((iou > 0.8).mean()),
        "val_n": len(iou),
    }


class _Prefetch:
    """Batches of one epoch made on a thread, at most ``depth`` ahead of the consumer."""

    def __init__(self, make, n: int, depth: int = 2):
        self.q: queue.Queue = queue.Queue(maxsize=depth)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(make, n), daemon=True)
        self.thread.start()

    def _put(self, item) -> bool:
        while not self.stop.is_set():
            try:
                self.q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, make, n):
        try:
            for b in range(n):
                if not self._put(make(b)):
                    return
        except BaseException as e:  # handed to the consumer
            self._put(e)

    def get(self):
        item = self.q.get()
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self):
        self.stop.set()
        self.thread.join()


#: Per-step diagnostics of ``Trainer.step``; each epoch's metrics hold their mean and ``_max``.
DIAGNOSTICS = ("grad_norm", "out_grad_norm")


def _read(pending, into: dict) -> float:
    """A step's loss as a float; its diagnostics appended to ``into``."""
    loss, diag = pending
    for k in DIAGNOSTICS:
        into[k].append(float(diag[k]))
    return float(loss)


def _lr(schedule, step: int) -> float:
    with jax.numpy_dtype_promotion("standard"):
        return float(schedule(step))


def _epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng((seed, epoch, 0)).permutation(n)


def _batch_rng(seed: int, epoch: int, b: int) -> np.random.Generator:
    return np.random.default_rng((seed, epoch, 1, b))


def train(
    train_data: EllipseData,
    val_data: EllipseData | None,
    config: TrainConfig,
    out_dir: str | Path | None = None,
    *,
    resume: bool = True,
    devices=None,
    init_weights: str | Path | None = None,
    backgrounds: Backgrounds | None = None,
    progress: bool = True,
    on_epoch_end=None,
) -> TrainResult:
    """Train one object's network (see the module docstring). Returns a ``TrainResult``.

    ``out_dir`` receives ``last/`` and ``best/`` (orbax, with ``train.json``: the config and
    the epoch's metrics) and ``metrics.jsonl``; None keeps everything in memory.
    ``on_epoch_end(epoch, metrics)`` is called after each epoch's checkpoint; raising
    ``Interrupted`` from it stops the run as an interruption would.
    """
    from tqdm import tqdm

    from jaxell.geometry import validation as _checks

    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    for name, data in (("train_data", train_data), ("val_data", val_data)):
        if data is None and name == "val_data":
            continue
        if not isinstance(data, EllipseData):
            raise ValueError(f"{name} must be an EllipseData, got {type(data).__name__}")
        if len(data):
            _checks.ellipse(f"{name}.ellipses", data.ellipses)
    cfg = config
    n = len(train_data)
    steps = n // cfg.batch_size
    if steps == 0:
        raise ValueError(f"batch_size {cfg.batch_size} exceeds the {n} training samples")
    size = cfg.model.input_size
    trainer = Trainer(cfg, steps, devices=devices, init_weights=init_weights)
    out = Path(out_dir) if out_dir is not None else None
    metrics: list[dict] = []
    start, best = 0, -1.0
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if resume:
            # A save interrupted at any point leaves a complete checkpoint under one of three
            # names: put each back, then continue from the newer of last and best.
            found = [(name, recover_checkpoint(out / name)) for name in ("last", "best")]
            found = [(n, i) for n, i in found if i is not None]
            if found:
                name, info = max(found, key=lambda f: f[1]["epoch"])
                info = trainer.restore(out / name)
                start, best = info["epoch"] + 1, info["best_iou"]
                metrics = _read_metrics(out / "metrics.jsonl", info["epoch"])
                if not any(m["epoch"] == info["epoch"] for m in metrics):
                    # The checkpoint holds its epoch's metrics line (lost from the file).
                    rec = {k: v for k, v in info.items() if k not in ("config", "best_iou")}
                    metrics.append(rec)
                metrics.sort(key=lambda m: m["epoch"])
        else:
            for name in ("last", "best"):  # another run's state must not be resumed later
                for p in (out / name, *_siblings((out / name).absolute())):
                    _discard(p.absolute())
        write_text_atomic(out / "metrics.jsonl", "".join(json.dumps(m) + "\n" for m in metrics))

    val = None
    if val_data is not None and len(val_data):
        crops, labels, _, _ = make_batch(
            val_data, np.arange(len(val_data)), size, np.random.default_rng(0), NO_AUGMENT
        )
        val = (crops, labels, val_data.object_ids())

    def plan(epoch):
        """An epoch's batches before their crops: indices, generators, homographies and
        labels (the draws of ``make_batch``, its labels transformed in one XLA call)."""
        order = _epoch_order(cfg.seed, epoch, n)
        bs = cfg.batch_size
        idx = [order[b * bs : (b + 1) * bs] for b in range(steps)]
        rngs = [_batch_rng(cfg.seed, epoch, b) for b in range(steps)]
        aug = NO_AUGMENT if epoch >= cfg.epochs - cfg.clean_epochs else cfg.augment
        H = [batch_homographies(train_data, idx[b], size, rngs[b], aug) for b in range(steps)]
        lab, valid = batch_labels(train_data, np.concatenate(idx), np.concatenate(H), size)
        return idx, rngs, H, lab, valid, aug

    # Every epoch planned here, so that the prefetch thread, which runs through all the
    # run's batches without stopping at epochs, does host work only: an XLA call from it
    # would queue behind the training step on the same device (~60 ms a batch).
    plans = [plan(e) for e in range(start, cfg.epochs)]

    def make(g):
        idx, rngs, H, lab, valid, aug = plans[g // steps]
        b = g % steps
        rows = slice(b * cfg.batch_size, (b + 1) * cfg.batch_size)
        lb = Ellipse(lab.center[rows], lab.axes[rows], lab.angle[rows])
        imgs = batch_crops(train_data, idx[b], H[b], lb, valid[rows], size, rngs[b],
                           aug, cfg.masking, backgrounds)  # fmt: skip
        return imgs, lb, valid[rows], train_data.object_ids(idx[b])

    losses: list[float] = []
    diagnostics: dict[str, list[float]] = {k: [] for k in DIAGNOSTICS}
    bar = tqdm(
        total=cfg.epochs * steps,
        initial=start * steps,
        disable=not progress,
        unit="step",
        dynamic_ncols=True,
    )
    last_iou = float("nan")
    # The progress bar's validation IoU, once there is one (none without a validation set).
    shown_iou = lambda: {} if last_iou != last_iou else {"iou": f"{last_iou:.3f}"}
    best_state = best_info = None
    best_unsaved = False
    t_run = time.perf_counter()
    elapsed0 = metrics[-1].get("elapsed_s", 0.0) if metrics else 0.0
    pre = _Prefetch(make, len(plans) * steps)
    try:
        for epoch in range(start, cfg.epochs):
            t0 = time.perf_counter()
            epoch_losses = []
            epoch_diag = {k: [] for k in DIAGNOSTICS}
            pending = None
            for _ in range(steps):
                imgs, lab, valid, obj = pre.get()
                loss = trainer.step(imgs, lab, valid, obj), trainer.last_diagnostics
                if pending is not None:  # read the previous loss: the device stays busy
                    epoch_losses.append(_read(pending, epoch_diag))
                    bar.update(1)
                    dt = time.perf_counter() - t0
                    bar.set_postfix(
                        loss=f"{epoch_losses[-1]:.4g}",
                        **shown_iou(),
                        img_s=f"{len(epoch_losses) * cfg.batch_size / dt:.1f}",
                    )
                pending = loss
            epoch_losses.append(_read(pending, epoch_diag))
            bar.update(1)
            dt = time.perf_counter() - t0
            losses.extend(epoch_losses)
            for k, v in epoch_diag.items():
                diagnostics[k].extend(v)
            m = {
                "epoch": epoch,
                "step": (epoch + 1) * steps,
                "loss": float(np.mean(epoch_losses)),
                "lr": _lr(trainer.schedule, epoch * steps),
                "images_per_s": steps * cfg.batch_size / dt,
                "epoch_s": dt,
            }
            for k, v in epoch_diag.items():
                m[k] = float(np.mean(v))
                m[f"{k}_max"] = float(np.max(v))
            final = epoch + 1 == cfg.epochs
            if val is not None and ((epoch + 1) % cfg.eval_every == 0 or final):
                m.update(evaluate(trainer, *val))
                last_iou = m["val_mean_iou"]
            if cfg.select == "val" and "val_mean_iou" in m:
                m["best"] = last_iou > best
            elif cfg.select == "last":
                m["best"] = final
            if m.get("best"):
                # Kept in memory, written with the next "last" checkpoint: one orbax save
                # costs ~1 s here, and the best epoch changes at most evaluations.
                best = m.get("val_mean_iou")  # None: "last" without a validation set
                best_state = jax.tree.map(jnp.copy, trainer.state)  # the step donates it
                best_info, best_unsaved = {"epoch": epoch, "best_iou": best, **m}, True
            m["elapsed_s"] = elapsed0 + time.perf_counter() - t_run
            metrics.append(m)
            if out is not None:
                with open(out / "metrics.jsonl", "a") as f:
                    f.write(json.dumps(m) + "\n")
                if (epoch + 1) % cfg.checkpoint_every == 0 or epoch + 1 == cfg.epochs:
                    if best_unsaved:
                        trainer.save(out / "best", best_info, best_state)
                        best_unsaved = False
                    trainer.save(out / "last", {"epoch": epoch, "best_iou": best, **m})
            rate = f"{m['images_per_s']:.1f}"
            bar.set_postfix(loss=f"{m['loss']:.4g}", **shown_iou(), img_s=rate)
            if on_epoch_end is not None:
                on_epoch_end(epoch, m)
    finally:
        pre.close()
        bar.close()
    if out is not None:  # on disk
        best_state = best_info = None
    elif best_state is not None:
        best_state = jax.device_get(best_state)
    return TrainResult(losses, metrics, best, out, trainer, diagnostics, best_state, best_info)


# ----------------------------------------------------------------------------- the recipe


def training_config(
    preset: str = "cpu",
    *,
    epochs: int | None = None,
    batch_size: int | None = None,
    seed: int = 0,
    model: dict | None = None,
    **fields,
) -> TrainConfig:
    """``TRAIN_PRESETS[preset]`` as every entry point of jaxell runs it.

    **Arguments:**
    - `epochs`: run for this many epochs instead of the preset's; the learning-rate halvings
      move in proportion (``round(h · epochs / preset epochs)``, at least 1, repeats merged),
      and so do the clean epochs; the evaluation and checkpoint periods are capped at
      ``epochs``.
    - `batch_size`, `seed`: replace the preset's.
    - `model`: fields of the ``ModelConfig`` to replace (e.g. ``{"head": "multibin"}``).
    - `fields`: other ``TrainConfig`` fields to replace (e.g. ``masking="mask"``).

    ``ValueError`` naming the argument for an unknown preset or field or a bad value.
    """
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"preset must be one of {sorted(TRAIN_PRESETS)}, got {preset!r}")
    cfg = TRAIN_PRESETS[preset]
    if epochs is not None:
        if not (isinstance(epochs, int) and epochs >= 1):
            raise ValueError(f"epochs must be an integer >= 1, got {epochs!r}")
        halve = cfg.lr_halve_at
        if halve is not None and epochs != cfg.epochs:
            halve = (halve,) if isinstance(halve, int) else halve
            halve = tuple(sorted({max(1, round(h * epochs / cfg.epochs)) for h in halve}))
        cfg = dataclasses.replace(
            cfg,
            epochs=epochs,
            lr_halve_at=halve,
            eval_every=min(cfg.eval_every, epochs),
            checkpoint_every=min(cfg.checkpoint_every, epochs),
            clean_epochs=round(cfg.clean_epochs * epochs / cfg.epochs),
        )
    if batch_size is not None:
        fields["batch_size"] = batch_size
    if model:
        fields["model"] = dataclasses.replace(cfg.model, **model)
    unknown = set(fields) - {f.name for f in dataclasses.fields(TrainConfig)}
    if unknown:
        raise ValueError(f"unknown TrainConfig fields {sorted(unknown)}")
    return dataclasses.replace(cfg, seed=seed, **fields)


def validation_split(n: int, seed, minimum: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The reference's split of ``n`` training samples: ``(fit, val)`` sorted indices, a
    seeded random sixth validating (the best checkpoint) — at least ``minimum`` but at most
    half of them — and the rest fitting. ``seed``: anything ``numpy.random.default_rng``
    takes (e.g. ``[seed, object]``). ``ValueError`` for fewer than 2 samples.
    """
    if not (isinstance(minimum, int) and minimum >= 1):
        raise ValueError(f"minimum must be an integer >= 1, got {minimum!r}")
    if n < 2:
        raise ValueError(f"n must be >= 2 (one sample fits, one validates), got {n}")
    k = max(min(minimum, n // 2), n // 6)
    val = np.sort(np.random.default_rng(seed).permutation(n)[:k])
    return np.setdiff1d(np.arange(n), val), val


# ----------------------------------------------------------------------------- CLI


def _parser():
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m jaxell.nn.train", description="Train one object's ellipse regressor."
    )
    p.add_argument("--preset", choices=sorted(TRAIN_PRESETS), default="cpu")
    p.add_argument("--out", required=True, help="run folder (checkpoints, metrics.jsonl)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="training data .npz (EllipseData.save)")
    src.add_argument("--toy", type=int, metavar="N", help="a synthetic object with N images")
    p.add_argument("--val", help="validation data .npz (default with --toy: 60 new images)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--lr-halve-at", type=int, nargs="+", help="epochs after which lr halves")
    p.add_argument("--width", type=float, help="override the preset's width multiplier")
    p.add_argument("--depth", type=int, choices=(11, 16, 19))
    p.add_argument("--input-size", type=int)
    p.add_argument("--dtype", choices=("float32", "bfloat16"), help="convolution precision")
    p.add_argument("--eval-every", type=int)
    p.add_argument("--form", choices=LOSS_FORMS)
    p.add_argument("--head", choices=("sampling", "multibin"))
    p.add_argument("--masking", choices=MASKINGS)
    p.add_argument("--area-weight", type=float, help="weight of the log-area term of the loss")
    p.add_argument(
        "--select",
        choices=SELECTIONS,
        help="the network: the best validation epoch's or the last epoch's weights",
    )
    p.add_argument("--backgrounds", help="folder of background images (default: procedural)")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--init-weights", help="local torchvision vgg state_dict (.pth or .npz)")
    p.add_argument("--seed", type=int)
    p.add_argument("--no-resume", action="store_true", help="start over even if --out has a run")
    p.add_argument("--no-progress", action="store_true")
    return p


def _check_args(args, p) -> None:
    import math

    for name in ("epochs", "batch_size", "eval_every", "toy", "input_size"):
        v = getattr(args, name)
        if v is not None and v < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    for name in ("lr", "width"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            p.error(f"--{name.replace('_', '-')} must be a positive number, got {v}")
    if args.lr_halve_at is not None and min(args.lr_halve_at) < 1:
        p.error(f"--lr-halve-at epochs must be >= 1, got {args.lr_halve_at}")
    for name in ("data", "val", "init_weights"):
        v = getattr(args, name)
        if v is not None and not Path(v).is_file():
            p.error(f"--{name.replace('_', '-')}: file not found: {v}")
    if args.backgrounds is not None and not Path(args.backgrounds).is_dir():
        p.error(f"--backgrounds: folder not found: {args.backgrounds}")


def _load_data(path: str, flag: str, p) -> EllipseData:
    try:
        return EllipseData.load(path)
    except Exception as e:  # np.load's zip, pickle and key errors name neither file nor flag
        p.error(f"{flag} {path}: not a training data file (EllipseData.save): {e!r}")


def main(argv=None) -> TrainResult:
    from jaxell.nn.toy import toy_object_data

    p = _parser()
    args = p.parse_args(argv)
    _check_args(args, p)
    cfg = TRAIN_PRESETS[args.preset]
    over = {
        k: getattr(args, k)
        for k in (
            "epochs",
            "batch_size",
            "lr",
            "lr_halve_at",
            "eval_every",
            "form",
            "masking",
            "seed",
            "select",
            "area_weight",
        )
        if getattr(args, k) is not None
    }
    if args.lr_halve_at is not None:
        over["lr_halve_at"] = tuple(args.lr_halve_at)
    if args.no_augment:
        over["augment"] = NO_AUGMENT
    model_over = {
        k: getattr(args, k)
        for k in ("head", "width", "depth", "input_size", "dtype")
        if getattr(args, k) is not None
    }
    try:
        if model_over:
            over["model"] = dataclasses.replace(cfg.model, **model_over)
        cfg = dataclasses.replace(cfg, **over)
    except ValueError as e:
        p.error(str(e))
    if args.toy:
        train_data = toy_object_data(np.random.default_rng(cfg.seed), args.toy)
        val_data = toy_object_data(np.random.default_rng(cfg.seed + 1000), 60)
    else:
        train_data = _load_data(args.data, "--data", p)
        val_data = None
    if args.val:
        val_data = _load_data(args.val, "--val", p)
    if args.no_resume and Path(args.out).exists():
        shutil.rmtree(args.out)
    t0 = time.perf_counter()
    try:
        res = train(
            train_data,
            val_data,
            cfg,
            args.out,
            init_weights=args.init_weights,
            backgrounds=Backgrounds(args.backgrounds) if args.backgrounds else None,
            progress=not args.no_progress,
        )
    except ValueError as e:  # bad data, or a checkpoint of another configuration in --out
        p.exit(2, f"{p.prog}: error: {e}\n")
    total = time.perf_counter() - t0
    # The epoch of the ``best`` checkpoint (``--select``): the last one marked best.
    best = next((m for m in reversed(res.metrics) if m.get("best")), None)
    summary = {"preset": args.preset, "select": cfg.select, "wall_s": total,
               "best_iou": res.best_iou}  # fmt: skip
    if best is not None:
        summary.update(best_epoch=best["epoch"], time_to_best_s=best["elapsed_s"])
        if "val_frac_iou_gt_0.8" in best:
            summary["best_frac_iou_gt_0_8"] = best["val_frac_iou_gt_0.8"]
    print(json.dumps(summary))
    return res


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    main()
