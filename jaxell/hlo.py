"""Reading compiled XLA programs: the LAPACK calls they make, and which of them may overlap.

Why this exists: on XLA:CPU, ``jnp.linalg`` lowers to LAPACK custom calls, and a batched call
splits its batch over the intra-op thread pool and *waits* for the parts. When as many such calls
run at once as the pool has threads (two on a 2-core machine), every thread waits for work that
no thread is left to run, and the program hangs for ever (seen in this project's CI: a jitted
P2E with 115 LAPACK calls; run in a loop on 2 cores, it hung within 100 runs, 3 times in 3).
XLA runs the instructions of a computation concurrently whenever no data dependence orders
them, so the rule jaxell keeps is: *no two LAPACK calls of one program may be unordered*.
The pose solvers and RANSAC kernels make none (closed forms: ``det3``, ``inv3``, the P1E
eigenpair); ``reconstruct_ellipsoid`` chains its SVDs and eigendecompositions.
:func:`unordered_lapack_pairs` checks a program for the rule.

Usage::

    text = jax.jit(f).lower(*args).compile().as_text()
    assert not unordered_lapack_pairs(text)
"""

from __future__ import annotations

import re

__all__ = ["lapack_calls", "unordered_lapack_pairs"]

_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%([\w.\-]+)\s.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(.*)$")
_NAME = re.compile(r"%([\w.\-]+)")
_TARGET = re.compile(r'custom_call_target="([^"]+)"')


def _computations(text: str) -> dict[str, dict[str, str]]:
    """``{computation: {instruction: the rest of its line}}`` of an HLO module's text."""
    out: dict[str, dict[str, str]] = {}
    current = None
    for line in text.splitlines():
        m = _COMPUTATION.match(line)
        if m:
            current = out.setdefault(m.group(1), {})
            continue
        if line.strip() == "}":
            current = None
            continue
        m = _INSTRUCTION.match(line)
        if m and current is not None:
            current[m.group(1)] = m.group(2)
    return out


def _is_lapack(rest: str) -> bool:
    m = _TARGET.search(rest)
    return bool(m) and m.group(1).startswith("lapack_")


def lapack_calls(text: str) -> list[tuple[str, str, str]]:
    """``(computation, instruction, target)`` of every LAPACK custom call in HLO ``text``.

    ``text``: a compiled program's ``as_text()`` (``jax.jit(f).lower(*a).compile()``).
    """
    return [
        (comp, name, _TARGET.search(rest).group(1))
        for comp, instrs in _computations(text).items()
        for name, rest in instrs.items()
        if _is_lapack(rest)
    ]


def _ancestors(n: str, operands: dict[str, set[str]], memo: dict[str, set[str]]) -> set[str]:
    """Every instruction that ``n`` depends on (iterative: programs are thousands deep)."""
    if n not in memo:
        seen, stack = set(), [n]
        while stack:
            for o in operands[stack.pop()]:
                if o not in seen:
                    seen.add(o)
                    if o in memo:
                        seen |= memo[o]
                    else:
                        stack.append(o)
        memo[n] = seen
    return memo[n]


def unordered_lapack_pairs(text: str) -> list[tuple[str, str]]:
    """Pairs of LAPACK calls of one computation that no data dependence orders.

    Each such pair may run at once on XLA:CPU (see the module docstring). An instruction's
    operands are the ``%names`` on its line that name instructions of the same computation
    (``control-predecessors`` included); fused and called computations are separate scopes.
    """
    pairs = []
    for instrs in _computations(text).values():
        lapack = [n for n, rest in instrs.items() if _is_lapack(rest)]
        if len(lapack) < 2:
            continue
        operands = {
            n: {o for o in _NAME.findall(rest) if o in instrs and o != n}
            for n, rest in instrs.items()
        }
        memo: dict[str, set[str]] = {}
        for i, a in enumerate(lapack):
            for b in lapack[i + 1 :]:
                if a not in _ancestors(b, operands, memo) and b not in _ancestors(
                    a, operands, memo
                ):
                    pairs.append((a, b))
    return pairs
