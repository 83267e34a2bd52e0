import os
from pathlib import Path

# Persistent compilation cache for the test session: most of the suite's time is XLA compilation, and the
# same programs (factorize, refine, the study pipelines at the test shapes) come back in every run, in both
# xdist workers and in the subprocesses and notebook kernels the tests start (they inherit the environment).
# SFM_JAX_TEST_CACHE=0 turns it off; SFM_JAX_TEST_CACHE=DIR puts it elsewhere. `make clean` removes it.
_ROOT = Path(__file__).resolve().parents[1]
_CACHE = os.environ.get("SFM_JAX_TEST_CACHE") or str(_ROOT / ".pytest_cache" / "jax")
if _CACHE != "0":
    os.makedirs(_CACHE, exist_ok=True)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

# Tests are dominated by XLA compilation, not by running the programs: LLVM optimisation level 0 cuts the
# CPU time of a compile-heavy test by about 30% (measured: the paraperspective factorization gradient test,
# 35.0 s -> 24.7 s of CPU). The programs compute the same IEEE operations; only their speed changes.
# SFM_JAX_TEST_FAST_COMPILE=0 compiles with XLA's default optimisation instead.
_FLAGS = os.environ.get("XLA_FLAGS", "")
if os.environ.get("SFM_JAX_TEST_FAST_COMPILE", "1") != "0" and "xla_backend_optimization_level" not in _FLAGS:
    os.environ["XLA_FLAGS"] = (_FLAGS + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402

if _CACHE != "0":  # in case jax was imported (and read its environment) before this file
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "standard")

from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "default", deadline=None, max_examples=20, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("ci", deadline=None, max_examples=20, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci" if os.environ.get("CI") else "default")
