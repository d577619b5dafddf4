"""The architecture on paper holds in the code: the public API, the names the docs cite, the
layering of DESIGN.md, no private name imported across packages, no import cycle, py.typed."""

import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("jaxell", "experiments", "benchmarks")
#: ``jaxell.a.b`` as docs and docstrings cite it.
CITED = re.compile(r"(?<![\w/.])jaxell(?:\.[A-Za-z_]\w*)+")


def _modules():
    """``{module name: (path, ast)}`` of every Python file under ``SOURCES``."""
    out = {}
    for top in SOURCES:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = (path, ast.parse(path.read_text(), str(path)))
    return out


MODULES = _modules()


def _is_module(name: str) -> bool:
    return name in MODULES


def _imports(name: str, tree: ast.AST):
    """``(imported module, imported name or None, line)`` of every import of a module, at any
    depth (function-local imports included: they are imports too)."""
    package = (
        name
        if (ROOT / Path(*name.split(".")) / "__init__.py").is_file()
        else name.rpartition(".")[0]
    )
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for a in node.names:
                yield base, a.name, node.lineno


def _resolve(cited: str):
    """The object a dotted ``jaxell.…`` name refers to (``ImportError``/``AttributeError``): the
    longest prefix that is a module of this tree, then attributes (an editable install
    elsewhere may hold modules this tree does not: they do not count)."""
    parts = cited.split(".")
    k = max(k for k in range(1, len(parts) + 1) if ".".join(parts[:k]) in MODULES or k == 1)
    obj = importlib.import_module(".".join(parts[:k]))
    for p in parts[k:]:
        obj = getattr(obj, p)
        file = getattr(obj, "__file__", None)
        if file is not None and not Path(file).resolve().is_relative_to(ROOT):
            raise ImportError(f"{cited} is not in this tree")
    return obj


def test_the_public_api_resolves():
    import jaxell
    import jaxell.pipeline

    for mod in (jaxell, jaxell.pipeline):
        missing = [n for n in mod.__all__ if not hasattr(mod, n)]
        assert not missing, (mod.__name__, missing)
    # The names the issue and the docs promise, where a user looks for them.
    from jaxell import Detections, load_detections, localize  # noqa: F401
    from jaxell.pose import Localization, LocalizeConfig, localize_batch  # noqa: F401

    assert jaxell.localize is jaxell.pose.localize is jaxell.pose.ransac.localize


def test_every_name_the_docs_cite_exists():
    texts = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    texts += [p for p, _ in MODULES.values()]
    bad = {}
    for path in texts:
        for cited in set(CITED.findall(path.read_text())):
            cited = cited.rstrip(".")
            try:
                _resolve(cited)
            except (ImportError, AttributeError):
                bad.setdefault(cited, []).append(str(path.relative_to(ROOT)))
    assert not bad, bad


def test_the_docs_cite_no_private_name():
    texts = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    private = {
        (str(p.relative_to(ROOT)), c)
        for p in texts
        for c in CITED.findall(p.read_text())
        if any(p.startswith("_") and not p.endswith("__") for p in c.split("."))
    }
    assert not private, private


def test_no_private_name_is_imported_across_packages():
    """``from a.b import _x`` (or ``from a._b import y``) only from inside package ``a.b``
    (resp. ``a``): a private name is its package's business."""
    bad = []
    for name, (path, tree) in MODULES.items():
        for module, imported, line in _imports(name, tree):
            parts = module.split(".") + ([imported] if imported else [])
            for i, part in enumerate(parts):
                if part.startswith("_") and not part.startswith("__"):
                    owner = ".".join(parts[:i])
                    if not (name == owner or name.startswith(owner + ".")):
                        bad.append(f"{path.relative_to(ROOT)}:{line} imports {'.'.join(parts)}")
                    break
    assert not bad, "\n".join(bad)


def _graph():
    """Module → the jaxell modules it imports (a name imported from a package counts as an
    import of the package's ``__init__`` unless the name is a submodule)."""
    graph = {}
    for name, (_, tree) in MODULES.items():
        if not name.startswith("jaxell"):
            continue
        deps = set()
        for module, imported, _ in _imports(name, tree):
            if not module.startswith("jaxell"):
                continue
            target = (
                f"{module}.{imported}"
                if imported and _is_module(f"{module}.{imported}")
                else module
            )
            if target != name and _is_module(target):
                deps.add(target)
        graph[name] = deps
    return graph


def test_no_import_cycle():
    graph = _graph()
    state, stack, cycles = {}, [], []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            # A package's __init__ imports its submodules; a submodule importing one of its
            # siblings through the package is the usual re-export, not a cycle of concern.
            if m.startswith(n + ".") or n.startswith(m + "."):
                continue
            if state.get(m) == "open":
                cycles.append(stack[stack.index(m) :] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, cycles


@pytest.mark.parametrize(
    "layer, forbidden",
    [
        ("jaxell.geometry", ("jaxell.data", "jaxell.nn", "jaxell.pose", "jaxell.pipeline",
                             "jaxell.detections", "jaxell.metrics", "jaxell.viz")),
        ("jaxell.pose", ("jaxell.nn", "jaxell.pipeline")),
        ("jaxell.nn", ("jaxell.pose", "jaxell.pipeline")),
        ("jaxell.data", ("jaxell.nn", "jaxell.pose", "jaxell.pipeline")),
        ("jaxell.metrics", ("jaxell.pipeline",)),
        ("jaxell.viz", ("jaxell.pipeline",)),
    ],
)  # fmt: skip
def test_the_layers_of_design_md(layer, forbidden):
    """DESIGN.md: geometry imports nothing else of jaxell; nothing below the pipeline imports
    it; the pose solvers take the SceneModel container but no other part of ``data``."""
    graph = _graph()
    bad = [
        (n, m)
        for n, deps in graph.items()
        if n == layer or n.startswith(layer + ".")
        for m in deps
        if any(m == f or m.startswith(f + ".") for f in forbidden)
    ]
    assert not bad, bad
    if layer == "jaxell.pose":
        data = {m for n, deps in graph.items() if n.startswith("jaxell.pose") for m in deps}
        assert {m for m in data if m.startswith("jaxell.data")} <= {"jaxell.data.scene"}


def test_experiments_and_benchmarks_import_jaxell_public_names_only():
    bad = []
    for name, (path, tree) in MODULES.items():
        if name.startswith("jaxell"):
            continue
        for module, imported, line in _imports(name, tree):
            if module.startswith("jaxell") and imported and imported.startswith("_"):
                bad.append(f"{path.relative_to(ROOT)}:{line} {module}.{imported}")
    assert not bad, bad
    assert not any(
        m.startswith("experiments") for n in MODULES if n.startswith("jaxell")
        for m, _, _ in _imports(n, MODULES[n][1])
    )  # fmt: skip


def test_py_typed_ships():
    assert (ROOT / "jaxell" / "py.typed").is_file()
    assert '"py.typed"' in (ROOT / "pyproject.toml").read_text()
