"""``python -m jaxell.data.synth --preset linemod|room --out DIR``: write a synthetic BOP dataset.

Deterministic for a seed and resumable: rerunning completes what is missing.
"""

from __future__ import annotations

import argparse
import math

from jaxell.data.synth.dataset import generate


def _count(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return v


def _scale(text: str) -> float:
    v = float(text)
    # 640×480 × scale must stay an image (≥ 32 px wide) and fit in memory (≤ 8×: 5120×3840).
    if not (math.isfinite(v) and 0.05 <= v <= 8.0):
        raise argparse.ArgumentTypeError(f"must be in [0.05, 8] (× 640x480), got {text}")
    return v


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxell.data.synth", description=__doc__)
    p.add_argument("--preset", choices=["linemod", "room"], required=True)
    p.add_argument("--out", required=True, help="dataset folder (BOP layout)")
    p.add_argument(
        "--objects",
        nargs="+",
        help="linemod: target objects (names or obj_ids, default all 15); "
        "room: the small objects that may stand on the tables",
    )
    p.add_argument("--images", type=_count, default=200, help="images per scene (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="test", help="split folder name (default test)")
    p.add_argument("--scenes", type=_count, default=1, help="room: number of rooms (default 1)")
    p.add_argument("--scale", type=_scale, default=1.0, help="resolution relative to 640x480")
    p.add_argument("--supersample", type=int, choices=[1, 2], default=1)
    p.add_argument("--no-noise", action="store_true", help="no sensor noise, blur or jitter")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.scenes != 1 and a.preset != "room":
        p.error(
            f"--scenes is for the room preset (linemod has one scene per object), got {a.scenes}"
        )
    if not a.split or "/" in a.split or a.split in (".", ".."):
        p.error(f"--split must be a folder name, got {a.split!r}")
    try:
        out = generate(
            a.preset,
            a.out,
            objects=a.objects,
            images=a.images,
            seed=a.seed,
            split=a.split,
            n_scenes=a.scenes,
            scale=a.scale,
            supersample=a.supersample,
            noise=not a.no_noise,
            progress=not a.quiet,
        )
    except (KeyError, ValueError) as e:  # e.g. an unknown --objects name or id
        p.error(str(e).strip("'\""))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from jaxell.runtime import configure_cli

    configure_cli()  # one XLA device per core, compiled programs cached (jaxell.runtime)
    raise SystemExit(main())
