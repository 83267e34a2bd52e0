"""MkDocs hooks: pages generated from the code at build time, so they cannot drift from it.

* ``<!-- cli-reference -->`` (docs/cli.md) becomes the ``--help`` text of ``sfm-jax`` and of every
  subcommand registered in :func:`sfm_jax.cli.build_parser`.
* ``<!-- include PATH -->`` (PATH relative to the repository root) becomes that file's text with its
  headings one level deeper (``<!-- include PATH skip=N -->`` drops its first N lines), so committed
  results (benchmarks/results/*.md) and READMEs appear in the site as they are in the repository.
* ``<!-- equation-map -->`` (docs/papers.md) becomes the equation-to-function map: every equation,
  theorem, lemma and section of the three papers that a public docstring of ``sfm_jax`` cites, with the
  objects that cite it (see :func:`equation_map`).

* ``<!-- figure STEM:KEY -->`` becomes one figure of the committed benchmark results
  ``benchmarks/results/STEM.json``, formatted (see :data:`FIGURES` for the keys of each file), and
  ``<!-- results-table STEM -->`` that file's table (``STEM.md``). A key or a file that does not exist
  fails the build, so no page can quote a number that the results do not hold, and no two pages can
  disagree.

Also used by tests/test_docs.py, which checks the map against the docstrings and the figures against
the pages without building the site.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import io
import json
import math
import re
from collections.abc import Callable
from contextlib import redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
#: Results of the one-off comparisons in ``benchmarks/experiments/``, kept beside their scripts.
EXPERIMENT_RESULTS = ROOT / "benchmarks" / "experiments" / "results"


def _results_file(stem: str, suffix: str) -> Path:
    """``STEM.SUFFIX`` of a benchmark script or, failing that, of an experiment (may not exist)."""
    path = RESULTS / f"{stem}{suffix}"
    return path if path.exists() else EXPERIMENT_RESULTS / f"{stem}{suffix}"
_INCLUDE = re.compile(r"<!-- include (?P<path>\S+)(?: skip=(?P<skip>\d+))? -->")
FIGURE = re.compile(r"<!-- figure (?P<stem>[\w-]+):(?P<key>[\w.,/+-]+) -->")
RESULTS_TABLE = re.compile(r"<!-- results-table (?P<stem>[\w-]+) -->")

# Public modules whose docstrings are scanned (a new public module adds its name here, one line each; a name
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
    "sfm_jax.images_to_cameras",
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


# ---------------------------------------------------------------------------------------------------------
# Benchmark figures: each results file's figures, by key, formatted as the pages quote them.


class FigureError(KeyError):
    """A page asks for a results file or a figure that does not exist (fails the build)."""

    def __str__(self) -> str:
        return str(self.args[0])


def num(x: float, digits: int = 3) -> str:
    """``x`` to ``digits`` significant digits (no fewer integer digits), with thousands separators."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    decimals = max(digits - 1 - math.floor(math.log10(abs(x))), 0)
    return f"{x:,.{decimals}f}"


def times(x: float, digits: int = 2) -> str:
    """A ratio as ``"3.1x"`` (``digits`` significant digits, at least one decimal below 100)."""
    return num(x, digits) + "x" if x >= 10 else f"{x:.{max(digits - 1, 1)}f}x"


def pct(x: float, digits: int = 3) -> str:
    """A fraction as a percentage: ``0.0267`` -> ``"2.67%"``."""
    return num(100 * x, digits) + "%"


def _one(rows: list[dict], **match) -> dict:
    found = [r for r in rows if all(r.get(k) == v for k, v in match.items())]
    if len(found) != 1:
        raise FigureError(f"{len(found)} rows match {match}")
    return found[0]


