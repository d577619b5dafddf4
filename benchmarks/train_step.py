"""Training speed of the ellipse regressor: jaxell (JAX/Flax NNX) against PyTorch, on this CPU.

    python -m benchmarks.train_step [--sizes 64 128 256] [--dtype bfloat16] [--torch-bf16]
                                    [--threads 2] [--json PATH]

One training step = forward, sampling loss (25×25 grid), backward and Adam, on the same
network (``jaxell.nn.model.EllipseRegressor`` and its PyTorch twin ``TorchRegressor`` below,
with the same weights: ``tests/nn/test_model.py`` checks that they compute the same outputs)
and the same batch. The two frameworks' steps are timed alternately in one process, so that
a load change on the shared machine hits both; the best of ``--repeats`` is reported.
Both use every core of the process's affinity mask (``--threads 1`` pins it to one core:
on a shared machine, a one-thread comparison is far less sensitive to other jobs, which hit
torch's OpenMP barriers much harder than XLA's thread pool).

jaxell runs its convolutions in bfloat16 by default (float32 parameters and accumulation, the
``im2col`` path of ``jaxell.nn.model``) and torch in float32, as the reference trains;
``--dtype float32`` and ``--torch-bf16`` (torch under bfloat16 autocast) give the like-for-like
comparisons.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from benchmarks._common import machine, parser, table, write_json
from jaxell.geometry import Ellipse
from jaxell.nn import model as nn_model
from jaxell.nn.losses import sampling_loss
from jaxell.nn.model import EllipseRegressor, ModelConfig, decode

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
                    layers += [nn.Conv2d(cin, c, 3, padding=1), nn.ReLU(inplace=True)]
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


def jaxell_step(cfg: ModelConfig, seed: int = 0):
    """``(model, step, state)``: a jitted jaxell training step and its initial state."""
    model = EllipseRegressor(cfg, seed=seed)
    model.train()
    graph, params, stats = nnx.split(model, nnx.Param, ...)
    tx = optax.adam(5e-5)

    def step(state, x, gt):
        def loss_fn(p, s):
            m = nnx.merge(graph, p, s, copy=True)
            out = m(x.astype(jnp.float32) / 255.0)
            return sampling_loss(decode(out, cfg), gt).mean(), nnx.split(m, nnx.Param, ...)[2]

        (loss, s2), g = jax.value_and_grad(loss_fn, has_aux=True)(state[0], state[1])
        upd, opt = tx.update(g, state[2], state[0])
        return (optax.apply_updates(state[0], upd), s2, opt), loss

    return model, jax.jit(step, donate_argnums=0), (params, stats, tx.init(params))


def measure(
    px: int,
    batch: int,
    depth: int,
    width: float,
    repeats: int,
    seed: int,
    dtype: str = "float32",
    conv: str = "auto",
    torch_bf16: bool = False,
) -> dict:
    """Best step time of each framework over ``repeats`` alternated steps (after a warm-up).

    ``dtype``/``conv``: jaxell's convolution precision and implementation (``ModelConfig``);
    ``torch_bf16``: the torch step under ``torch.autocast("cpu", torch.bfloat16)``.
    """
    import contextlib

    import torch

    cfg = ModelConfig(depth=depth, width=width, input_size=px, norm="batch", dtype=dtype,
                      conv=conv)  # fmt: skip
    model, step, state = jaxell_step(cfg, seed)
    net = torch_regressor(cfg)
    copy_weights(model, net)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=5e-5)
    x, c, a, t = _batch(px, batch, seed)
    jx = jnp.asarray(x)
    gt = Ellipse.create(c, a, t, dtype=jnp.float32)
    tx_ = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
    tc, ta, tt = (torch.from_numpy(np.asarray(v, np.float32)) for v in (c, a, t))

    def torch_step():
        opt.zero_grad(set_to_none=True)
        ctx = torch.autocast("cpu", torch.bfloat16) if torch_bf16 else contextlib.nullcontext()
        with ctx:
            out = net(tx_.float() / 255.0)
        loss = torch_sampling_loss(out.float(), tc, ta, tt)
        loss.backward()
        opt.step()
        return loss

    t0 = time.perf_counter()
    state, loss = step(state, jx, gt)
    jax.block_until_ready(loss)
    compile_s = time.perf_counter() - t0
    torch_step()
    tj, tt_ = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, loss = step(state, jx, gt)
        jax.block_until_ready(loss)
        tj.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        torch_step()
        tt_.append(time.perf_counter() - t0)
    j, tr = min(tj), min(tt_)
    return {
        "load1": os.getloadavg()[0],
        "px": px,
        "batch": batch,
        "jaxell_img_s": batch / j,
        "torch_img_s": batch / tr,
        "ratio": tr / j,
        "jaxell_step_s": j,
        "torch_step_s": tr,
        "jaxell_compile_s": compile_s,
    }


def main(argv=None) -> dict:
    import torch

    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    p.add_argument("--batch", type=int, nargs="+", help="batch per size (default 16, 8, 2)")
    p.add_argument("--depth", type=int, default=19)
    p.add_argument("--width", type=float, default=1.0)
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="bfloat16",
                   help="jaxell's convolution precision (bfloat16, float32 accumulation: the "
                        "fast CPU path)")  # fmt: skip
    p.add_argument("--conv", choices=("auto", "im2col", "xla"), default="auto")
    p.add_argument("--torch-bf16", action="store_true", help="torch under bfloat16 autocast")
    p.add_argument("--chunk-bytes", type=int,
                   help="bytes of one im2col chunk (jaxell.nn.model._CHUNK_BYTES)")  # fmt: skip
    p.add_argument("--threads", type=int, choices=(1, 2), default=2,
                   help="1: pin the process to one core and give torch one thread")  # fmt: skip
    p.set_defaults(repeats=3)
    args = p.parse_args(argv)
    if args.chunk_bytes is not None:
        if args.chunk_bytes < 1:
            p.error(f"--chunk-bytes must be positive, got {args.chunk_bytes}")
        nn_model._CHUNK_BYTES = args.chunk_bytes
    if args.threads == 1:
        # Before XLA's CPU client exists: its thread pool follows the affinity mask.
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    torch.set_num_threads(len(os.sched_getaffinity(0)))
    batches = args.batch or [DEFAULT_BATCH.get(s, 4) for s in args.sizes]
    rows = [
        measure(
            px,
            b,
            args.depth,
            args.width,
            args.repeats,
            args.seed,
            args.dtype,
            args.conv,
            args.torch_bf16,
        )  # fmt: skip
        for px, b in zip(args.sizes, batches, strict=True)
    ]
    torch_dtype = "bf16 autocast" if args.torch_bf16 else "f32"
    print(
        f"training step (forward, loss, backward, Adam), VGG-{args.depth} ×{args.width}, "
        f"jaxell {args.dtype} conv={args.conv} chunks={nn_model._CHUNK_BYTES} B, "
        f"torch {torch_dtype}; "
        f"{machine()['processor']}, {len(os.sched_getaffinity(0))} cores, "
        f"jax {jax.__version__}, "
        f"torch {torch.__version__}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    print(
        table(
            rows,
            [
                ("px", "px", "d"),
                ("batch", "batch", "d"),
                ("jaxell_img_s", "jaxell img/s", ".2f"),
                ("torch_img_s", "torch img/s", ".2f"),
                ("ratio", "jaxell / torch", ".2f"),
                ("jaxell_compile_s", "jaxell compile s", ".1f"),
                ("load1", "load avg (1 min)", ".1f"),
            ],
        )
    )
    out = {
        "depth": args.depth, "width": args.width, "jaxell_dtype": args.dtype, "conv": args.conv,
        "chunk_bytes": nn_model._CHUNK_BYTES, "torch_bf16": args.torch_bf16,
        "threads": args.threads, "machine": machine(),
        "sizes": rows,
    }  # fmt: skip
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
