import os
from pathlib import Path

# Persistent compilation cache for the test session: most of the suite's time is XLA compilation, and the
# same programs (factorize, refine, the study pipelines at the test shapes) come back in every run, in both
# xdist workers and in the subprocesses and notebook kernels the tests start (they inherit the environment).
# It lives in the user's cache directory, not in the checkout, so that a fresh clone on the same machine (a
# second worktree, a CI job on a kept runner) compiles only what changed: jax keys each entry by the
# program's HLO, the compile options and the jax/jaxlib versions, so a stale entry is never used.
# SFM_JAX_TEST_CACHE=0 turns it off; SFM_JAX_TEST_CACHE=DIR puts it elsewhere; `make clean-cache` empties it.
_CACHE = os.environ.get("SFM_JAX_TEST_CACHE") or str(
    Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sfm_jax" / "test-jax"
)
_CACHE_LIMIT = 1 << 30  # bytes; past it the least recently used entries go, down to half


def _prune(path: str, limit: int = _CACHE_LIMIT) -> None:
    """Keep the cache directory under ``limit`` bytes by removing its least recently used files."""
    try:
        entries = [(e.stat().st_atime, e.stat().st_size, e.path) for e in os.scandir(path) if e.is_file()]
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    if total <= limit:
        return
    for _, size, name in sorted(entries):
        if total <= limit // 2:
            break
        try:
            os.remove(name)
            total -= size
        except OSError:  # another worker removed it first
            pass


if _CACHE != "0":
    os.makedirs(_CACHE, exist_ok=True)
    if "PYTEST_XDIST_WORKER" not in os.environ:  # the controller prunes once per session
        _prune(_CACHE)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

# Tests are dominated by XLA compilation, not by running the programs: LLVM optimisation level 0 cuts the
# CPU time of a compile-heavy test by about 30% (measured: the paraperspective factorization gradient test,
# 35.0 s -> 24.7 s of CPU), and XLA's classic loop emitters instead of its MLIR fusion emitters cut that of
# tests/test_flow.py by another third (the library's QUICK_COMPILE_OPTIONS, sfm_jax/runtime.py, applied to
# every program: under grad, vmap and a user's jit too). The programs compute the same operations; only their
# speed and the rounding of LLVM's instruction selection change.
# SFM_JAX_TEST_FAST_COMPILE=0 compiles with XLA's defaults instead.
_FLAGS = os.environ.get("XLA_FLAGS", "")
if os.environ.get("SFM_JAX_TEST_FAST_COMPILE", "1") != "0":
    if "xla_backend_optimization_level" not in _FLAGS:
        _FLAGS += " --xla_backend_optimization_level=0"
    if "xla_cpu_use_fusion_emitters" not in _FLAGS:
        _FLAGS += " --xla_cpu_use_fusion_emitters=false"
    os.environ["XLA_FLAGS"] = _FLAGS.strip()

import jax  # noqa: E402

if _CACHE != "0":  # in case jax was imported (and read its environment) before this file
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "standard")

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "default", deadline=None, max_examples=20, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("ci", deadline=None, max_examples=20, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci" if os.environ.get("CI") else "default")


# Scheduling over the two xdist workers of `make test` (-n 2 --dist loadgroup --no-loadscope-reorder): the
# tests of one module form one group and run on one worker, as with --dist loadfile (module fixtures and the
# programs compiled in that process are reused), except that each notebook re-execution is a group of its own
# (each starts its own kernel and compiles on its own). Groups go to the workers in collection order, so the
# longest go first (longest-processing-time first: the two workers finish close together). FIRST lists them,
# slowest first, by the sum of their tests' durations on a cold cache (2026-12-16, 447 tests; the notebooks in
# quick mode): retune it when files grow. Groups not listed keep their order after them.
FIRST = (
    "test_refine.py",
    "test_lowrank.py",
    "notebook:experiment_design",
    "test_missing_data.py",
    "test_flow.py",
    "test_factorization.py",
    "test_tracking.py",
    "test_cli.py",
    "test_sensitivity.py",
    "notebook:noise_study",
    "test_metric.py",
    "notebook:kanatani_flow",
    "test_synthetic.py",
    "test_rotations.py",
    "notebook:hotel",
    "test_bundle.py",
    "test_metrics.py",
    "notebook:factorization_methods",
    "test_studies.py",
    "test_uniqueness.py",
    "notebook:mirror_and_uniqueness",
)


def _group(item) -> str:
    mark = item.get_closest_marker("xdist_group")
    if mark is not None:
        return mark.args[0] if mark.args else mark.kwargs.get("name", "default")
    if getattr(item, "originalname", None) == "test_notebook_runs":
        return f"notebook:{item.callspec.id}"
    return item.path.name  # the test module


def pytest_configure(config):
    # registered by pytest-xdist when it is loaded; also here, for runs with -p no:xdist
    config.addinivalue_line("markers", "xdist_group(name): tests of one group run on one xdist worker")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(FIRST)}
    groups = {}
    for item in items:
        name = _group(item)
        groups[item.nodeid] = name
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(name))
    items.sort(key=lambda item: rank.get(groups[item.nodeid], len(FIRST)))