def _factorization(d: dict) -> dict[str, str]:
    out = {}
    for r in d["results"]:
        m = r["model"]
        out |= {
            f"{m}.scenes_per_s": num(r["jax_scenes_per_s"], 4),
            f"{m}.numpy_scenes_per_s": num(r["numpy_scenes_per_s"]),
            f"{m}.speedup": times(r["speedup"]),
            f"{m}.compile_s": num(r["jax_compile_s"], 2),
            f"{m}.ms_per_scene": num(1e3 / r["jax_scenes_per_s"], 2),
            f"{m}.numpy_ms_per_scene": num(1e3 / r["numpy_scenes_per_s"], 2),
        }
    return out


def _refine(d: dict) -> dict[str, str]:
    out = {}
    runs = d["runs"]
    for r in runs:
        key = f"{r['size']}.{r['solver']}"
        out[f"{key}.steady_s"] = num(r["steady_s"], 2)
        out[f"{key}.iterations"] = str(r["iterations"])
        if r["solver"] == "joint":
            out[f"{key}.compile_s"] = num(r["compile_s"], 2)
            out[f"{key}.one_shot_s"] = num(r["one_shot_s"], 2)
            out[f"{key}.second_process_s"] = num(r["second_process"]["one_shot_s"], 2)
            out[f"{key}.peak_rss_gb"] = num(r["peak_rss_mb"] / 1024, 2)
    for size in {r["size"] for r in runs}:
        joint = _one(runs, size=size, solver="joint")["steady_s"]
        for base in ("ceres", "scipy", "alternating"):
            rows = [r for r in runs if r["size"] == size and r["solver"] == base]
            if rows:
                out[f"{size}.{base}.ratio"] = times(rows[0]["steady_s"] / joint)
    return out


def _bundle(d: dict) -> dict[str, str]:
    out = {}
    rows = [r | {"steady_s": r.get("steady_s", r.get("ceres_total_s"))} for r in d["rows"]]
    for problem in dict.fromkeys(r["problem"] for r in rows):
        sel = [r for r in rows if r["problem"] == problem]
        ours = [r for r in sel if r["solver"].startswith("sfm_jax")]
        ceres = [r for r in sel if r["solver"].startswith("Ceres")]
        best, best_ceres = min(ours, key=lambda r: r["steady_s"]), min(ceres, key=lambda r: r["steady_s"])
        p = problem
        out |= {
            f"{p}.best": best["solver"].removeprefix("sfm_jax "),
            f"{p}.best_s": num(best["steady_s"], 3),
            f"{p}.best_ceres": best_ceres["solver"].removeprefix("Ceres ").split(" ")[0],
            f"{p}.best_ceres_s": num(best_ceres["steady_s"], 3),
            f"{p}.ratio": times(best_ceres["steady_s"] / best["steady_s"], 3),
            f"{p}.best_cost": f"{best['final_cost']:,.2f}",
            f"{p}.ceres_cost": f"{best_ceres['final_cost']:,.2f}",
            f"{p}.initial_cost": f"{best['initial_cost']:,.0f}",
            f"{p}.best_iterations": str(best["iterations"]),
            f"{p}.best_ceres_iterations": str(best_ceres["iterations"]),
        }
        for r in sel:
            name = r["solver"].removeprefix("sfm_jax ").removeprefix("Ceres ").split(" ")[0]
            out[f"{p}.{name}.steady_s"] = num(r["steady_s"], 3)
            out[f"{p}.{name}.iterations"] = str(r["iterations"])
            out[f"{p}.{name}.final_cost"] = f"{r['final_cost']:,.2f}"
            out[f"{p}.{name}.above_ceres"] = f"{r['final_cost'] / best_ceres['final_cost'] - 1:.1e}"
            if r in ours:
                out[f"{p}.{name}.ratio"] = times(best_ceres["steady_s"] / r["steady_s"], 3)
                out[f"{p}.{name}.compile_s"] = num(r["compile_s"], 2)
                if "second_process_s" in r:
                    out[f"{p}.{name}.second_process_s"] = num(r["second_process_s"], 2)
        compiles = [r["compile_s"] for r in ours]
        out[f"{p}.compile_range_s"] = f"{num(min(compiles), 2)}-{num(max(compiles), 2)}"
    return out


