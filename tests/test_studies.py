import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax import studies

ROOT = Path(__file__).resolve().parents[1]


def _toy(key, scale):
    x = scale * jax.random.normal(key, (3,))
    result = sj.RESULTS.where(x[0] > 0, sj.RESULTS.successful, sj.RESULTS.not_converged)
    return {"x": x, "norm": jnp.linalg.norm(x), "result": result}


def test_run_matches_plain_vmap_and_records_failures():
    keys = jax.random.split(jax.random.key(1), 13)
    scale = np.linspace(1.0, 2.0, 13)
    timings = {}
    out = studies.run(_toy, keys, scale, chunk_size=4, progress=False, timings=timings)
    ref = jax.vmap(_toy)(keys, jnp.asarray(scale))
    np.testing.assert_allclose(out["x"], ref["x"], rtol=1e-14)
    assert out["x"].shape == (13, 3) and isinstance(out["norm"], np.ndarray)
    assert timings["num_chunks"] == 4 and timings["chunk_size"] == 4
    table = studies.Table.from_arrays(out)
    assert table.columns == ["norm", "result", "x[0]", "x[1]", "x[2]"]
    expected = np.where(np.asarray(ref["x"][:, 0]) > 0, "successful", "not_converged")
    assert list(table["result"]) == list(expected)
    assert len(table) == 13


def test_run_default_chunking_and_key_arrays():
    with pytest.raises(ValueError, match="trial_keys"):
        studies.run(lambda k: jax.random.uniform(k), 5, progress=False)
    out = studies.run(lambda k: jax.random.uniform(k), studies.trial_keys(5), progress=False)
    assert out.shape == (5,)
    raw = jax.random.key_data(jax.random.split(jax.random.key(0), 5))
    out_raw = studies.run(lambda k: jax.random.uniform(jax.random.wrap_key_data(k)), raw, progress=False)
    np.testing.assert_array_equal(out, out_raw)


def test_run_bad_input():
    with pytest.raises(ValueError, match="leading axis 4"):
        studies.run(_toy, jax.random.split(jax.random.key(0), 4), np.ones(3), progress=False)


def test_table_roundtrip(tmp_path):
    t = studies.Table(
        {
            "method": np.array(["a", "b", "a"]),
            "depth": [3.0, 5.0, 3.0],
            "err": [0.1, np.nan, 0.3],
            "n": [1, 2, 3],
        },
        meta={"seed": 0, "inf": float("inf")},
    )
    text = t.to_csv(tmp_path / "sub" / "t.csv")
    assert text.splitlines()[0] == "method,depth,err,n"
    back = studies.Table.from_csv(tmp_path / "sub" / "t.csv")
    np.testing.assert_array_equal(back["n"], [1, 2, 3])
    np.testing.assert_allclose(back["err"], [0.1, np.nan, 0.3])
    assert list(back["method"]) == ["a", "b", "a"]
    data = json.loads(t.to_json(tmp_path / "t.json"))
    assert data["rows"][1]["err"] is None and data["meta"]["inf"] is None
    back = studies.Table.from_json(tmp_path / "t.json")
    np.testing.assert_allclose(back["err"], [0.1, np.nan, 0.3])
    md = str(t)
    assert md.startswith("| method") and "nan" in md and len(md.splitlines()) == 5
    assert len(t.where(method="a")) == 2 and t.unique("method") == ["a", "b"]
    with pytest.raises(ValueError, match="equal lengths"):
        studies.Table({"a": [1, 2], "b": [1]})


def test_table_pandas_roundtrip():
    pd = pytest.importorskip("pandas")
    t = studies.Table(
        {"method": np.array(["a", "b", "a"]), "depth": [3.0, 5.0, 3.0], "err": [0.1, np.nan, 0.3],
         "n": [1, 2, 3], "ok": [True, False, True]},
        meta={"seed": 0},
    )
    df = t.to_pandas()
    assert isinstance(df, pd.DataFrame) and list(df.columns) == t.columns and df.attrs == {"seed": 0}
    assert df["n"].dtype.kind == "i" and df["ok"].dtype.kind == "b"
    np.testing.assert_allclose(df["err"].to_numpy(), [0.1, np.nan, 0.3])
    assert df.groupby("method")["depth"].mean().to_dict() == {"a": 3.0, "b": 5.0}
    back = studies.Table.from_pandas(df, meta={"extra": 1})
    assert back.columns == t.columns and back.meta == {"seed": 0, "extra": 1}
    assert back["method"].dtype.kind == "U" and list(back["method"]) == ["a", "b", "a"]
    np.testing.assert_array_equal(back["n"], t["n"])
    np.testing.assert_allclose(back["err"], t["err"])
    assert back.to_csv() == t.to_csv()
    sub = studies.Table.from_pandas(df[df["method"] == "a"])  # a filtered frame: its index is dropped
    assert len(sub) == 2 and list(sub["n"]) == [1, 3]


