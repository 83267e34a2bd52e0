"""The committed benchmark results: one current result per script, named after it, with no scratch paths.

Benchmarks are not run here (no timing is asserted in the test suite); these tests check the files the docs
site reads its figures from (docs/hooks.py).
"""

import importlib.util
import json
import re
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
RESULTS = BENCH / "results"
EXPERIMENTS = BENCH / "experiments"
FOLDERS = (RESULTS, EXPERIMENTS / "results")

# Paths of temporary folders on Linux, macOS and Windows, and the one of this machine.
_TEMP = re.compile(r"(?:^|[\"'\s(=])(?:/tmp/|/var/tmp/|/var/folders/|/private/var/folders/)|\\Temp\\|\\tmp\\")


def _scripts(folder: Path) -> set[str]:
    return {p.stem for p in folder.glob("*.py") if not p.stem.startswith("_")}


@pytest.mark.parametrize("scripts, results", [(BENCH, RESULTS), (EXPERIMENTS, EXPERIMENTS / "results")])
def test_every_result_is_named_after_a_script(scripts, results):
    names = _scripts(scripts)
    files = sorted(p for p in results.iterdir() if not p.name.startswith("."))
    assert files, f"{results.relative_to(ROOT)} is empty"
    orphans = [p.name for p in files if p.stem not in names or p.suffix not in (".json", ".md")]
    assert not orphans, f"results in {results.relative_to(ROOT)} without a script of that name: {orphans}"


def test_results_hold_no_temporary_paths():
    own = tempfile.gettempdir().rstrip("/\\")
    for path in sorted(p for d in FOLDERS for p in d.iterdir()):
        text = path.read_text()
        assert not _TEMP.search(text), f"{path.name} holds a temporary-folder path"
        if own not in ("", "/tmp"):
            assert own not in text, f"{path.name} holds this machine's temporary folder {own}"


def test_results_json_parse():
    for path in sorted(p for d in FOLDERS for p in d.glob("*.json")):
        assert isinstance(json.loads(path.read_text()), dict), path.name


def test_run_all_lists_existing_scripts():
    spec = importlib.util.spec_from_file_location("benchmarks_run_all", BENCH / "run_all.py")
    assert spec is not None and spec.loader is not None
    run_all = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_all)
    missing = [n for n in run_all.SCRIPTS if not (BENCH / f"{n}.py").exists()]
    assert run_all.SCRIPTS and not missing, missing
