"""sfm_jax._program_cache: compiled programs stored with the compilation cache and loaded by a new process.

Independent checks: a second process's results are bitwise those of the process that traced and compiled
the program (and of a process with no cache at all), it compiles nothing for the stored program, a damaged
or foreign entry is ignored and rewritten, nothing is written when the cache is off, and transformations
(grad, vmap, a user's jit) still trace the function.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfm_jax import _program_cache, runtime

ROOT = Path(__file__).resolve().parents[1]

# factorize (orthographic, complete tracks): a small entry point whose program goes through the cache,
# with an eqx.Module result (Reconstruction, RESULTS) and an SVD (a LAPACK kernel) inside
_CHILD = r"""
import json, logging, re, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_log_compiles", True)
import numpy as np
import sfm_jax as sj

compiled = []


class _Count(logging.Handler):
    def emit(self, record):
        m = re.search(r"Finished XLA compilation of (\S+)", record.getMessage())
        if m:
            compiled.append(m.group(1))


logging.getLogger("jax").addHandler(_Count())
logging.getLogger("jax").setLevel(logging.DEBUG)
ex = sj.data.load_example()
T = np.where(ex.mask[..., None], ex.normalized(fill=0.0), ex.normalized(fill=0.0).mean(axis=1, keepdims=True))
rec = sj.factorize(T, "orthographic", throw=False)
leaves = [np.asarray(x).tolist() for x in jax.tree.leaves(rec)]
print(json.dumps({"type": type(rec).__name__, "result": sj.result_name(rec.result), "leaves": leaves,
                  "compiled": compiled}))
"""


def _child(cache: str | None, tmp_path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "SFM_JAX_CACHE")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONPATH=str(ROOT), SFM_JAX_CACHE=cache or "0")
    out = subprocess.run(
        [sys.executable, "-c", _CHILD], env=env, cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _entries(cache) -> list[Path]:
    return sorted((Path(cache) / _program_cache.SUBDIR).glob("*.program"))


def test_a_new_process_loads_the_stored_program_with_bitwise_the_same_results(tmp_path):
    cache = str(tmp_path / "cache")
    first = _child(cache, tmp_path)
    stored = _entries(cache)
    assert stored
    assert not list((Path(cache) / _program_cache.SUBDIR).glob(".tmp-*"))  # no temporary files left
    assert any("_factorize_full_impl" in name for name in first["compiled"])

    second = _child(cache, tmp_path)
    assert second["type"] == "Reconstruction" and second["result"] == "successful"
    assert second["leaves"] == first["leaves"]
    assert not any("_factorize_full_impl" in name for name in second["compiled"])  # loaded, not compiled

    plain = _child(None, tmp_path)  # no cache at all: traced and compiled as ever
    assert plain["leaves"] == first["leaves"]
    assert not (tmp_path / "xdg").exists() or not any((tmp_path / "xdg").rglob("*.program"))

    for path in stored:  # damaged entries: ignored, the program compiled again, the entries rewritten
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    damaged = _child(cache, tmp_path)
    assert damaged["leaves"] == first["leaves"]
    assert any("_factorize_full_impl" in name for name in damaged["compiled"])
    assert [p.stat().st_size for p in _entries(cache)] == [p.stat().st_size for p in stored]


def _toy(x, n, *, scale):
    return {"y": jnp.sin(x) * scale + n, "norm": jnp.linalg.norm(x)}


def _program(tmp_path, **kwargs):
    jitted = jax.jit(_toy, static_argnums=1)
    return _program_cache.CachedProgram(
        jitted, _toy, directory=lambda: str(tmp_path / "programs"), static_argnums=(1,), **kwargs
    )


def test_a_stored_entry_is_used_only_for_its_own_key(tmp_path):
    """Another static value, shape or dtype is another entry; an entry holding another key is ignored."""
    program = _program(tmp_path)
    x = jnp.linspace(0.0, 1.0, 5)
    want = _toy(x, 2, scale=3.0)
    got = program(x, 2, scale=3.0)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), got, want))
    program(x, 3, scale=3.0)
    program(x[:4], 3, scale=3.0)
    program(x.astype(jnp.float32), 3, scale=3.0)
    entries = sorted((tmp_path / "programs").glob("*.program"))
    assert len(entries) == 4

    fresh = _program(tmp_path)  # as a new process: loads from the folder
    assert np.array_equal(fresh(x, 2, scale=3.0)["y"], want["y"])
    key = next(iter(fresh.programs))
    where = fresh._path(key)
    assert where is not None
    path, text = where
    assert _program_cache._load(path, text, key[1]) is not None
    assert _program_cache._load(path, text + "another", key[1]) is None  # the key is stored and compared
    assert _program_cache._load(str(tmp_path / "missing.program"), text, key[1]) is None


def test_transformations_trace_the_function(tmp_path):
    """grad, vmap and a user's jit see tracers: the plain jit traces the function, nothing is stored."""
    program = _program(tmp_path)
    x = jnp.linspace(0.1, 1.0, 4)
    g = jax.grad(lambda x: program(x, 1, scale=2.0)["y"].sum())(x)
    np.testing.assert_allclose(g, 2.0 * np.cos(np.asarray(x)), rtol=1e-12)
    v = jax.vmap(lambda x: program(x, 1, scale=2.0)["norm"])(jnp.stack([x, 2 * x]))
    np.testing.assert_allclose(v, [np.linalg.norm(x), 2 * np.linalg.norm(x)], rtol=1e-12)
    j = jax.jit(lambda x: program(x, 1, scale=2.0)["y"])(x)
    np.testing.assert_allclose(j, 2.0 * np.sin(np.asarray(x)) + 1, rtol=1e-12)
    assert not program.programs and not (tmp_path / "programs").exists()


