"""sfm_jax.runtime: the OpenBLAS threads are opt-in (the CLI opts in); the compilation cache is opt-out."""

import sfm_jax as sj
from sfm_jax import cli, runtime


def test_limit_blas_threads_reads_the_environment(monkeypatch):
    seen = []
    monkeypatch.setattr(runtime.ctypes, "CDLL", lambda lib: seen.append(lib) or _FakeLib(seen))
    monkeypatch.setenv("SFM_JAX_BLAS_THREADS", "3")
    runtime._openblas.cache_clear()  # the libraries are looked up once per process
    try:
        count = runtime.limit_blas_threads()
    finally:
        runtime._openblas.cache_clear()
    libs = [s for s in seen if isinstance(s, str)]
    assert libs and count == len(libs)
    assert [n for n in seen if isinstance(n, int)] == [3] * len(libs)


class _FakeLib:
    def __init__(self, seen):
        self.seen = seen

    def scipy_openblas_set_num_threads(self, n):
        self.seen.append(n)

    def scipy_openblas_get_num_threads(self):
        return 1


def test_the_command_line_opts_in(monkeypatch, capsys):
    calls = []
    monkeypatch.setenv("SFM_JAX_NO_CACHE", "1")
    monkeypatch.setattr(runtime, "limit_blas_threads", lambda n=None: calls.append(n) or 0)
    cli.main(["analyze", str(sj.data.example_path())])
    capsys.readouterr()
    assert calls == [None]


def test_cpu_compiler_options_are_accepted_here_and_change_no_result(monkeypatch):
    """The hot programs' compile options (no YNNPACK fusions) compile on this XLA and leave tracks unchanged.

    Independent check: the same track with the options switched off (the plain jit) agrees to float32
    rounding, and the options are really in use (the probe returns them on the CPU backend).
    """
    import jax
    import numpy as np

    from sfm_jax import tracking

    if jax.default_backend() == "cpu":
        assert runtime.cpu_compiler_options() == tuple(runtime.CPU_COMPILER_OPTIONS.items())
    seq = tracking.homography_sequence(6, (96, 72), noise=0.0, blur=0.7, seed=3)
    images = seq.images.astype(np.float32)
    tuned = tracking.track(images, max_features=40, window=7, levels=2)
    monkeypatch.setattr(runtime, "cpu_compiler_options", lambda: ())
    plain = tracking.track(images, max_features=40, window=7, levels=2)
    assert np.array_equal(tuned.mask, plain.mask)
    assert tuned.mask.sum() > 100
    np.testing.assert_allclose(tuned.pixels[tuned.mask], plain.pixels[plain.mask], atol=1e-3)


_CACHE_CHILD = r"""
import json, os, sys
import jax
jax.config.update("jax_enable_x64", True)
if sys.argv[1] == "user":
    jax.config.update("jax_compilation_cache_dir", os.environ["USER_DIR"])
import sfm_jax as sj
from sfm_jax import runtime
if sys.argv[1] == "disabled":
    runtime.disable_compilation_cache()
ex = sj.data.load_example()
sj.factorize(ex.normalized(fill=0.0), "orthographic", throw=False)  # an entry point with a small program
print(json.dumps({"dir": jax.config.jax_compilation_cache_dir}))
"""


def _cache_child(mode, tmp_path, **env):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    full = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "SFM_JAX_CACHE")}
    full.update(env, XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONPATH=str(root))
    out = subprocess.run(
        [sys.executable, "-c", _CACHE_CHILD, mode],
        env=full,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])["dir"]


def test_entry_points_use_a_cache_under_xdg_unless_opted_out(tmp_path):
    """The default cache is in $XDG_CACHE_HOME/sfm_jax/jax; SFM_JAX_CACHE=0 and
    disable_compilation_cache() leave JAX's setting alone; a user's own cache directory is respected."""
    import os

    default = _cache_child("default", tmp_path)
    assert default == str(tmp_path / "xdg" / "sfm_jax" / "jax")
    assert os.path.isdir(default)
    assert _cache_child("default", tmp_path, SFM_JAX_CACHE="0") is None
    assert _cache_child("disabled", tmp_path) is None
    user = str(tmp_path / "mine")
    assert _cache_child("user", tmp_path, USER_DIR=user) == user


def test_a_cache_in_the_home_directory_is_announced_on_stderr(tmp_path):
    """Without SFM_JAX_CACHE or XDG_CACHE_HOME the cache goes to ~/.cache/sfm_jax/jax, said on stderr."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k not in ("SFM_JAX_CACHE", "XDG_CACHE_HOME")}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    root = str(Path(__file__).resolve().parents[1])
    env.update(HOME=str(tmp_path), PYTHONPATH=root)
    code = "import sfm_jax as sj; print(sj.runtime.use_default_compilation_cache())"

    def run():
        return subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=root, timeout=300
        )

    out = run()
    assert out.returncode == 0, out.stderr[-2000:]
    where = str(tmp_path / ".cache" / "sfm_jax" / "jax")
    assert out.stdout.strip() == where
    assert f"compiled programs are cached in {where}" in out.stderr
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")  # a place the user named: INFO, not on stderr
    out = run()
    assert out.returncode == 0 and "cached in" not in out.stderr
