"""Execute every notebook under notebooks/ with small trial counts (their default).

Each notebook reads ``SFM_JAX_NOTEBOOK_SCALE`` (default 1) to scale its trial counts up; the test suite
runs them at the default. Outputs are not committed; execution happens in a temporary directory.
"""

import os
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    os.environ.setdefault("SFM_JAX_NOTEBOOK_SCALE", "1")
    nb = nbformat.read(path, as_version=4)
    assert not any(cell.get("outputs") for cell in nb.cells if cell.cell_type == "code"), (
        f"{path.name} has committed outputs; clear them"
    )
    first = next(cell for cell in nb.cells if cell.cell_type == "code")
    assert "jax_enable_x64" in first.source, f"{path.name}: the first code cell must enable x64"
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
