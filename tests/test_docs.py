"""The generated parts of the docs site (docs/hooks.py), checked without building it.

`make docs` / `make test` build the whole site with ``mkdocs build --strict``; these tests check that the
equation map is read from the docstrings correctly and that the CLI reference covers every command.
"""

import importlib
import importlib.util
import inspect
import re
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


# ---- benchmark figures (docs/hooks.py FIGURES): generated from benchmarks/results/*.json at build time

PAGES = sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "README.md", ROOT / "benchmarks" / "README.md"]


def test_every_results_file_has_figures_that_compute(hooks):
    for stem in hooks.FIGURES:
        table = hooks.figures(stem)
        assert table and all(isinstance(v, str) and v for v in table.values()), stem


def test_every_figure_placeholder_resolves(hooks):
    used = 0
    for page in PAGES:
        text = page.read_text()
        used += len(hooks.FIGURE.findall(text)) + len(hooks.RESULTS_TABLE.findall(text))
        filled = hooks.fill_figures(text)  # raises FigureError on an unknown file or key
        assert "<!-- figure" not in filled and "<!-- results-table" not in filled, page.name
    assert used > 0


def test_a_missing_figure_fails(hooks):
    with pytest.raises(hooks.FigureError, match="no such figure"):
        hooks.fill_figures("<!-- figure bundle:problem-49.no_such_key -->")
    with pytest.raises(hooks.FigureError, match="no benchmark results"):
        hooks.fill_figures("<!-- figure no_such_benchmark:x -->")
    with pytest.raises(hooks.FigureError, match="results-table"):
        hooks.fill_figures("<!-- results-table no_such_benchmark -->")
    # in the build, the hook turns it into mkdocs' PluginError naming the page: mkdocs build stops
    from types import SimpleNamespace

    from mkdocs.exceptions import PluginError

    page = SimpleNamespace(file=SimpleNamespace(src_path="x.md"))
    with pytest.raises(PluginError, match="x.md"):
        hooks.on_page_markdown("<!-- figure bundle:no_such_key -->", page, None, None)


def _pattern(value: str, key: str = "") -> str:
    """How a figure would read if a page copied it by hand.

    Numbers of 3+ significant digits, ratios and percentages as they are; integers and shorter numbers
    (also sizes, counts and iteration numbers) only with a unit of time, memory or throughput after them.
    A time (a key ending in ``_s``) followed by pixels or degrees on the page is another quantity that
    happens to share its digits.
    """
    import re

    significant = sum(c.isdigit() for c in re.sub(r"^[0.,]+", "", value))
    other_unit = r"(?! (?:px|deg)\b)" if key.endswith("_s") else ""
    if value[-1] in "x%" or (significant >= 3 and not re.fullmatch(r"[\d,]+", value)):
        return rf"(?<![\w.,]){re.escape(value)}(?![\w]|\.\d|,\d){other_unit}"
    return rf"(?<![\w.,]){re.escape(value)} (?:ms|MB|GB|s|scenes/s)\b"


def test_no_page_hard_codes_a_benchmark_figure(hooks):
    import re

    patterns = {}
    for stem in hooks.FIGURES:
        for key, v in hooks.figures(stem).items():
            patterns.setdefault(v, set()).add(_pattern(v, key))
    for page in PAGES:
        text = hooks.FIGURE.sub("", page.read_text())
        text = re.sub(r"<!--.*?-->", "", text, flags=re.S)
        found = sorted(v for v, ps in patterns.items() if any(re.search(p, text) for p in ps))
        assert not found, f"{page.relative_to(ROOT)} quotes benchmark figures by hand: {found}"


