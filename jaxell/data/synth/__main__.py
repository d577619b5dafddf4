"""``python -m jaxell.data.synth --preset linemod|room --out DIR``: write a synthetic BOP dataset.

Deterministic for a seed and resumable: rerunning completes what is missing.
"""

from __future__ import annotations

import argparse

from jaxell.data.synth.dataset import generate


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
    p.add_argument("--images", type=int, default=200, help="images per scene (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="test", help="split folder name (default test)")
    p.add_argument("--scenes", type=int, default=1, help="room: number of rooms (default 1)")
    p.add_argument("--scale", type=float, default=1.0, help="resolution relative to 640x480")
    p.add_argument("--supersample", type=int, choices=[1, 2], default=1)
    p.add_argument("--no-noise", action="store_true", help="no sensor noise, blur or jitter")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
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
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from jaxell.cache import enable_compilation_cache

    enable_compilation_cache()  # compiled programs reused by the next run (jaxell.cache)
    raise SystemExit(main())
