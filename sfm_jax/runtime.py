"""Process-wide settings (compilation cache, OpenBLAS threads) and the hot programs' compile options.

Nothing here runs on import: the two process settings change the whole process (JAX configuration, a shared
library's thread pool), so the caller opts in; the command line and the benchmarks call both. The solvers
that factorise through LAPACK (``refine``, ``bundle_adjust``) scope the BLAS threads for their call with
:func:`scoped_blas_threads`, which restores the previous counts after, as threadpoolctl's context does.
:func:`cpu_compiler_options` only concerns the programs that the package compiles itself.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import glob
import os
import threading
from collections.abc import Iterator

__all__ = [
    "enable_compilation_cache",
    "limit_blas_threads",
    "blas_threads",
    "scoped_blas_threads",
    "CPU_COMPILER_OPTIONS",
    "cpu_compiler_options",
    "jit_with_cpu_options",
]

#: XLA:CPU compile options of the package's hot programs (``bundle_adjust``'s solve, ``track``'s frame scan).
#: jaxlib 0.10's XLA:CPU hands reductions and some dots to YNNPACK library fusions, which on these programs'
#: many small reductions (per-feature window sums, the LM model decrease) cost more than they save: without
#: them one LM step on BAL problem-49 took 3-12% less CPU and a 15 x 15 / 3-level hotel track 12-16% less
#: wall time, in interleaved A/Bs (benchmarks/README.md).
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.cache
def cpu_compiler_options() -> tuple:
    """:data:`CPU_COMPILER_OPTIONS` as ``(name, value)`` pairs where this jaxlib and backend accept them.

    Probed once per process: empty off the CPU backend, or when this XLA does not know an option (the
    programs then compile with XLA's defaults). Options only apply to top-level ``jax.jit`` programs; a
    caller falls back to a plain jit when it is being traced.
    """
    import jax

    if jax.default_backend() != "cpu":
        return ()
    try:
        jax.jit(lambda x: x + 1, compiler_options=CPU_COMPILER_OPTIONS).lower(1.0).compile()
    except Exception:  # an XLA without the option: compile with the defaults
        return ()
    return tuple(CPU_COMPILER_OPTIONS.items())


def jit_with_cpu_options(fun, fallback, **jit_kwargs):
    """``fun`` compiled by ``jax.jit(**jit_kwargs)`` with :func:`cpu_compiler_options`, else ``fallback``.

    The returned callable runs the tuned program when it is called at top level; under an enclosing
    transformation (traced arguments, or a jit over closed-over data: compile options are refused on a
    nested jit), or where no option applies, it calls ``fallback`` (the same function, jitted plainly) with
    the same arguments.
    """
    import jax
    from jax.core import Tracer

    @functools.cache
    def tuned(options: tuple):
        return jax.jit(fun, compiler_options=dict(options), **jit_kwargs)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        options = cpu_compiler_options()
        if options and not any(isinstance(x, Tracer) for x in jax.tree.leaves((args, kwargs))):
            try:
                return tuned(options)(*args, **kwargs)
            except ValueError as err:  # a nested jit (traced by an enclosing transformation)
                if "compiler_options" not in str(err):
                    raise
        return fallback(*args, **kwargs)

    return call


def enable_compilation_cache(path: str | None = None, min_compile_time_secs: float = 0.0) -> str:
    """Turn on JAX's persistent compilation cache so that a second process does not recompile.

    Args:
        path: cache directory; default ``$SFM_JAX_CACHE`` or ``~/.cache/sfm_jax/jax``.
        min_compile_time_secs: cache only programs that took at least this long to compile.

    Returns:
        The cache directory used.
    """
    import jax

    if path is None:
        path = os.environ.get(
            "SFM_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "sfm_jax", "jax")
        )
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_secs)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


@functools.cache
def _openblas() -> tuple:
    """``(set, get)`` thread-count functions of each scipy-bundled OpenBLAS (loaded once; empty without)."""
    try:
        import scipy
    except ImportError:  # pragma: no cover
        return ()
    base = os.path.dirname(scipy.__file__)
    found = []
    for lib in sorted(glob.glob(base + ".libs/libscipy_openblas*.so*")):
        try:
            handle = ctypes.CDLL(lib)
        except OSError:  # pragma: no cover
            continue
        for suffix in ("", "64_"):
            set_fn = getattr(handle, "scipy_openblas_set_num_threads" + suffix, None)
            get_fn = getattr(handle, "scipy_openblas_get_num_threads" + suffix, None)
            if set_fn is not None and get_fn is not None:
                found.append((set_fn, get_fn))
                break
    return tuple(found)


def _default_threads(n: int | None) -> int:
    return int(os.environ.get("SFM_JAX_BLAS_THREADS", "1")) if n is None else int(n)


def blas_threads() -> tuple[int, ...]:
    """The current thread count of each OpenBLAS that JAX's CPU LAPACK calls use (empty without scipy)."""
    return tuple(int(get()) for _, get in _openblas())


_SCOPE_LOCK = threading.RLock()


@contextlib.contextmanager
def scoped_blas_threads(n: int | None = None) -> Iterator[None]:
    """Limit the OpenBLAS threads of JAX's CPU LAPACK calls for a block, and restore them after.

    XLA:CPU runs Cholesky and LU through scipy's OpenBLAS, whose threads compete with XLA's own: on 2 cores
    a BAL problem-49 Cholesky solve took 0.69 s with one OpenBLAS thread and 1.25 s with its default two
    (benchmarks/bundle.py). ``refine`` and ``bundle_adjust`` run inside this context and wait for their
    result before leaving it, so that the whole solve runs with the limit and no process setting is left
    changed (threadpoolctl's ``threadpool_limits`` scopes the same way). Under a user's ``jit`` the call
    only traces; the compiled program then runs with the process's setting.

    Args:
        n: the thread count inside the block; default ``$SFM_JAX_BLAS_THREADS``, else 1.
    """
    libs = _openblas()
    n = _default_threads(n)
    with _SCOPE_LOCK:
        before = [int(get()) for _, get in libs]
        for (set_fn, _), count in zip(libs, before, strict=True):
            if count != n:
                set_fn(n)
        try:
            yield
        finally:
            for (set_fn, get_fn), count in zip(libs, before, strict=True):
                if int(get_fn()) != count:
                    set_fn(count)


def limit_blas_threads(n: int | None = None) -> int:
    """Set the thread count of the OpenBLAS that JAX's CPU LAPACK calls use, for the whole process.

    For the command line and scripts (``refine`` and ``bundle_adjust`` already scope the limit to their
    call, :func:`scoped_blas_threads`): on a loaded machine OpenBLAS threads collapse (a 360 x 360
    Cholesky took 0.5 s with 2 threads under load, 1 ms with one).

    Args:
        n: the thread count; default ``$SFM_JAX_BLAS_THREADS``, else 1.

    Returns:
        The number of libraries whose thread count was set (0 without scipy).
    """
    n = _default_threads(n)
    for set_fn, _ in _openblas():
        set_fn(n)
    return len(_openblas())