def test_hand_copied_figures_are_recognised():
    import re

    assert re.search(_pattern("0.389"), "problem-49 in 0.389 s")
    assert re.search(_pattern("3.14x"), "that is 3.14x Ceres")
    assert re.search(_pattern("351"), "sfm_jax 351 ms")
    assert not re.search(_pattern("351"), "351 points")
    assert not re.search(_pattern("0.20"), "the 0.20 m object")
    assert not re.search(_pattern("0.389"), "13,308.3891")
    assert re.search(_pattern("0.433", "problem-49.best_s"), "problem-49 in 0.433 s")
    assert not re.search(_pattern("0.433", "problem-49.best_s"), "RMS error 0.433 px per coordinate")
    assert re.search(_pattern("0.433", "tracks.rms_px"), "RMS error 0.433 px per coordinate")


# ---------------------------------------------------------------------------------------------------------
# The API reference covers every public name
# ---------------------------------------------------------------------------------------------------------


def _api_entries():
    """``(target, members)`` of every ``::: target`` line of docs/api/*.md.

    ``members`` is the entry's ``members:`` option: None (absent: the page shows the module's public
    members), False (none) or the list of names shown.
    """
    entries = []
    for page in sorted((ROOT / "docs" / "api").glob("*.md")):
        lines = page.read_text().splitlines()
        for i, line in enumerate(lines):
            m = re.match(r"^::: (\S+)\s*$", line)
            if not m:
                continue
            members = None
            for j in range(i + 1, len(lines)):
                if lines[j].startswith(":::") or (lines[j].strip() and not lines[j].startswith(" ")):
                    break
                option = re.match(r"^\s+members:\s*(.*)$", lines[j])
                if option is None:
                    continue
                value = option.group(1).strip()
                if value == "false":
                    members = False
                elif value.startswith("["):
                    members = [v.strip(" '\"") for v in value.strip("[]").split(",") if v.strip()]
                else:  # a YAML list on the following lines
                    members = []
                    for k in range(j + 1, len(lines)):
                        item = re.match(r"^\s+- (\S+)\s*$", lines[k])
                        if item is None:
                            break
                        members.append(item.group(1).strip("'\""))
            entries.append((m.group(1), members))
    return entries


def _resolve(path: str):
    """The object at a dotted path: the longest importable module prefix, then attributes."""
    parts = path.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for name in parts[k:]:
            obj = getattr(obj, name)
        return obj
    raise ImportError(path)


def _shown(module) -> list[str]:
    """The members a module entry shows by default: its ``__all__``, else its names without an underscore."""
    return list(getattr(module, "__all__", [n for n in vars(module) if not n.startswith("_")]))


def _public_modules():
    import pkgutil

    import sfm_jax

    out = [sfm_jax]
    for info in pkgutil.walk_packages(sfm_jax.__path__, "sfm_jax."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            out.append(importlib.import_module(info.name))
    return out


def test_every_public_package_has_all():
    missing = [m.__name__ for m in _public_modules() if hasattr(m, "__path__") and not hasattr(m, "__all__")]
    assert not missing, f"public packages without __all__: {missing}"


def test_every_public_name_has_an_api_reference_entry():
    """Every name in the ``__all__`` of sfm_jax and of each public module is shown by some docs/api entry.

    An entry ``::: a.b.name`` documents that object; an entry of a module documents the members it shows
    (its ``__all__``, or the names of ``members:``), none with ``members: false``.
    """
    documented = set()
    for target, members in _api_entries():
        obj = _resolve(target)
        documented.add((target.rsplit(".", 1)[-1], id(obj)))
        if inspect.ismodule(obj) and members is not False:
            for name in _shown(obj) if members is None else members:
                documented.add((name, id(getattr(obj, name))))
    missing = []
    for module in _public_modules():
        for name in getattr(module, "__all__", ()):
            obj = getattr(module, name)
            key = (obj.__name__.rsplit(".", 1)[-1], id(obj)) if inspect.ismodule(obj) else (name, id(obj))
            if key not in documented:
                missing.append(f"{module.__name__}.{name}")
            elif (inspect.isfunction(obj) or inspect.isclass(obj)) and not (obj.__doc__ or "").strip():
                missing.append(f"{module.__name__}.{name} (no docstring: the page leaves it out)")
    assert not missing, "public names without an entry in docs/api/*.md:\n" + "\n".join(missing)
