"""JAX's persistent compilation cache, on by default for jaxell's command-line programs.

On a 2-core CPU one of jaxell's XLA programs (the localisation kernel, a training step, a
network's forward) takes 5–20 s to compile, every time a new process first calls it; the
persistent cache writes each compiled program to disk, so that a second run of the same command
loads it instead (``python -m benchmarks.compile`` measures both). The command-line programs
(``python -m experiments.<name>``, ``jaxell``, ``python -m jaxell.nn.train``,
``python -m jaxell.data.synth``) call ``enable_compilation_cache()`` before their first
compilation, through ``jaxell.runtime.configure_cli``; the library itself, the
benchmarks (which report compile times) and the test suite do not (a library should not write
to a user's disk unasked; CI starts from an empty disk).

The folder is, in order: the ``path`` argument, ``$JAXELL_CACHE_DIR``, JAX's own
``$JAX_COMPILATION_CACHE_DIR``, ``$XDG_CACHE_HOME/jaxell/jax``, ``~/.cache/jaxell/jax``.
``JAXELL_CACHE_DIR=off`` (or ``0``, ``false``, ``none``, or empty) turns the cache off. The
folder is created readable by its owner only: JAX runs what it loads from there, so it must
not be writable by anyone else (JAX's own warning). Deleting it is always safe; JAX never
evicts entries on its own here, so it grows by a few MB per distinct program.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

__all__ = ["enable_compilation_cache", "default_cache_dir"]

_OFF = {"", "0", "off", "false", "none", "no"}

#: Programs that compile faster than this are not written (JAX's default is 1 s): the first
#: call of ``localize`` runs a handful of small programs besides its kernel (0.1–0.5 s each
#: here), and caching them too is what brings a warm first call under a few seconds.
MIN_COMPILE_SECONDS = 0.0


def default_cache_dir() -> Path | None:
    """The cache folder the environment asks for (see the module docstring); None: off."""
    for var in ("JAXELL_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR"):
        value = os.environ.get(var)
        if value is not None:
            return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxell" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on in ``path`` (default ``default_cache_dir()``)
    and return the folder, or None when the environment turns it off or the folder cannot be
    created (the program then runs as before, compiling every time).

    Call it before the first compilation of the process: JAX reads the setting once, at its
    first compilation.
    """
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
