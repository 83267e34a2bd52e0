"""MkDocs hooks: pages generated from the code at build time, so they cannot drift from it.

* ``<!-- cli-reference -->`` (docs/cli.md) becomes the ``--help`` text of ``sfm-jax`` and of every
  subcommand registered in :func:`sfm_jax.cli.build_parser`.
* ``<!-- include PATH -->`` (PATH relative to the repository root) becomes that file's text with its
  headings one level deeper (``<!-- include PATH skip=N -->`` drops its first N lines), so committed
  results (benchmarks/results/*.md) and READMEs appear in the site as they are in the repository.
* ``<!-- equation-map -->`` (docs/papers.md) becomes the equation-to-function map: every equation,
  theorem, lemma and section of the three papers that a public docstring of ``sfm_jax`` cites, with the
  objects that cite it (see :func:`equation_map`).

Also used by tests/test_docs.py, which checks the map against the docstrings without building the site.
"""

from __future__ import annotations

import importlib
import inspect
import io
import re
from contextlib import redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_INCLUDE = re.compile(r"<!-- include (?P<path>\S+)(?: skip=(?P<skip>\d+))? -->")

# Public modules whose docstrings are scanned (the integrator adds new modules here, one name each; a name
# that does not import yet is skipped).
MODULES = (
    "sfm_jax",
    "sfm_jax.camera",
    "sfm_jax.rotations",
    "sfm_jax.reconstruction",
    "sfm_jax.factorization",
    "sfm_jax.factorization.metric",
    "sfm_jax.lowrank",
    "sfm_jax.refinement",
    "sfm_jax.robust",
    "sfm_jax.uniqueness",
    "sfm_jax.flow",
    "sfm_jax.synthetic",
    "sfm_jax.evaluation",
    "sfm_jax.sensitivity",
    "sfm_jax.studies",
    "sfm_jax.plotting",
    "sfm_jax.io",
    "sfm_jax.data",
    "sfm_jax.cli",
    "sfm_jax.bundle",
    "sfm_jax.tracking",
    "sfm_jax.lucas_kanade",
    "sfm_jax.tracks",
    "sfm_jax.intrinsics",
    "sfm_jax.runtime",
    "sfm_jax.gauge",
)

PAPERS = {
    "PK": "Poelman & Kanade 1997, *A paraperspective factorization method for shape and motion recovery*",
    "HA": "Hu & Ahuja 1994, *Mirror uncertainty and uniqueness conditions for determining shape and motion "
    "from orthographic projection*",
    "K": "Kanatani 1987, *Structure and motion from optical flow under perspective projection*",
}

_NUM = r"\(?\d+(?:\.\d+)*\)?"
_REF = re.compile(
    r"\b(?P<kind>eqs?\.|equations?|Theorems?|Lemmas?|sections?)\s*"
    rf"(?P<nums>{_NUM}(?:\s*(?:,|;|-|–|to|and|or)\s*{_NUM})*)",
    re.IGNORECASE,
)
_KIND = {"eq.": "eq.", "eqs": "eq.", "equ": "eq.", "the": "Theorem", "lem": "Lemma", "sec": "section"}


def _public_objects(module_name: str):
    """``(qualified name, object)`` for a module and its public functions, classes and their methods."""
    try:
        mod = importlib.import_module(module_name)
    except ImportError:
        return []
    out = [(module_name, mod)]
    names = getattr(mod, "__all__", None)
    if names is None:
        names = [n for n in vars(mod) if not n.startswith("_")]
    for name in names:
        obj = getattr(mod, name, None)
        if obj is None or inspect.ismodule(obj):
            continue
        if not (inspect.isfunction(obj) or inspect.isclass(obj)) and not callable(obj):
            continue
        if not str(getattr(obj, "__module__", "")).startswith("sfm_jax"):
            continue
        out.append((f"{module_name}.{name}", obj))
        if inspect.isclass(obj):
            for attr, member in vars(obj).items():
                if attr.startswith("_") or not inspect.isfunction(member):
                    continue
                out.append((f"{module_name}.{name}.{attr}", member))
    return out


_NAMES = (
    ("HA", ("Hu & Ahuja", "Hu and Ahuja", "Ahuja")),
    ("K", ("Kanatani",)),
    ("PK", ("Poelman", "Kanade")),
)


def _named(window: str) -> list[tuple[int, str]]:
    return [(window.rfind(w), key) for key, words in _NAMES for w in words if w in window]


def _paper(module_name: str, text: str, start: int) -> str:
    """Which paper a reference at ``text[start]`` belongs to.

    The last paper named before it in its paragraph (or just after it); else the only paper the docstring
    names; else the module's paper (Kanatani for ``flow``, Hu & Ahuja for ``uniqueness``, else Poelman &
    Kanade).
    """
    named = _named(text[text.rfind("\n\n", 0, start) + 1 : start + 40])
    if named:
        return max(named)[1]
    papers = {key for _, key in _named(text)}
    if len(papers) == 1:
        return papers.pop()
    if module_name.startswith("sfm_jax.flow"):
        return "K"
    if module_name.startswith("sfm_jax.uniqueness"):
        return "HA"
    return "PK"