def test_summarize_skips_failures():
    t = studies.Table(
        {
            "method": ["m", "m", "m", "n"],
            "depth": [3.0, 3.0, 3.0, 3.0],
            "rotation": [1.0, 3.0, 100.0, 2.0],
            "shape": [1.0, 1.0, 1.0, 1.0],
            "xy_offset": [1.0, 1.0, 1.0, 1.0],
            "z_offset": [np.nan, np.nan, np.nan, 1.0],
            "result": ["successful", "successful", "not_converged", "successful"],
        }
    )
    s = studies.summarize(t)
    assert s["trials"].tolist() == [3, 1] and s["failed"].tolist() == [1, 0]
    assert s["rotation"].tolist() == [2.0, 2.0]
    assert np.isnan(s["z_offset"][0])


def test_sharded_over_two_cpu_devices(tmp_path):
    script = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        from sfm_jax import studies
        assert jax.device_count() == 2, jax.devices()
        def pipe(key, s):
            return {"y": s * jax.random.normal(key, (2,)), "dev": jnp.zeros(())}
        keys = jax.random.split(jax.random.key(3), 7)
        t = {}
        out = studies.run(pipe, keys, np.arange(7.0), chunk_size=3, progress=False, timings=t)
        ref = jax.vmap(pipe)(keys, jnp.arange(7.0))
        np.testing.assert_allclose(out["y"], ref["y"], rtol=1e-14)
        assert t["num_devices"] == 2 and t["chunk_size"] == 4 and t["num_chunks"] == 2, t
        print("OK")
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "OK" in proc.stdout


def test_fig6_small():
    kw = dict(
        trials=2,
        depths=(5.0, 60.0),
        noise_levels=(0.0, 2.0),
        objects=("cube", "sphere"),
        num_frames=20,
        num_points=20,
        progress=False,
    )
    table = studies.fig6(**kw)
    assert len(table) == 2 * 2 * 2 * 2
    assert set(table["method"]) == {"paraperspective"}
    assert set(table["result"]) == {"successful"}
    assert table.columns[:5] == ["object", "depth", "noise_px", "trial", "method"]
    for e in studies.ERRORS:
        assert np.all(np.isfinite(table[e])) and np.all(table[e] >= 0)
    s = studies.summarize(table, ("noise_px", "depth"))
    far = {row["noise_px"]: row for row in s.where(depth=60.0).rows()}
    # Far away the error is driven by the noise (section 6.4): noiseless data gives much smaller errors.
    assert far[0.0]["rotation"] < 0.3 * far[2.0]["rotation"]
    assert far[0.0]["shape"] < far[2.0]["shape"]
    # The same seed reproduces the same table (the compiled program is reused).
    again = studies.fig6(**kw)
    np.testing.assert_array_equal(again["shape"], table["shape"])
    assert again.meta["compile_s"] < table.meta["compile_s"] or table.meta["compile_s"] == 0


def test_study_bad_options():
    with pytest.raises(ValueError, match="trials"):
        studies.fig6(trials=0, progress=False)
    with pytest.raises(ValueError, match="depths"):
        studies.fig6(depths=(), progress=False)
    with pytest.raises(ValueError, match="objects"):
        studies.fig5(objects=("teapot",), progress=False)
    with pytest.raises(ValueError, match="methods"):
        studies.trial_pipeline(("bundle",))


@pytest.mark.slow
def test_fig5_findings_and_demo(tmp_path):
    # Section 6.3, 2 px noise: paraperspective far better than orthographic; refinement improves the shape.
    table = studies.fig5(trials=2, depths=(3.0, 60.0), objects=("cube",), progress=False)
    assert set(table["method"]) == set(studies.METHODS)
    s = {(r["method"], r["depth"]): r for r in studies.summarize(table).rows()}
    for d in (3.0, 60.0):
        assert s[("paraperspective", d)]["rotation"] < 0.5 * s[("orthographic", d)]["rotation"]
        assert s[("paraperspective", d)]["shape"] < s[("orthographic", d)]["shape"]
    assert s[("paraperspective", 3.0)]["rotation"] < 0.5 * s[("scaled_orthographic", 3.0)]["rotation"]
    assert s[("paraperspective+refine", 3.0)]["shape"] < 0.5 * s[("paraperspective", 3.0)]["shape"]
    assert np.isnan(s[("orthographic", 3.0)]["z_offset"])
    text = studies.demo(tmp_path / "out", trials=1, progress=False, plot=sj.plotting.fig5)
    assert "paraperspective+refine" in text and "| method" in text
    for name in ("fig5.csv", "fig5_summary.csv", "fig5.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    back = studies.Table.from_csv(tmp_path / "out" / "fig5.csv")
    assert len(back) == 3 * 6 * 1 * len(studies.METHODS)
