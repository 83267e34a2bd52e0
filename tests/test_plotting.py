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


def _distant_reconstruction():
    """A hand-made distant scene: points of radius 0.01 around the origin, cameras 1 away on a path."""
    import jax.numpy as jnp

    import sfm_jax as sj

    rng = np.random.default_rng(0)
    F, P = 8, 20
    pts = 0.01 * rng.normal(size=(P, 3))
    ang = np.linspace(0, 0.5, F)
    R = np.stack([[[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]] for a in ang])
    pos = -R[:, 2] * 1.0  # t_f = -z_f k_f with depth 1
    return sj.Reconstruction(
        rotations=jnp.asarray(R), positions=jnp.asarray(pos), points=jnp.asarray(pts), depths=jnp.ones(F),
        M=jnp.zeros((2 * F, 3)), T=jnp.zeros(2 * F), singular_values=jnp.ones(3), Q=jnp.eye(3),
        result=sj.RESULTS.successful, model="paraperspective",
    )


def test_figures_display_in_ipython_without_pyplot():
    """A returned figure renders as PNG in IPython even before any pyplot call (issue 16)."""
    IPython = pytest.importorskip("IPython")
    from IPython.core.formatters import PNGFormatter

    fig = plotting.fig5(_fake_fig5())
    png = PNGFormatter()(fig)  # what Jupyter's display machinery calls for image/png
    assert isinstance(png, bytes) and png.startswith(b"\x89PNG")
    assert IPython is not None
    views = plotting.plot_views(_distant_reconstruction())
    assert PNGFormatter()(views).startswith(b"\x89PNG")


def test_views_frame_a_distant_scene_and_state_units(tmp_path):
    fig = plotting.plot_views(_distant_reconstruction(), tmp_path / "v.png")
    top, side = fig.axes[0], fig.axes[1]
    insets = [a for ax in (top, side) for a in ax.child_axes if a.get_title() == "points"]
    assert len(insets) == 2  # the two scene panels each frame the points in an inset
    for inset in insets:
        x0, x1 = inset.get_xlim()
        assert x1 - x0 < 0.2  # zoomed on the points (radius 0.01), not the camera path (size ~1)
    assert "first frame's depth is 1" in fig._suptitle.get_text()
    labels = top.get_legend_handles_labels()[1]
    assert "camera centres" in labels and "first frame" in labels and "viewing direction k_f" in labels
