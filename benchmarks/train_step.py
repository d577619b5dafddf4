"""Training speed of the ellipse regressor: jaxell (JAX/Flax NNX) against PyTorch, on this CPU.

    python -m benchmarks.train_step [--sizes 64 128 256] [--precisions float32 bfloat16]
                                    [--threads 2] [--devices N] [--json PATH]

One training step = forward, sampling loss (25×25 grid), backward and Adam, on the same
network (``jaxell.nn.model.EllipseRegressor`` and its PyTorch twin ``TorchRegressor`` below,
with the same weights: ``tests/nn/test_model.py`` checks that they compute the same outputs)
and the same batch. The two frameworks' steps are timed alternately in one process, so that
a load change on the shared machine hits both; the best of ``--repeats`` rounds of
``--steps`` consecutive steps is reported (one step by default; ten measure the sustained
rate a training run sees, where the best single step of a noisy machine can be a lucky one).
Both use every core of the process's affinity mask (``--threads 1`` pins it to one core:
on a shared machine, a one-thread comparison is far less sensitive to other jobs, which hit
torch's OpenMP barriers much harder than XLA's thread pool): torch with one thread per core,
jaxell as its command-line programs train (``jaxell.runtime``), data-parallel over one CPU
device per core (``--devices N`` to choose; 1 is XLA's default of one device with a thread per
core). Same global batch, same batch-norm statistics, same arithmetic either way.

The headline is like for like: jaxell float32 against torch float32, and jaxell bfloat16
(float32 parameters and accumulation, the ``im2col`` path of ``jaxell.nn.model``) against
torch under ``torch.autocast("cpu", torch.bfloat16)``; torch runs eagerly, as its users run
it, in the faster of its two memory formats (NCHW and ``channels_last``, both measured). The
goal is jaxell ≥ 1.0× torch in each precision. jaxell bfloat16 against torch float32 (the
reference trains in float32) is printed as a labelled extra. The bfloat16 ratios depend on the
CPU's matrix units (AMX); the header names them.

``--json`` rows: ``ratio_f32``, ``ratio_bf16``, ``ratio_mixed`` (jaxell / torch images per
second), the images per second of every step and torch's layouts; the keys of earlier versions
(``jaxell_img_s``, ``torch_img_s``, ``ratio``, ...) now hold the float32 comparison.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from benchmarks._common import machine, parser, table, write_json
from jaxell.geometry import Ellipse
from jaxell.nn import model as nn_model
from jaxell.nn.losses import sampling_loss
from jaxell.nn.model import EllipseRegressor, ModelConfig, decode
from jaxell.nn.parallel import data_devices, data_parallel, sum_across_devices
from jaxell.runtime import cpu_device_per_core, usable_cores

DEFAULT_BATCH = {64: 16, 128: 8, 256: 2}


def torch_regressor(cfg: ModelConfig):
    """The same network in PyTorch (NCHW), built from ``cfg``; weights from ``copy_weights``."""
    import torch
    from torch import nn

    class Dense(nn.Module):
        def __init__(self, cin, cout, norm):
            super().__init__()
            self.linear = nn.Linear(cin, cout)
            self.norm = {"batch": nn.BatchNorm1d(cout), "layer": nn.LayerNorm(cout)}.get(
                norm, nn.Identity()
            )

        def forward(self, x):
            return torch.relu(self.norm(self.linear(x)))

    class TorchRegressor(nn.Module):
        def __init__(self):
            super().__init__()
            layers, cin = [], 3
            for c in cfg.channels:
                if c == "M":
                    layers.append(nn.MaxPool2d(2))
                else:
                    layers.append(nn.Conv2d(cin, c, 3, padding=1))
                    if cfg.conv_norm == "batch":  # torchvision's vgg*_bn: conv, BN, ReLU
                        layers.append(nn.BatchNorm2d(c))
                    layers.append(nn.ReLU(inplace=True))
                    cin = c
            self.features = nn.Sequential(*layers)
            self.pool = nn.AdaptiveAvgPool2d(2)
            self.mlp = nn.Sequential(
                Dense(4 * cin, 256, cfg.norm), Dense(256, 256, cfg.norm), Dense(256, 64, cfg.norm)
            )
            k = 1 if cfg.head == "sampling" else 2 * cfg.bins
            self.shape_head = nn.Sequential(nn.Linear(64, 32), nn.ReLU(), nn.Linear(32, 4))
            self.angle_head = nn.Sequential(nn.Linear(64, 32), nn.ReLU(), nn.Linear(32, k))

        def forward(self, x):
            h = self.mlp(torch.flatten(self.pool(self.features(x)), 1))
            shape = torch.sigmoid(self.shape_head(h))
            angle = self.angle_head(h)
            if cfg.head == "sampling":
                return torch.cat([shape, torch.tanh(angle)], 1)
            k = cfg.bins
            return torch.cat([shape, angle[:, :k], torch.tanh(angle[:, k:])], 1)

    return TorchRegressor()


def copy_weights(model: EllipseRegressor, net) -> None:
    """Copy every parameter (and batch-norm statistic) of ``model`` into the torch twin."""
    import torch

    t = lambda a: torch.from_numpy(np.array(a, np.float32))
    convs = [m for m in net.features if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        for c, tc in zip(model.convs, convs, strict=True):
            tc.weight.copy_(t(np.transpose(np.asarray(c.kernel[...]), (3, 2, 0, 1))))
            tc.bias.copy_(t(c.bias[...]))
        bns = [m for m in net.features if isinstance(m, torch.nn.BatchNorm2d)]
        for n, tn in zip(model.conv_norms, bns, strict=True):
            tn.weight.copy_(t(n.scale[...]))
            tn.bias.copy_(t(n.bias[...]))
            tn.running_mean.copy_(t(n.mean[...]))
            tn.running_var.copy_(t(n.var[...]))
        lin = lambda src, dst: (
            dst.weight.copy_(t(src.kernel[...]).T),
            dst.bias.copy_(t(src.bias[...])),
        )
        for d, td in zip(model.mlp, net.mlp, strict=True):
            lin(d.linear, td.linear)
            if d.norm is not None:
                td.norm.weight.copy_(t(d.norm.scale[...]))
                td.norm.bias.copy_(t(d.norm.bias[...]))
                if hasattr(td.norm, "running_mean"):
                    td.norm.running_mean.copy_(t(d.norm.mean[...]))
                    td.norm.running_var.copy_(t(d.norm.var[...]))
        for src, dst in ((model.shape_head, net.shape_head), (model.angle_head, net.angle_head)):
            lin(src[0], dst[0])
            lin(src[1], dst[2])


def torch_sampling_loss(out, gt_center, gt_axes, gt_angle):
    """The sampling loss (form "ab") in torch, as jaxell's: same grid, same angle decoding."""
    import torch

    g = torch.linspace(-0.2, 1.2, 25)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    grid = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)

    def phi(c, ax, ang):
        d = grid[None] - c[:, None]
        cs, sn = torch.cos(ang)[:, None], torch.sin(ang)[:, None]
        u = d[..., 0] * cs + d[..., 1] * sn
        v = -d[..., 0] * sn + d[..., 1] * cs
        return ax[:, 0:1] * u * u + ax[:, 1:2] * v * v

    s = out[:, 4]
    ang = torch.atan2(s, torch.sqrt(torch.clamp(1 - s * s, min=1e-12)))
    diff = phi(out[:, 0:2], out[:, 2:4], ang) - phi(gt_center, gt_axes, gt_angle)
    return (diff * diff).sum(-1).mean()


