"""Execute every notebook under notebooks/ with small trial counts (their default).

Each notebook reads ``SFM_JAX_NOTEBOOK_SCALE`` (default 1) to scale its trial counts up; the test suite
runs them at the default; execution happens in a temporary directory and never writes the file back.
"""

import os
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
# Notebooks that compile for minutes run with -m slow (make test-all): experiment_design compiles a
# second-order program through factorize, refine and sensitivity; the four below were the slowest tests of the
# default run (noise_study 424 s, factorization_methods 160 s, kanatani_flow 146 s, hotel 136 s of wall time
# at load ~20 on 2 cores). mirror_and_uniqueness stays in the default run.
SLOW = {"experiment_design", "noise_study", "factorization_methods", "kanatani_flow", "hotel"}
PARAMS = [pytest.param(p, id=p.stem, marks=[pytest.mark.slow] if p.stem in SLOW else []) for p in NOTEBOOKS]


@pytest.mark.notebook
@pytest.mark.parametrize("path", PARAMS)
def test_notebook_runs(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    os.environ.setdefault("SFM_JAX_NOTEBOOK_SCALE", "1")
    nb = nbformat.read(path, as_version=4)
    first = next(cell for cell in nb.cells if cell.cell_type == "code")
    assert "jax_enable_x64" in first.source, f"{path.name}: the first code cell must enable x64"
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