def _bundle_scale(d: dict) -> dict[str, str]:
    rows = d["rows"]
    last = rows[-1]
    out = {
        "slope": f"{d['slope']:.2f}",
        "max_observations": num(last["observations"] / 1e6, 2) + " million",
        "max_s_per_iteration": num(last["s_per_lm_iteration"], 3),
        "max_peak_rss_gb": num(last["peak_rss_mb"] / 1024, 2),
    }
    for r in rows:
        out[f"{round(r['requested'] / 1e3)}k.s_per_iteration"] = num(r["s_per_lm_iteration"], 2)
    return out


def _studies(d: dict) -> dict[str, str]:
    out = {}
    for name, st in d["studies"].items():
        out |= {
            f"{name}.steady_s": num(st["sfm_jax"]["steady_s"], 3),
            f"{name}.compile_s": num(st["sfm_jax"]["compile_s"], 3),
            f"{name}.numpy_s": num(st["numpy_scipy"]["estimated_total_s"], 3),
            f"{name}.speedup": times(st["speedup"]),
        }
    return out


def _lowrank(d: dict) -> dict[str, str]:
    out = {}
    for name, p in d["problems"].items():
        out[f"{name}.best_rms"] = f"{p['best_rms']:.6f}"
        if p.get("best_affine_rms"):
            out[f"{name}.best_affine_rms"] = f"{p['best_affine_rms']:.6f}"
        for r in p["rows"]:
            m = r["method"]
            key = (
                "default"
                if "default: DRW2P" in m
                else "vmapped"
                if "vmapped" in m
                else "affine"
                if "affine_low_rank" in m
                else "als"
                if "ALS" in m
                else "scipy"
            )
            out |= {
                f"{name}.{key}.reached": f"{r['reached']} of {r['starts']}",
                f"{name}.{key}.per_start_s": num(r["per_start_s"], 2),
            }
            if "per_start_cpu_s" in r:
                out[f"{name}.{key}.per_start_cpu_s"] = num(r["per_start_cpu_s"], 2)
            if "compile_s" in r and r["compile_s"] is not None:
                out[f"{name}.{key}.compile_s"] = num(r["compile_s"], 2)
            if "median_iterations" in r:
                out[f"{name}.{key}.median_iterations"] = f"{r['median_iterations']:.0f}"
            if "best_rms" in r:
                out[f"{name}.{key}.best_rms"] = f"{r['best_rms']:.4f}"
    return out


def _layout_crossover(d: dict) -> dict[str, str]:
    rows = d["rows"]
    out = {
        "frames": str(d["frames"]),
        "points": f"{d['points']:,}",
    }
    for r in rows:
        k = f"{100 * r['requested_density']:g}pct"
        dense, sparse = r["dense"], r["sparse"]
        ratio = r["dense_over_sparse"]
        per_iteration = ratio * sparse["iterations"] / dense["iterations"]
        out |= {
            f"{k}.dense_s": num(dense["steady_s"], 2),
            f"{k}.sparse_s": num(sparse["steady_s"], 2),
            f"{k}.faster": "list" if ratio > 1 else "grids",
            f"{k}.speedup": times(max(ratio, 1 / ratio)),
            f"{k}.per_iteration_faster": "list" if per_iteration > 1 else "grids",
            f"{k}.per_iteration_speedup": times(max(per_iteration, 1 / per_iteration)),
            f"{k}.iterations": f"{dense['iterations']} / {sparse['iterations']}",
            f"{k}.linear_solvers": f"{dense['linear_solver']} / {sparse['linear_solver']}",
            f"{k}.sparse_compile_s": num(sparse["compile_s"], 2),
            f"{k}.cost_rel_diff": f"{r['cost_rel_diff']:.0e}",
        }
    out["max_cost_rel_diff"] = f"{max(r['cost_rel_diff'] for r in rows):.0e}"
    return out


