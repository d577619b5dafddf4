"""``python -m jaxell --version``: print the version of jaxell and of its numerical stack."""

import argparse
import importlib.metadata


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jaxell", description=__doc__)
    parser.add_argument("--version", action="store_true", help="print versions and exit")
    args = parser.parse_args(argv)
    if args.version or argv is None:
        import jax

        import jaxell

        print(f"jaxell {jaxell.__version__}")
        for dist in (
            "jax",
            "flax",
            "optax",
            "optimistix",
            "numpy",
            "opencv-python-headless",
            "pycolmap",
        ):
            try:
                print(f"  {dist} {importlib.metadata.version(dist)}")
            except importlib.metadata.PackageNotFoundError:
                print(f"  {dist} (not installed)")
        print(f"  devices: {', '.join(str(d) for d in jax.devices())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
