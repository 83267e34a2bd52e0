"""The package's layering rules (docs/layout.md): no import cycles, and every import points to a lower layer.

Imports are read from the source (``ast``): top-level ones, lazy ones inside functions and annotations under
``if TYPE_CHECKING:`` alike. A *unit* is a top-level module or package of ``sfm_jax`` (a package with all
its files and subpackages); the modules of one unit may import each other, the units of a layer may not.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "sfm_jax"

LAYERS = [
    ["_program_cache"],  # compiled programs kept across processes (used by runtime)
    ["_version", "_results", "_numeric", "_checks", "runtime"],
    ["_format", "rotations", "lucas_kanade"],
    ["camera", "intrinsics", "solve"],  # solve: the Levenberg-Marquardt engine
    ["reconstruction", "tracks"],
    ["gauge", "synthetic", "lowrank"],
    ["factorization", "evaluation", "sensitivity"],
    ["uniqueness"],
    ["bundle"],
    ["io"],
    ["tracking"],
    ["refinement", "flow"],
    ["robust", "calibration"],
    ["studies", "data"],
    ["plotting"],
    ["images_to_cameras"],
    ["cli"],
    ["sfm_jax", "__main__"],
]
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def _module(path: Path) -> str:
    """``sfm_jax/io/_bal.py`` -> ``sfm_jax.io._bal``; a package's ``__init__.py`` is the package."""
    return ".".join(path.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__")


FILES = sorted(ROOT.rglob("*.py"))
MODULES = {_module(p): p for p in FILES}


def _unit(module: str) -> str:
    """``sfm_jax.io._bal`` -> ``io``; the package ``sfm_jax`` itself is the unit ``sfm_jax``."""
    parts = module.split(".")
    return "sfm_jax" if len(parts) == 1 else parts[1]


def _imports(path: Path):
    """``(line, module)`` of every import of a module of ``sfm_jax`` in the file."""
    package = list(path.relative_to(ROOT.parent).parts[:-1])  # what `from .` means in this file
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.split(".")[0] == "sfm_jax"]
        elif isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("sfm_jax")):
            base = package[: len(package) - node.level + 1] if node.level else []
            parent = ".".join([*base, *([node.module] if node.module else [])])
            # `from pkg import name`: the submodule pkg.name when there is one, else pkg itself
            names = [f"{parent}.{a.name}" if f"{parent}.{a.name}" in MODULES else parent for a in node.names]
        else:
            continue
        for name in names:
            yield node.lineno, name


def test_every_unit_has_a_layer():
    units = {_unit(m) for m in MODULES}
    assert units - set(RANK) == set(), "add the new module to LAYERS (and docs/layout.md)"


def test_every_import_resolves_to_a_module():
    bad = [f"{p.relative_to(ROOT)}:{line} {m}" for p in FILES for line, m in _imports(p) if m not in MODULES]
    assert not bad, "imports of missing modules:\n" + "\n".join(bad)


# _refine/_sparse.py runs the dense refiner's problem on the bundle engine above it: it goes when the two
# engines become one (sfm_jax.solve), and this mark with it.
_BRIDGE = pytest.mark.xfail(reason="_refine/_sparse.py imports the bundle engine above it", strict=True)


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=_BRIDGE) if p == ROOT / "_refine" / "_sparse.py" else p for p in FILES],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_imports_only_look_down(path):
    me = _unit(_module(path))
    bad = []
    for line, target in _imports(path):
        unit = _unit(target)
        if unit != me and RANK[unit] >= RANK[me]:
            bad.append(f"line {line}: {me} (layer {RANK[me]}) imports {target} (layer {RANK[unit]})")
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    """No cycle among modules, counting that importing ``a.b.c`` from outside ``a`` runs ``a/__init__.py``.

    A package's own files do not count its ``__init__.py`` (Python has started it before they run).
    """
    graph = {}
    for module, path in MODULES.items():
        edges = set()
        for _, target in _imports(path):
            parts = target.split(".")
            for k in range(2, len(parts) + 1):  # the target and the packages it runs, below sfm_jax
                name = ".".join(parts[:k])
                if name == target or not module.startswith(name + "."):
                    edges.add(name)
        graph[module] = edges - {module}
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_test_reads_imports():
    """The reader finds relative, absolute, lazy and annotation-only imports (a check of the checker)."""
    found = dict((m, line) for line, m in _imports(ROOT / "bundle" / "_problem.py"))
    assert "sfm_jax.tracks" in found and "sfm_jax.intrinsics" in found
    assert "sfm_jax.bundle._problem" in {m for _, m in _imports(ROOT / "io" / "_bal.py")}  # TYPE_CHECKING


def test_the_cycle_finder():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [["a", "b", "c"]] and _cycles({"a": {"b"}, "b": set()}) == []