def test_closures_and_unstable_keys_are_kept_for_the_process_only(tmp_path):
    scale = 2.0

    def closure(x):
        return x * scale

    program = _program_cache.CachedProgram(
        jax.jit(closure), closure, directory=lambda: str(tmp_path / "programs")
    )
    assert not program.persistent
    assert float(program(jnp.float64(1.5))) == 3.0
    assert not (tmp_path / "programs").exists()
    assert not _program(tmp_path, key=object()).persistent  # a key printed with its address


def test_no_directory_means_nothing_written(tmp_path, monkeypatch):
    program = _program_cache.CachedProgram(
        jax.jit(_toy, static_argnums=1), _toy, directory=lambda: None, static_argnums=(1,)
    )
    x = jnp.ones(3)
    assert np.array_equal(program(x, 1, scale=1.0)["y"], _toy(x, 1, scale=1.0)["y"])
    monkeypatch.setenv("SFM_JAX_CACHE", "0")
    assert runtime.program_directory() is None


@pytest.mark.parametrize("kind", ["cholesky"])
def test_a_loaded_program_with_lapack_kernels_runs(tmp_path, kind):
    """LAPACK kernels need jaxlib's LAPACK pointers, which lowering sets up: a loaded program sets them up."""
    code = f"""
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from sfm_jax import _program_cache as pc
def f(a):
    s = a @ a.T + 4 * jnp.eye(4)
    return jnp.linalg.{kind}(s)
p = pc.CachedProgram(jax.jit(f), f, directory=lambda: {str(tmp_path / "programs")!r}, name="toy.{kind}")
out = p(jnp.arange(16.0).reshape(4, 4) / 16)
print(np.asarray(jax.tree.leaves(out)[-1]).sum().tolist())
"""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    runs = [
        subprocess.run(
            [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300
        )
        for _ in range(2)
    ]
    for out in runs:
        assert out.returncode == 0, out.stderr[-2000:]
    assert runs[0].stdout == runs[1].stdout


def test_the_folder_is_pruned_to_its_limit_least_recently_used_first(tmp_path):
    import time

    for i in range(6):
        (tmp_path / f"{i}.program").write_bytes(b"x" * 100)
        os.utime(tmp_path / f"{i}.program", (time.time() + i, time.time() + i))
    _program_cache._prune(str(tmp_path), limit=450)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["4.program", "5.program"]
    _program_cache._prune(str(tmp_path), limit=450)  # under the limit: nothing goes
    assert len(list(tmp_path.iterdir())) == 2


def test_jit_stored_and_filter_jit_stored_are_drop_in_jits(tmp_path, monkeypatch):
    """Same results as jax.jit / eqx.filter_jit, at top level and under grad; stored in the folder given."""
    import equinox as eqx

    monkeypatch.setattr(runtime, "program_directory", lambda: str(tmp_path / "programs"))
    _program_cache.set_default_directory(lambda: runtime.program_directory())
    try:
        stored = runtime.jit_stored(_toy, static_argnums=1)
        x = jnp.linspace(0.0, 1.0, 3)
        assert np.array_equal(
            stored(x, 2, scale=0.5)["y"], jax.jit(_toy, static_argnums=1)(x, 2, scale=0.5)["y"]
        )
        filtered = runtime.filter_jit_stored(_toy)
        want = eqx.filter_jit(_toy)(x, 2, scale=0.5)
        got = filtered(x, 2, scale=0.5)  # 2 and 0.5 are static, as in filter_jit
        assert np.array_equal(got["y"], want["y"]) and np.array_equal(got["norm"], want["norm"])
        g = jax.grad(lambda x: filtered(x, 2, scale=0.5)["norm"])(x)
        np.testing.assert_allclose(g, np.asarray(x) / np.linalg.norm(x), rtol=1e-12)
        assert len(list((tmp_path / "programs").glob("*.program"))) == 2
    finally:
        monkeypatch.undo()
        _program_cache.set_default_directory(runtime.program_directory)


def test_import_sfm_jax_imports_the_topic_modules_when_used():
    code = (
        "import sys, sfm_jax as sj\n"
        "assert 'sfm_jax.bundle' not in sys.modules and 'jax' not in sys.modules\n"
        "assert all(hasattr(sj, name) for name in sj.__all__)\n"
        "assert sj.bundle_adjust is sj.bundle.bundle_adjust and 'bundle_adjust' in dir(sj)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert out.returncode == 0, out.stderr[-2000:]


def test_another_package_source_or_version_is_another_key(tmp_path, monkeypatch):
    """The environment (package source hash, versions, backend, XLA_FLAGS) is part of every key."""
    x = jnp.ones(3)
    _program(tmp_path)(x, 1, scale=1.0)
    monkeypatch.setattr(_program_cache, "_environment", lambda: "another source")
    program = _program(tmp_path)
    assert np.array_equal(program(x, 1, scale=1.0)["y"], _toy(x, 1, scale=1.0)["y"])
    assert len(list((tmp_path / "programs").glob("*.program"))) == 2
    assert "another source" in str(program._disk_key(next(iter(program.programs))))
    assert len(_program_cache._source_hash()) == 64


def test_entry_points_store_small_programs_only_in_the_package_cache(monkeypatch):
    """With the package's default cache an entry point's block has JAX's threshold at 0; else unchanged."""
    from jax._src import config

    threshold = config.persistent_cache_min_compile_time_secs
    seen = []
    probe = runtime.uses_compilation_cache(lambda: seen.append(threshold.value))
    monkeypatch.setitem(runtime._default_cache, "decided", True)
    with threshold(2.5):  # the user's threshold
        monkeypatch.setitem(runtime._default_cache, "ours", True)
        probe()
        monkeypatch.setitem(runtime._default_cache, "ours", False)  # a cache the user configured
        probe()
        assert threshold.value == 2.5
    assert seen == [0.0, 2.5]


def test_the_key_holds_the_cpus_instruction_sets(monkeypatch):
    """An executable compiled for one CPU's instruction sets is never a hit on a CPU with others."""
    features = _program_cache._cpu_features()
    assert features in _program_cache._environment()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            text = f.read()
        names = ("flags", "Features")
        flags = next((ln for ln in text.splitlines() if ln.split(":")[0].strip() in names), "")
        if flags:  # every flag the OS lists is in the key
            assert all(flag in features for flag in flags.partition(":")[2].split())
    _program_cache._environment.cache_clear()
    monkeypatch.setattr(_program_cache, "_cpu_features", lambda: "another cpu")
    try:
        assert "another cpu" in _program_cache._environment()
    finally:
        monkeypatch.undo()
        _program_cache._environment.cache_clear()