def _flow(d: dict) -> dict[str, str]:
    out = {}
    for r in d["rows"]:
        key = r["task"].split(",")[0].split(" ")[0]
        out[f"{key}.steady_ms"] = num(1e3 * r["steady_s"], 2)
        if r.get("baseline_s"):
            out[f"{key}.baseline_ms"] = num(1e3 * r["baseline_s"], 2)
            out[f"{key}.speedup"] = times(r["baseline_s"] / r["steady_s"])
    return out


def _tracking(d: dict) -> dict[str, str]:
    out = {}
    hotel = d["hotel"]
    for r in hotel:
        key = f"{r['window']}/{r['levels']}"
        who = "opencv" if r["tracker"] == "opencv" else ("sfm_jax" if r["checks"] == "none" else "sfm_jax_fb")
        k = f"{key}.{who}"
        out |= {
            f"{k}.ms": num(1e3 * r["steady_s"], 3),
            f"{k}.cpu_ms": num(1e3 * r["steady_cpu_s"], 3),
            f"{k}.median_px": f"{r['median_px']:.3f}",
            f"{k}.p95_px": f"{r['p95_px']:.3f}",
            f"{k}.within_1px": pct(r["within_1px"]),
        }
        if r["tracker"] != "opencv":
            out[f"{k}.ratio"] = times(r["ratio_to_opencv"])
            out[f"{k}.cpu_ratio"] = times(r["cpu_ratio_to_opencv"])
    compiles = [r["compile_s"] for r in hotel if r["compile_s"] is not None]
    out["compile_range_s"] = f"{num(min(compiles), 2)}-{num(max(compiles), 2)}"
    for r in d.get("default") or ():
        who = "opencv" if r["tracker"] == "opencv" else r["options"].split(" ")[0].replace("=", "_")
        k = f"default.{r['data']}.{who}"
        out |= {
            f"{k}.ms": num(1e3 * r["steady_s"], 3),
            f"{k}.cpu_ms": num(1e3 * r["steady_cpu_s"], 3),
            f"{k}.ratio": times(r["ratio_to_opencv"]),
            f"{k}.cpu_ratio": times(r["cpu_ratio_to_opencv"]),
        }
    for r in d.get("first_call") or ():
        k = f"first_call.{r['frames']}.{r['cache'].split(' ')[0]}"
        out[f"{k}.s"] = num(r["first_s"], 2)
    return out


def _tracking_temple(d: dict) -> dict[str, str]:
    out = {}
    for r in d["rows"]:
        t = r["tracker"].lower().replace(", ", "+").replace("=", "_")  # "sfm_jax, affine_every=2" too
        k = f"{t}.{r['loss']}"
        out |= {
            f"{k}.position": pct(r["refined_position"]),
            f"{k}.position_max": pct(r["refined_position_max"], 2),
            f"{k}.rotation_deg": f"{r['refined_rotation_deg']:.2f}",
            f"{k}.factorization_position": pct(r["factorization_position"]),
            f"{k}.rms_px": f"{r['rms_px']:.2f}",
        }
        out |= {
            f"{t}.tracks": f"{r['tracks']:,}",
            f"{t}.median_length": f"{r['median_length']:.0f}",
            f"{t}.sampson_median_px": f"{r['sampson_median_px']:.3f}",
            f"{t}.sampson_p90_px": f"{r['sampson_p90_px']:.2f}",
            f"{t}.track_s": num(r["track_s"], 3),
        }
    return out


def _tracking_two_threads(d: dict) -> dict[str, str]:
    out = {}
    for r in d["rows"]:
        k = f"{r['window']}/{r['levels']}"
        one, two, cv = r["one call"]["wall_ms"], r["two threads"]["wall_ms"], r["opencv"]["wall_ms"]
        out |= {
            f"{k}.one_call_ms": num(one, 3),
            f"{k}.two_threads_ms": num(two, 3),
            f"{k}.opencv_ms": num(cv, 3),
            f"{k}.ratio": times(two / cv),
            f"{k}.cpu_over_wall": f"{r['one call']['cpu_ms'] / one:.1f}",
        }
    return out