def _expand(nums: str) -> list[str]:
    """Equation numbers in a list: ``"35-39"`` -> 35..39; ``"(4.37), (4.39)"`` -> 4.37, 4.39.

    Ranges within one prefix of at most 12 numbers are expanded; others keep their two ends.
    """
    tokens = re.findall(r"\d+(?:\.\d+)*|-|–|to", nums)
    out: list[str] = []
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if tok in ("-", "–", "to") and out and i + 1 < len(tokens):
            lo, hi = out[-1], tokens[i + 1]
            lo_pre, _, lo_n = lo.rpartition(".")
            hi_pre, _, hi_n = hi.rpartition(".")
            if lo_pre == hi_pre and lo_n.isdigit() and hi_n.isdigit() and 0 < int(hi_n) - int(lo_n) <= 12:
                pre = f"{lo_pre}." if lo_pre else ""
                out.extend(f"{pre}{k}" for k in range(int(lo_n) + 1, int(hi_n) + 1))
            else:
                out.append(hi)
            i += 2
            continue
        if tok not in ("-", "–", "to"):
            out.append(tok)
        i += 1
    return out


def equation_map() -> dict[tuple[str, str, str], list[str]]:
    """``{(paper, kind, number): [qualified names citing it]}`` from the public docstrings.

    An object is listed under the public module that exports it (so ``sfm_jax.factorize`` appears as
    ``sfm_jax.factorize`` and as ``sfm_jax.factorization.factorize``; duplicates by identity are dropped,
    keeping the first, most public name).
    """
    seen: dict[int, str] = {}
    refs: dict[tuple[str, str, str], list[str]] = {}
    for module_name in MODULES:
        for qual, obj in _public_objects(module_name):
            if id(obj) in seen:
                continue
            seen[id(obj)] = qual
            doc = inspect.getdoc(obj) or ""
            for m in _REF.finditer(doc):
                kind = _KIND[m.group("kind").lower()[:3]]
                paper = _paper(module_name, doc, m.start())
                for num in _expand(m.group("nums")):
                    names = refs.setdefault((paper, kind, num), [])
                    if qual not in names:
                        names.append(qual)
    return refs


def _sort_key(item):
    (paper, kind, num), _ = item
    order = {"section": 0, "eq.": 1, "Lemma": 2, "Theorem": 3}
    return (list(PAPERS).index(paper), order[kind], [int(x) for x in num.split(".")])


def equation_map_markdown() -> str:
    """The map as one markdown table per paper."""
    refs = equation_map()
    lines: list[str] = []
    for paper, title in PAPERS.items():
        rows = sorted(((k, v) for k, v in refs.items() if k[0] == paper), key=_sort_key)
        lines += [f"### {title}", "", "| reference | cited by |", "|---|---|"]
        for (_, kind, num), names in rows:
            lines.append(f"| {kind} {num} | {', '.join(f'`{n}`' for n in names)} |")
        lines.append("")
    return "\n".join(lines)


def cli_reference_markdown() -> str:
    """``sfm-jax --help`` and ``sfm-jax COMMAND --help`` for every registered subcommand."""
    import argparse

    from sfm_jax.cli import build_parser

    parser = build_parser()
    parser.prog = "sfm-jax"
    blocks = [("sfm-jax --help", parser.format_help())]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                sub.prog = f"sfm-jax {name}"
                blocks.append((f"sfm-jax {name} --help", sub.format_help()))
    out = []
    for title, text in blocks:
        out += [f"### `{title}`", "", "```text", text.rstrip(), "```", ""]
    return "\n".join(out)


def include(path: str, skip: int = 0) -> str:
    """The text of ``ROOT / path`` without its first ``skip`` lines, headings one level deeper."""
    lines = (ROOT / path).read_text().splitlines()[skip:]
    out, fenced = [], False
    for line in lines:
        if line.lstrip().startswith("```"):
            fenced = not fenced
        out.append("#" + line if not fenced and re.match(r"#{1,5} ", line) else line)
    return "\n".join(out)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Fill the generated sections of a page."""
    markdown = _INCLUDE.sub(lambda m: include(m["path"], int(m["skip"] or 0)), markdown)
    if "<!-- cli-reference -->" in markdown:
        with redirect_stdout(io.StringIO()):
            markdown = markdown.replace("<!-- cli-reference -->", cli_reference_markdown())
    if "<!-- equation-map -->" in markdown:
        markdown = markdown.replace("<!-- equation-map -->", equation_map_markdown())
    return markdown


_ROLE = re.compile(r":(?:func|class|meth|mod|attr|data|exc|obj):(?=<code>)")


def on_page_content(html: str, page, config, files) -> str:
    """Drop the Sphinx roles (``:func:``, ``:class:``, ...) the docstrings use in front of code spans."""
    return _ROLE.sub("", html)
