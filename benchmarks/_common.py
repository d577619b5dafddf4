"""Helpers for the benchmarks: timing of jitted calls, tables, JSON output."""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import jax

from jaxell.io import write_json_atomic


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON to PATH")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="timed runs; the best is reported")
    return p


def best_time(fn: Callable[[], object], repeats: int = 5, min_time: float = 0.2) -> float:
    """Best wall time (s) of ``fn()`` over ``repeats`` runs, each looped to ≥ ``min_time``."""
    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            jax.block_until_ready(fn())
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_time:
                break
        best = min(best, dt / n)
    return best


def timed_compile(fn, *args) -> tuple[Callable, float]:
    """``jax.jit(fn)`` compiled for ``args``, and the compile time in seconds."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "load_average": os.getloadavg(),
    }


def load() -> str:
    """The load average, for a benchmark's header: ratios measured side by side hold under
    moderate load, absolute times do not."""
    one, five, _ = os.getloadavg()
    return f"load average {one:.1f} (1 min), {five:.1f} (5 min)"


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Markdown table; ``columns`` are (key, header, format)."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = [
        "| "
        + " | ".join(format(r[k], f) if r.get(k) is not None else "–" for k, _, f in columns)
        + " |"
        for r in rows
    ]
    return "\n".join([head, rule, *body])


def write_json(path: str | None, obj: dict) -> None:
    if path:
        write_json_atomic(path, obj)
        print(f"wrote {path}")