def _compile(d: dict) -> dict[str, str]:
    """``ENTRY.first_s`` / ``.warm_first_s`` / ``.steady_s`` / ``.compiles`` per entry point, ``cli.*``."""
    out = {}
    for name, r in d["results"].items():
        if "error" in r:
            continue
        k = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")
        out |= {
            f"{k}.first_s": num(r["first_s"], 2),
            f"{k}.steady_s": num(r["steady_s"], 2),
            f"{k}.compiles": str(r["compiles"]),
        }
        if "warm_first_s" in r:
            out[f"{k}.warm_first_s"] = num(r["warm_first_s"], 2)
    cli = d.get("cli", {})
    if "error" not in cli and cli:
        out["cli.empty_cache_s"] = num(cli["empty_cache_s"], 2)
        out["cli.warm_cache_s"] = num(cli["warm_cache_s"], 2)
    out["load_before"] = f"{d['meta']['load_before'][0]:.1f}"
    return out


#: ``{results stem: function of its JSON -> {key: formatted figure}}``. A page quotes a figure as
#: ``<!-- figure STEM:KEY -->``; ``python docs/hooks.py STEM`` lists the keys of a file.
FIGURES: dict[str, Callable[[dict], dict[str, str]]] = {
    "factorization": _factorization,
    "refine": _refine,
    "bundle": _bundle,
    "bundle_scale": _bundle_scale,
    "studies": _studies,
    "lowrank": _lowrank,
    "layout_crossover": _layout_crossover,
    "flow": _flow,
    "tracking": _tracking,
    "tracking_temple": _tracking_temple,
    "tracking_two_threads": _tracking_two_threads,
    "compile": _compile,
}


@functools.cache
def figures(stem: str) -> dict[str, str]:
    """Every figure of ``benchmarks/results/STEM.json`` (or ``benchmarks/experiments/results/``), by key."""
    path = _results_file(stem, ".json")
    if stem not in FIGURES or not path.exists():
        raise FigureError(f"no benchmark results {path.relative_to(ROOT)} in docs/hooks.py FIGURES")
    return FIGURES[stem](json.loads(path.read_text()))


def figure(stem: str, key: str) -> str:
    """One figure; a :class:`FigureError` naming the known keys if ``key`` is not one."""
    table = figures(stem)
    if key not in table:
        near = [k for k in table if k.split(".")[0] == key.split(".")[0]] or list(table)
        raise FigureError(f"<!-- figure {stem}:{key} -->: no such figure; {stem} has {', '.join(near[:40])}")
    return table[key]


def results_table(stem: str) -> str:
    """``benchmarks/results/STEM.md`` (or ``benchmarks/experiments/results/``), headings one level deeper."""
    path = _results_file(stem, ".md")
    if not path.exists():
        raise FigureError(f"<!-- results-table {stem} -->: no benchmarks/results/{stem}.md")
    return include(str(path.relative_to(ROOT)))


def fill_figures(markdown: str) -> str:
    """Replace the figure and results-table placeholders of a page."""
    markdown = RESULTS_TABLE.sub(lambda m: results_table(m["stem"]), markdown)
    return FIGURE.sub(lambda m: figure(m["stem"], m["key"]), markdown)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Fill the generated sections of a page."""
    markdown = _INCLUDE.sub(lambda m: include(m["path"], int(m["skip"] or 0)), markdown)
    try:
        markdown = fill_figures(markdown)
    except FigureError as err:
        from mkdocs.exceptions import PluginError

        raise PluginError(f"{page.file.src_path}: {err}") from err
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


if __name__ == "__main__":
    import sys

    for stem in sys.argv[1:] or FIGURES:
        for key, value in figures(stem).items():
            print(f"<!-- figure {stem}:{key} -->  {value}")
