"""The package's layering rule (docs/layout.md): every import inside sfm_jax points to a lower layer.

The imports are read from the source (``ast``), lazy ones inside functions included; an import under
``if TYPE_CHECKING:`` (an annotation only) is exempt. Modules of one unit (a top-level module, or a package
with its private files) may import each other.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "sfm_jax"

LAYERS = [
    ["_results", "_numeric", "_checks", "runtime"],
    ["_format", "rotations"],
    ["camera", "camera_models", "solve"],  # solve: the Levenberg-Marquardt engine
    ["reconstruction"],
    ["gauge", "synthetic", "metric", "lowrank"],
    ["factorization", "metrics", "uniqueness", "sensitivity"],
    ["bundle"],
    ["io"],
    ["tracking", "outliers"],
    ["refinement", "flow"],
    ["pipeline", "calibration"],
    ["studies", "data"],
    ["plotting"],
    ["cli"],
    ["sfm_jax", "__main__"],
]
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def _unit(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "sfm_jax"
    return parts[1]


def _module(path: Path) -> str:
    """``sfm_jax/io/_bal.py`` -> ``sfm_jax.io._bal``; a package's ``__init__.py`` is the package."""
    return ".".join(path.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__")


def _imports(path: Path):
    """``(line, target module)`` of every relative import in the file, TYPE_CHECKING blocks left out."""
    package = list(path.relative_to(ROOT.parent).parts[:-1])  # what `from .` means in this file
    tree = ast.parse(path.read_text())
    exempt = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            exempt.update(id(n) for n in ast.walk(node))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level and id(node) not in exempt:
            base = package[: len(package) - node.level + 1]
            if node.module:
                yield node.lineno, ".".join([*base, node.module])
            else:
                for alias in node.names:
                    yield node.lineno, ".".join([*base, alias.name])


FILES = sorted(ROOT.rglob("*.py"))


def test_every_unit_has_a_layer():
    units = {_unit(_module(p)) for p in FILES}
    assert units - set(RANK) == set(), "add the new module to LAYERS (and docs/layout.md)"


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_only_look_down(path):
    me = _unit(_module(path))
    bad = []
    for line, target in _imports(path):
        unit = _unit(target)
        if unit == "__version__" or unit == me:  # `from .. import __version__`; a unit's own files
            continue
        if unit not in RANK or RANK[unit] >= RANK[me]:
            bad.append(f"line {line}: {me} (layer {RANK[me]}) imports {target} (layer {RANK.get(unit)})")
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)
