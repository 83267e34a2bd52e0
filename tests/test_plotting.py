import numpy as np
import pytest

pytest.importorskip("matplotlib")

from sfm_jax import plotting, studies  # noqa: E402


def _fake_fig5():
    rows = {k: [] for k in ("object", "depth", "noise_px", "trial", "method", *studies.ERRORS, "result")}
    rng = np.random.default_rng(0)
    for obj in ("cube", "sphere"):
        for d in (3.0, 5.0, 10.0, 20.0, 30.0, 60.0):
            for t in range(2):
                for i, m in enumerate(studies.METHODS):
                    rows["object"].append(obj)
                    rows["depth"].append(d)
                    rows["noise_px"].append(2.0)
                    rows["trial"].append(t)
                    rows["method"].append(m)
                    for e in studies.ERRORS:
                        v = (i + 1) * 0.01 * (1 + 3 / d) * rng.uniform(0.8, 1.2)
                        rows[e].append(np.nan if (e == "z_offset" and m == "orthographic") else v)
                    rows["result"].append("successful")
    return studies.Table(rows)


def test_fig5_from_table_and_csv(tmp_path):
    table = _fake_fig5()
    fig = plotting.fig5(table, tmp_path / "fig5.png")
    assert (tmp_path / "fig5.png").stat().st_size > 10_000
    axes = fig.get_axes()
    assert len(axes) == 4
    assert all(ax.get_xscale() == "log" and ax.get_yscale() == "log" for ax in axes)
    assert len(axes[0].get_lines()) == len(studies.METHODS)
    assert len(axes[3].get_lines()) == len(studies.METHODS) - 1  # no Z offset for orthographic
    table.to_csv(tmp_path / "fig5.csv")
    fig2 = plotting.fig5(tmp_path / "fig5.csv")
    np.testing.assert_allclose(
        fig2.get_axes()[1].get_lines()[2].get_ydata(), axes[1].get_lines()[2].get_ydata()
    )
    # A summary table is drawn as is.
    fig3 = plotting.fig5(studies.summarize(table))
    assert len(fig3.get_axes()[0].get_lines()) == len(studies.METHODS)


def test_fig6_one_line_per_noise_level(tmp_path):
    rows = {k: [] for k in ("depth", "noise_px", "trial", "method", *studies.ERRORS, "result")}
    for s in (0.0, 1.0, 2.0):
        for d in (3.0, 10.0, 60.0):
            rows["depth"].append(d)
            rows["noise_px"].append(s)
            rows["trial"].append(0)
            rows["method"].append("paraperspective")
            for e in studies.ERRORS:
                rows[e].append(0.01 * (s + 0.1) + 0.1 / d)
            rows["result"].append("successful")
    fig = plotting.fig6(studies.Table(rows), tmp_path / "f6.png")
    assert (tmp_path / "f6.png").exists()
    assert [ln.get_label() for ln in fig.get_axes()[0].get_lines()] == [
        "noise 0 px",
        "noise 1 px",
        "noise 2 px",
    ]


def test_bad_table():
    with pytest.raises(ValueError, match="Table"):
        plotting.fig5({"depth": [1.0]})
    with pytest.raises(ValueError, match="missing"):
        plotting.fig6(studies.Table({"x": [1.0]}))
