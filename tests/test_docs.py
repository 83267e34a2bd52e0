"""The generated parts of the docs site (docs/hooks.py), checked without building it.

`make docs` / `make test` build the whole site with ``mkdocs build --strict``; these tests check that the
equation map is read from the docstrings correctly and that the CLI reference covers every command.
"""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def hooks():
    spec = importlib.util.spec_from_file_location("sfm_jax_docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_expand_lists_and_ranges(hooks):
    assert hooks._expand("35-39") == ["35", "36", "37", "38", "39"]
    assert hooks._expand("(4.37), (4.39)") == ["4.37", "4.39"]
    assert hooks._expand("10–11; 56–58") == ["10", "11", "56", "57", "58"]
    assert hooks._expand("2.3 and 2.4") == ["2.3", "2.4"]


def test_equation_map_reads_the_docstrings(hooks):
    refs = hooks.equation_map()
    # sfm_jax.factorization.register's docstring cites eq. 25 of Poelman & Kanade.
    assert "sfm_jax.factorization.register" in refs[("PK", "eq.", "25")]
    # Kanatani's Lemma 1 (the spurious twin) is cited by flow.recover; Hu & Ahuja's eq. 3.2 (D) by uniqueness.
    assert "sfm_jax.flow.recover" in refs[("K", "Lemma", "1")]
    assert "sfm_jax.uniqueness.D_from_measurements" in refs[("HA", "eq.", "3.2")]
    # metric.D_matrix names Hu & Ahuja in its summary line: its Theorem 3.1 is theirs, not Poelman & Kanade's.
    assert "sfm_jax.factorization.metric.D_matrix" in refs[("HA", "Theorem", "3.1")]
    assert ("PK", "Theorem", "3.1") not in refs
    table = hooks.equation_map_markdown()
    assert table.count("| reference | cited by |") == 3


def test_cli_reference_covers_every_command(hooks):
    from sfm_jax.cli import build_parser

    text = hooks.cli_reference_markdown()
    sub = next(a for a in build_parser()._actions if hasattr(a, "choices") and isinstance(a.choices, dict))
    for name in sub.choices:
        assert f"### `sfm-jax {name} --help`" in text


def test_include_demotes_headings(hooks, tmp_path):
    text = hooks.include("benchmarks/results/refine.md")
    assert text.startswith("## ") and "\n# " not in text