def _batch(px: int, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    x = rng.integers(0, 256, (batch, px, px, 3), dtype=np.uint8)
    c = rng.uniform(0.3, 0.7, (batch, 2))
    a = rng.uniform(0.1, 0.4, (batch, 2))
    t = rng.uniform(-1.5, 1.5, batch)
    return x, c, a, t


def jaxell_step(cfg: ModelConfig, seed: int = 0, mesh: Mesh | None = None):
    """``(model, step, state)``: jaxell's training step, data-parallel over ``mesh`` (default:
    the first device) as ``jaxell.nn.train.Trainer``'s is (``jaxell.nn.parallel``), and its
    initial state (on the default device; ``measure`` replicates it over its devices)."""
    model = EllipseRegressor(cfg, seed=seed)
    model.train()
    graph, params, stats = nnx.split(model, nnx.Param, ...)
    tx = optax.adam(5e-5)
    mesh = Mesh(np.array(jax.devices()[:1]), ("data",)) if mesh is None else mesh

    def step(state, x, gt):
        # One device's shard: the loss summed over its images, totalled over the devices
        # with the gradients (the mean over the whole batch, as torch's).
        n = x.shape[0] * data_devices()

        def loss_fn(p, s):
            m = nnx.merge(graph, p, s, copy=True)
            out = m(x.astype(jnp.float32) / 255.0)
            return sampling_loss(decode(out, cfg), gt).sum(), nnx.split(m, nnx.Param, ...)[2]

        (loss, s2), g = jax.value_and_grad(loss_fn, has_aux=True)(state[0], state[1])
        g, loss = sum_across_devices((g, loss))
        g = jax.tree.map(lambda v: v / n, g)
        upd, opt = tx.update(g, state[2], state[0])
        return (optax.apply_updates(state[0], upd), s2, opt), loss / n

    return model, data_parallel(step, mesh), (params, stats, tx.init(params))


def matrix_features() -> str:
    """The CPU's matrix and bfloat16 features from ``/proc/cpuinfo`` (AMX or not): the
    bfloat16 ratios depend on them (one machine without AMX ran jaxell's bfloat16 step at
    0.57–0.61× torch float32, one with AMX at 1.3×)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), [])
    except OSError:
        return "CPU flags unknown"
    want = ("amx_bf16", "amx_tile", "amx_int8", "amx_fp16", "avx512_bf16", "avx512_fp16",
            "avx512f", "avx_vnni")  # fmt: skip
    have = [f for f in want if f in flags]
    amx = "AMX" if "amx_bf16" in flags else "no AMX"
    return f"{amx} ({', '.join(have) or 'none of ' + ', '.join(want)})"


def _torch_step(net, opt, x, gt, bf16: bool, channels_last: bool):
    """One eager torch training step as a user writes it (autocast for bfloat16)."""
    import contextlib

    import torch

    tc, ta, tt = gt
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    net.to(memory_format=fmt)
    x = x.contiguous(memory_format=fmt)

    def step():
        opt.zero_grad(set_to_none=True)
        ctx = torch.autocast("cpu", torch.bfloat16) if bf16 else contextlib.nullcontext()
        with ctx:
            out = net(x.float() / 255.0)
        loss = torch_sampling_loss(out.float(), tc, ta, tt)
        loss.backward()
        opt.step()
        return loss

    return step


def _rounds(fns: dict, repeats: int, steps: int = 1, sync: dict | None = None) -> dict:
    """Wall time per step of each step function in each of ``repeats`` rounds of ``steps``
    consecutive steps, alternated within each round (a load change on the shared machine hits
    them all), after one warm-up each: ``{name: [seconds per step, one per round]}``. More than
    one step per round measures the sustained rate a training run sees, where the best single
    step can be a lucky one. ``sync[k]()``, if given, ends each of ``k``'s rounds inside the
    timing (waits for work still queued)."""
    sync = sync or {}
    for k, f in fns.items():
        f()
        sync.get(k, lambda: None)()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            for _ in range(steps):
                f()
            sync.get(k, lambda: None)()
            times[k].append((time.perf_counter() - t0) / steps)
    return times


def _paired(num: list, den: list) -> tuple:
    """Median and 10–90 % range over the rounds of ``num[i] / den[i]`` (times of one round:
    the comparison a load change during the run moves least)."""
    r = np.sort(np.asarray(num) / np.asarray(den))
    return float(np.median(r)), float(np.quantile(r, 0.1)), float(np.quantile(r, 0.9))


def measure(
    px: int,
    batch: int,
    depth: int,
    width: float,
    repeats: int,
    seed: int,
    precisions=("float32", "bfloat16"),
    conv: str = "auto",
    conv_norm: str = "none",
    devices: int = 1,
    steps: int = 1,
    compare_conv: tuple = (),
) -> dict:
    """Step times of jaxell and torch at one size, for each precision in ``precisions``.

    jaxell: ``ModelConfig(dtype=..., conv=conv)`` (bfloat16: float32 parameters and
    accumulation), data-parallel over the first ``devices`` CPU devices as
    ``jaxell.nn.train.Trainer`` runs it (the batch sharded, the state replicated). torch: eager,
    float32, or bfloat16 under ``torch.autocast``, each in both
    memory formats (NCHW and ``channels_last``), the faster one reported as torch's time (a
    user picks the faster). Every step function is timed in the same alternated rounds.
    ``compare_conv``: jaxell's float32 step is also timed with each of these ``conv``
    implementations, in the same rounds.
    """
    import torch

    x, c, a, t = _batch(px, batch, seed)
    mesh = Mesh(np.array(jax.devices()[:devices]), ("data",))
    replicated = NamedSharding(mesh, PartitionSpec())
    sharded = NamedSharding(mesh, PartitionSpec("data"))
    jx = jax.device_put(x, sharded)
    gt = jax.device_put(Ellipse.create(c, a, t, dtype=jnp.float32), sharded)
    tx_ = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
    tgt = tuple(torch.from_numpy(np.asarray(v, np.float32)) for v in (c, a, t))
    fns, syncs, compile_s = {}, {}, {}
    jobs = [(p_, conv, f"jaxell {p_}") for p_ in precisions]
    jobs += [("float32", c, f"jaxell float32 conv={c}") for c in compare_conv]
    for prec, conv_, name in jobs:
        cfg = ModelConfig(depth=depth, width=width, input_size=px, norm="batch", dtype=prec,
                          conv=conv_, conv_norm=conv_norm)  # fmt: skip
        model, step, state = jaxell_step(cfg, seed, mesh)
        box = {"state": jax.device_put(state, replicated)}

        def jstep(step=step, box=box):
            # As jaxell.nn.train runs its steps: each dispatched before the previous step's
            # loss is read (the host's work overlaps the device's), under the data mesh (the
            # native convolution per device).
            with jax.set_mesh(mesh):
                box["state"], loss = step(box["state"], jx, gt)
            previous, box["pending"] = box.get("pending"), loss
            if previous is not None:
                jax.block_until_ready(previous)

        def jsync(box=box):
            if box.get("pending") is not None:
                jax.block_until_ready(box.pop("pending"))

        for layout in ("nchw", "channels_last") if name == f"jaxell {prec}" else ():  # once
            net = torch_regressor(cfg)
            copy_weights(model, net)  # before jaxell's first step, which donates its state
            net.train()
            opt = torch.optim.Adam(net.parameters(), lr=5e-5)
            bf16, cl = prec == "bfloat16", layout == "channels_last"
            fns[f"torch {prec} {layout}"] = _torch_step(net, opt, tx_, tgt, bf16, cl)
        t0 = time.perf_counter()
        jstep()
        jsync()
        compile_s[name] = time.perf_counter() - t0
        fns[name] = jstep
        syncs[name] = jsync
    times = _rounds(fns, repeats, steps, syncs)
    best = {k: min(v) for k, v in times.items()}
    row = {"load1": os.getloadavg()[0], "px": px, "batch": batch}
    for prec in precisions:
        short = {"float32": "f32", "bfloat16": "bf16"}[prec]
        layouts = {k.split()[-1]: v for k, v in best.items() if k.startswith(f"torch {prec} ")}
        layout = min(layouts, key=layouts.get)
        j, tr = best[f"jaxell {prec}"], layouts[layout]
        med, lo, hi = _paired(times[f"torch {prec} {layout}"], times[f"jaxell {prec}"])
        row.update({
            f"ratio_{short}_median": med, f"ratio_{short}_p10": lo, f"ratio_{short}_p90": hi,
            f"ratio_{short}_rounds": f"{med:.2f} [{lo:.2f}, {hi:.2f}]",
        })  # fmt: skip
        row.update({
            f"jaxell_{short}_img_s": batch / j,
            f"torch_{short}_img_s": batch / tr,
            f"torch_{short}_layout": layout,
            f"torch_{short}_nchw_img_s": batch / layouts["nchw"],
            f"torch_{short}_channels_last_img_s": batch / layouts["channels_last"],
            f"ratio_{short}": tr / j,
            f"jaxell_{short}_compile_s": compile_s[f"jaxell {prec}"],
        })  # fmt: skip
    row["conv_compare"] = {}
    for c in compare_conv:
        k = f"jaxell float32 conv={c}"
        med, lo, hi = _paired(times[k], times["jaxell float32"])
        row["conv_compare"][c] = {
            "img_s": batch / best[k], "compile_s": compile_s[k],
            "speed_vs_headline_median": med, "speed_vs_headline_p10": lo,
            "speed_vs_headline_p90": hi, "wins_of_headline": int(sum(
                a > b for a, b in zip(times[k], times["jaxell float32"], strict=True))),
            "rounds": len(times[k]),
        }  # fmt: skip
    if "jaxell_bf16_img_s" in row and "torch_f32_img_s" in row:
        # The mixed comparison the previous headline made, kept as a labelled extra.
        row["ratio_mixed"] = row["jaxell_bf16_img_s"] / row["torch_f32_img_s"]
    # Keys of earlier versions of this benchmark, now the float32 comparison.
    if "ratio_f32" in row:
        row.update({
            "jaxell_img_s": row["jaxell_f32_img_s"], "torch_img_s": row["torch_f32_img_s"],
            "ratio": row["ratio_f32"], "jaxell_step_s": batch / row["jaxell_f32_img_s"],
            "torch_step_s": batch / row["torch_f32_img_s"],
            "jaxell_compile_s": row["jaxell_f32_compile_s"],
        })  # fmt: skip
    return row


def main(argv=None) -> dict:
    import torch

    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    p.add_argument("--batch", type=int, nargs="+", help="batch per size (default 16, 8, 2)")
    p.add_argument("--depth", type=int, default=19)
    p.add_argument("--width", type=float, default=1.0)
    p.add_argument("--precisions", nargs="+", choices=("float32", "bfloat16"),
                   default=["float32", "bfloat16"])  # fmt: skip
    p.add_argument("--conv", choices=nn_model.CONV_IMPLS, default="auto")
    p.add_argument("--compare-conv", nargs="+", choices=nn_model.CONV_IMPLS, default=[],
                   help="also time jaxell's float32 step with these conv implementations, in "
                        "the same rounds (paired per round)")  # fmt: skip
    p.add_argument("--chunk-bytes", type=int,
                   help="bytes of one im2col chunk (jaxell.nn.model._CHUNK_BYTES)")  # fmt: skip
    p.add_argument("--conv-norm", choices=("none", "batch"), default="none",
                   help="batch-norm after every convolution (the cpu preset has it)")  # fmt: skip
    p.add_argument("--threads", type=int, choices=(1, 2), default=2,
                   help="1: pin the process to one core and give torch one thread")  # fmt: skip
    p.add_argument("--devices", type=int,
                   help="CPU devices jaxell's step is data-parallel over (default: one per "
                        "core, as jaxell's command-line programs run, jaxell.runtime)")  # fmt: skip
    p.add_argument("--steps", type=int, default=1,
                   help="consecutive steps per timed round (the best round is kept)")  # fmt: skip
    p.set_defaults(repeats=3)
    args = p.parse_args(argv)
    if args.compare_conv and "float32" not in args.precisions:
        p.error("--compare-conv compares float32 steps: add float32 to --precisions")
    if args.conv in args.compare_conv:
        p.error(f"--compare-conv {args.conv} is --conv itself")
    if args.steps < 1:
        p.error(f"--steps must be ≥ 1, got {args.steps}")
    if args.chunk_bytes is not None:
        if args.chunk_bytes < 1:
            p.error(f"--chunk-bytes must be positive, got {args.chunk_bytes}")
        nn_model._CHUNK_BYTES = args.chunk_bytes
    if args.threads == 1:
        # Before XLA's CPU client exists: its thread pool follows the affinity mask.
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    torch.set_num_threads(len(os.sched_getaffinity(0)))
    devices = usable_cores() if args.devices is None else args.devices
    if devices < 1:
        p.error(f"--devices must be ≥ 1, got {devices}")
    batches = args.batch or [DEFAULT_BATCH.get(s, 4) for s in args.sizes]
    for b in batches:
        if b % devices:
            p.error(f"every batch must be a multiple of --devices {devices}, got {b}")
    if cpu_device_per_core(devices) is None:  # the user's XLA_FLAGS set the count
        devices = min(devices, len(jax.devices()))
    common = (args.depth, args.width, args.repeats, args.seed, args.precisions, args.conv)
    rows = [
        measure(
            px,
            b,
            *common,
            conv_norm=args.conv_norm,
            devices=devices,
            steps=args.steps,
            compare_conv=tuple(args.compare_conv),
        )  # fmt: skip
        for px, b in zip(args.sizes, batches, strict=True)
    ]
    print(
        f"training step (forward, loss, backward, Adam), VGG-{args.depth} ×{args.width}, "
        f"conv batch-norm {args.conv_norm}, jaxell conv={args.conv} "
        f"chunks={nn_model._CHUNK_BYTES} B on {devices} CPU device(s), best of {args.repeats} "
        f"rounds of {args.steps} step(s), torch eager (the faster of "
        f"NCHW and channels_last); {machine()['processor']}, {len(os.sched_getaffinity(0))} "
        f"cores, {matrix_features()}; jax {jax.__version__}, torch {torch.__version__}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    cols = [("px", "px", "d"), ("batch", "batch", "d")]
    for prec, short in (("float32", "f32"), ("bfloat16", "bf16")):
        if prec in args.precisions:
            cols += [
                (f"jaxell_{short}_img_s", f"jaxell {short} img/s", ".2f"),
                (f"torch_{short}_img_s", f"torch {short} img/s", ".2f"),
                (f"torch_{short}_layout", f"torch {short} layout", "s"),
                (f"ratio_{short}", f"jaxell / torch, {short}", ".2f"),
                (f"ratio_{short}_rounds", f"{short}: median of rounds [10–90 %]", "s"),
            ]
    print("like for like (the headline; goal ≥ 1.0):")
    print(table(rows, cols + [("load1", "load avg (1 min)", ".1f")]))
    if "ratio_mixed" in rows[0]:
        print("extra, mixed precisions (jaxell bfloat16 against torch float32, as the reference "
              "trains; not a like-for-like comparison):")  # fmt: skip
        print(table(rows, cols[:2] + [("ratio_mixed", "jaxell bf16 / torch f32", ".2f")]))
    if args.compare_conv and "float32" in args.precisions:
        print(f"jaxell float32 with other conv implementations, the same rounds (speed: the "
              f"other's time per step / conv={args.conv}'s, per round):")  # fmt: skip
        crow = [
            {"px": r["px"], "batch": r["batch"], "conv": c, "img_s": v["img_s"],
             "speed": f"{v['speed_vs_headline_median']:.2f} [{v['speed_vs_headline_p10']:.2f}"
                      f", {v['speed_vs_headline_p90']:.2f}]",
             "wins": f"{v['wins_of_headline']}/{v['rounds']}"}
            for r in rows for c, v in r["conv_compare"].items()
        ]  # fmt: skip
        print(table(crow, [
            ("px", "px", "d"), ("batch", "batch", "d"), ("conv", "conv", "s"),
            ("img_s", "jaxell f32 img/s", ".2f"),
            ("speed", f"conv={args.conv} speed-up, median of rounds [10–90 %]", "s"),
            ("wins", f"rounds conv={args.conv} faster", "s"),
        ]))  # fmt: skip
    comp = [(f"jaxell_{s}_compile_s", f"jaxell {s} compile s", ".1f") for p_, s in
            (("float32", "f32"), ("bfloat16", "bf16")) if p_ in args.precisions]  # fmt: skip
    print(table(rows, cols[:1] + comp))
    out = {
        "depth": args.depth, "width": args.width, "precisions": args.precisions,
        "conv": args.conv, "compare_conv": args.compare_conv, "conv_norm": args.conv_norm,
        "devices": devices, "steps": args.steps,
        "chunk_bytes": nn_model._CHUNK_BYTES, "threads": args.threads,
        "matrix_features": matrix_features(), "machine": machine(), "sizes": rows,
    }  # fmt: skip
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
