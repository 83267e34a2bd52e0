"""The notebooks under notebooks/: stored executed with their figures, and they re-execute.

``test_stored_notebook_has_outputs_and_figures`` reads the stored files (no kernel): a reader on a code
host sees every figure. ``test_notebook_runs`` re-executes each notebook in a Jupyter kernel with the
kernel's own backend (the inline backend, as in Jupyter; ``MPLBACKEND`` is removed, not forced to Agg, which
would hide figures that do not display) and checks that every figure cell produced an ``image/png``.
Each notebook reads ``SFM_JAX_NOTEBOOK_SCALE`` (default 1) to scale its trial counts up. Re-store them with
``jupyter nbconvert --to notebook --execute --inplace notebooks/*.ipynb`` (x64 is on in each first cell).
"""

import os
import re
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
# Notebooks that compile for minutes run with -m slow (make test-all): experiment_design compiles a
# second-order program through factorize, refine and sensitivity; the four below were the slowest tests of the
# default run (noise_study 424 s, factorization_methods 160 s, kanatani_flow 146 s, hotel 136 s of wall time
# at load ~20 on 2 cores). mirror_and_uniqueness stays in the default run.
SLOW = {"experiment_design", "noise_study", "factorization_methods", "kanatani_flow", "hotel"}
PARAMS = [pytest.param(p, id=p.stem, marks=[pytest.mark.slow] if p.stem in SLOW else []) for p in NOTEBOOKS]

#: A cell that makes a figure: an sj.plotting call or a pyplot figure.
FIGURE_CALL = re.compile(r"sj\.plotting\.(fig5|fig6|plot_\w+)\(|plt\.(subplots|figure)\(")


def _code_cells(nb):
    return [cell for cell in nb.cells if cell.cell_type == "code"]


def _figure_cells(nb):
    return [cell for cell in _code_cells(nb) if FIGURE_CALL.search(cell.source)]


def _has_png(cell) -> bool:
    return any("image/png" in out.get("data", {}) for out in cell.get("outputs", ()))


def _check_figures(nb, name):
    cells = _figure_cells(nb)
    assert cells, f"{name}: no figure cell found"
    for cell in cells:
        assert _has_png(cell), f"{name}: a figure cell has no image/png output:\n{cell.source[:300]}"
    for cell in _code_cells(nb):
        errors = [o for o in cell.get("outputs", ()) if o.get("output_type") == "error"]
        assert not errors, f"{name}: a cell raised {errors[0].get('ename')}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_stored_notebook_has_outputs_and_figures(path):
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.read(path, as_version=4)
    assert all(cell.get("execution_count") for cell in _code_cells(nb)), f"{path.name} is not executed"
    first = _code_cells(nb)[0]
    assert "jax_enable_x64" in first.source, f"{path.name}: the first code cell must enable x64"
    _check_figures(nb, path.name)


@pytest.mark.notebook
@pytest.mark.parametrize("path", PARAMS)
def test_notebook_runs(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend, as a Jupyter user has
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    os.environ.setdefault("SFM_JAX_NOTEBOOK_SCALE", "1")
    nb = nbformat.read(path, as_version=4)
    for cell in _code_cells(nb):  # run from scratch
        cell.outputs = []
        cell.execution_count = None
    client = nbclient.NotebookClient(
        nb, timeout=1800, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    _check_figures(nb, path.name)
