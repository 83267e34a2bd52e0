"""The notebooks under notebooks/: stored executed with their figures, and they re-execute.

``test_stored_notebook_has_outputs_and_figures`` reads the stored files (no kernel): a reader on a code
host sees every figure. ``test_notebook_runs`` re-executes each notebook top to bottom in a Jupyter kernel
with the kernel's own backend (the inline backend, as in Jupyter; ``MPLBACKEND`` is removed, not forced to
Agg, which would hide figures that do not display), checks that every figure cell produced an ``image/png``,
and then runs the notebook's entry of ``CHECKS`` in the same kernel: its key results are sane.

Quick mode: each notebook has one code cell tagged ``parameters`` near the top that reads
``SFM_JAX_NOTEBOOK_QUICK``. The test sets it to 1, which shrinks trial, step and sample counts (and, in
``noise_study``, the covariance scenes); the code path is the same, so every notebook is covered by the
default run at a fraction of its full cost, most of which is compilation. The stored outputs are the
full-size run: re-store them with ``jupyter nbconvert --to notebook --execute --inplace
--ExecutePreprocessor.record_timing=False notebooks/*.ipynb`` (no execution timestamps stored)
(quick mode unset; ``SFM_JAX_NOTEBOOK_SCALE`` scales the full-size counts up; x64 is on in each first cell).
"""

import re
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))

#: A cell that makes a figure: an sj.plotting call or a pyplot figure.
FIGURE_CALL = re.compile(r"sj\.plotting\.(fig5|fig6|plot_\w+)\(|plt\.(subplots|figure)\(")

#: Per notebook, code run in its kernel after the notebook: its key results, at the quick-mode sizes.
CHECKS = {
    "experiment_design": """
assert QUICK and STEPS == 2 and SAMPLES == 40 and list(fd_rel) == ["alpha", "depth"]
assert max(fd_rel.values()) < 1e-4, fd_rel                 # the gradient matches central differences
assert float(f) < 0.8 * float(f0), (float(f0), float(f))   # the design steps lower the objective
(_, _, first0, mc0), (_, _, first1, mc1) = rows
assert first1 < first0 and mc1 < mc0                       # Monte Carlo confirms the improvement
for a, b in ((first0, mc0), (first1, mc1)):
    assert 0.5 < b / a < 2.0, (a, b)                       # first order and Monte Carlo agree (40 samples)
""",
    "factorization_methods": """
assert QUICK and tuple(table.meta["depths"]) == (3, 10, 60)
assert np.all(table["result"] == "successful")
for d in table.meta["depths"]:   # refinement from the truth and from paraperspective reach the same optimum
    assert abs(mean[("paraperspective+refine", d)]["shape"] / mean[("truth+refine", d)]["shape"] - 1) < 0.05
""",
    "hotel": """
assert QUICK and FOCALS == (1500.0,)
assert report.case == "general" and report.num_solutions == 2
assert 0 < int((~keep).sum()) < 0.1 * tracks.num_points              # a few outliers rejected
assert all(bool(r.result == sj.RESULTS.successful) for r in recons.values())
assert rms_px(recons["refined"], kn, kept.focal) < 0.5 < rms_px(recons["orthographic"], kn, kept.focal)
assert rms_px(para_all, tn, tracks.focal) > 2 * rms_px(recons["paraperspective"], kn, kept.focal)
assert float(stats.rms) <= float(stats.initial_rms)
""",
    "kanatani_flow": """
assert QUICK and MC_TRIALS == 100
assert res.result == sj.RESULTS.successful
np.testing.assert_allclose(res.params.as_array(), fl.flow_parameters(p, q, r, a, b, c, omega, f).as_array(),
                           atol=5e-3)
assert bool(adj.adjacent) and ri.result == sj.RESULTS.successful
np.testing.assert_allclose(np.degrees(np.asarray(ri.omega)), 10.0, atol=0.05)
ratio = mc_std / np.asarray(cov.std[i])
assert np.all((0.6 < ratio) & (ratio < 1.6)), ratio            # autodiff std against 100 Monte Carlo trials
""",
    "mirror_and_uniqueness": """
assert QUICK and trials == 1
for (name, px), (rep, *_) in reports.items():     # every scene gets its case, with and without noise
    assert rep.case == SCENES[name][1], (name, px, rep.case)
assert rates.shape == (len(SCENES), len(levels)) and np.all((0 <= rates) & (rates <= 1))
assert rates[0, 0] == 1.0   # the general scene keeps its verdict at 1 px
""",
    "noise_study": """
assert QUICK and F == P == 12 and NUM_SAMPLES == 50
assert set(table6["result"]) == {"successful"} and len(table6) == 6 * 3
for e in sj.studies.ERRORS:
    assert np.all(np.isfinite(summary6.where(noise_px=0.0)[e]))
for name in ("rotations", "points"):   # first order against 50 Monte Carlo samples, RMS over coordinates
    a = np.sqrt(np.mean(np.asarray(getattr(lin.variance(), name))))
    b = np.sqrt(np.mean(np.asarray(getattr(mc.variance(), name))))
    assert 0.67 < b / a < 1.5, (name, a, b)
for n in FRAMES:
    assert np.all(np.isfinite(gains[n][0])) and np.all(gains[n][0] > 0), gains[n]
    assert np.all(np.isfinite(gains[n][1])) and np.all(gains[n][1] > 0), gains[n]
""",
}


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


def test_every_notebook_has_checks():
    assert {p.stem for p in NOTEBOOKS} == set(CHECKS)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_stored_notebook_has_outputs_and_figures(path):
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.read(path, as_version=4)
    code = _code_cells(nb)
    assert all(cell.get("execution_count") for cell in code), f"{path.name} is not executed"
    counts = [cell.execution_count for cell in code]
    assert counts == list(range(1, len(code) + 1)), f"{path.name}: not executed in order, top to bottom"
    assert "jax_enable_x64" in code[0].source, f"{path.name}: the first code cell must enable x64"
    params = [i for i, cell in enumerate(code) if "parameters" in cell.metadata.get("tags", ())]
    assert len(params) == 1 and params[0] <= 2, f"{path.name}: one cell tagged 'parameters' near the top"
    source = code[params[0]].source
    assert source.startswith(("# Parameters", "import os\n\n# Parameters")), f"{path.name}: label the cell"
    assert "SFM_JAX_NOTEBOOK_QUICK" in source, f"{path.name}: the parameters cell reads the quick mode"
    _check_figures(nb, path.name)


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend, as a Jupyter user has
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    monkeypatch.setenv("SFM_JAX_NOTEBOOK_QUICK", "1")
    monkeypatch.delenv("SFM_JAX_NOTEBOOK_SCALE", raising=False)
    nb = nbformat.read(path, as_version=4)
    for cell in _code_cells(nb):  # run from scratch
        cell.outputs = []
        cell.execution_count = None
    nb.cells.append(nbformat.v4.new_code_cell(CHECKS[path.stem].strip()))
    client = nbclient.NotebookClient(
        nb, timeout=1800, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    _check_figures(nb, path.name)
