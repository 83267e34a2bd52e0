"""Process-wide settings (compilation cache, OpenBLAS threads) and the hot programs' compile options.

Nothing here runs on import. The entry points use a persistent compilation cache unless the user opted out
(:func:`use_default_compilation_cache`: ``SFM_JAX_CACHE=0``, or :func:`disable_compilation_cache`), and
respect a cache the user configured; the OpenBLAS thread count changes a shared library's thread pool, so the
caller opts in; the command line and the benchmarks call both. The solvers that factorise through LAPACK
(``refine``, ``bundle_adjust``) scope the BLAS threads for their call with :func:`scoped_blas_threads`, which
restores the previous counts after, as threadpoolctl's context does.
:func:`cpu_compiler_options` only concerns
the programs that the package compiles itself.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import glob
import math
import os
import threading
from collections.abc import Iterator

from ._program_cache import CachedProgram, accepted_marker, program_dir, set_default_directory

__all__ = [
    "default_cache_dir",
    "disable_compilation_cache",
    "enable_compilation_cache",
    "use_default_compilation_cache",
    "limit_blas_threads",
    "blas_threads",
    "scoped_blas_threads",
    "CPU_COMPILER_OPTIONS",
    "cpu_compiler_options",
    "jit_with_cpu_options",
    "QUICK_COMPILE_OPTIONS",
    "QUICK_COMPILE_MAX_ELEMENTS",
    "jit_quick_when_small",
    "filter_jit_quick_when_small",
    "jit_stored",
    "filter_jit_stored",
    "stores_small_programs",
    "program_directory",
    "uses_compilation_cache",
]

#: XLA:CPU compile options of the package's hot programs (``bundle_adjust``'s solve, ``track``'s frame scan).
#: jaxlib 0.10's XLA:CPU hands reductions and some dots to YNNPACK library fusions, which on these programs'
#: many small reductions (per-feature window sums, the LM model decrease) cost more than they save: without
#: them one LM step on BAL problem-49 and a 15 x 15 / 3-level hotel track take less time, in interleaved
#: A/Bs (benchmarks/README.md).
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


#: XLA:CPU compile options of programs compiled for a small problem (:func:`jit_quick_when_small`): LLVM
#: at ``-O0``, XLA's classic loop emitters instead of its MLIR fusion emitters, and the LLVM module kept
#: whole (no split for parallel code generation: at ``-O0`` the split costs more than it overlaps; the
#: masked ``factorize`` of the example compiles in about 15% less CPU). On a small problem the
#: compilation, several times shorter this way, dominates the wait, and the slower code costs less than it
#: saves (``benchmarks/compile.py``); on large problems the optimized code pays back its compile time, so
#: these apply only up to :data:`QUICK_COMPILE_MAX_ELEMENTS`.
QUICK_COMPILE_OPTIONS = {
    "xla_backend_optimization_level": 0,
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_parallel_codegen_split_count": 1,
}

#: The size (array elements over a program's arguments) up to which :func:`jit_quick_when_small` compiles
#: with :data:`QUICK_COMPILE_OPTIONS`: about ten times the shipped example tracks' ``factorize`` call.
QUICK_COMPILE_MAX_ELEMENTS = 100_000


@functools.cache
def _accepted_options(options: tuple) -> tuple:
    """``options`` where this jaxlib and backend accept them (probed once per option set), else ``()``.

    The probe compiles a tiny program; its success is remembered beside the stored programs (an empty
    file named by the options and :mod:`sfm_jax._program_cache`'s environment key), so that a later
    process with the same jaxlib, backend and flags skips it.
    """
    import jax

    if jax.default_backend() != "cpu":
        return ()
    marker = accepted_marker(program_directory(), options)
    if marker is not None and os.path.exists(marker):
        return options
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(1.0).compile()
    except Exception:  # an XLA without the option: compile with the defaults
        return ()
    if marker is not None:
        try:
            os.makedirs(os.path.dirname(marker), exist_ok=True)
            open(marker, "a").close()
        except OSError:  # an unwritable folder: probe again next time
            pass
    return options


def cpu_compiler_options() -> tuple:
    """:data:`CPU_COMPILER_OPTIONS` as ``(name, value)`` pairs where this jaxlib and backend accept them.

    Probed once per process: empty off the CPU backend, or when this XLA does not know an option (the
    programs then compile with XLA's defaults). Options only apply to top-level ``jax.jit`` programs; a
    caller falls back to a plain jit when it is being traced.
    """
    return _accepted_options(tuple(CPU_COMPILER_OPTIONS.items()))


def _as_tuple(x) -> tuple:
    return (x,) if isinstance(x, int | str) else tuple(x)


def program_directory() -> str | None:
    """Where the package's compiled programs are stored across processes (:mod:`sfm_jax._program_cache`).

    A folder inside the compilation cache in use: the package's default one once an entry point decided
    it (:func:`use_default_compilation_cache`), else a cache the user configured; None (nothing stored)
    after ``SFM_JAX_CACHE=0`` or :func:`disable_compilation_cache`, or without a cache.
    """
    if os.environ.get("SFM_JAX_CACHE", "").lower() in CACHE_OFF:
        return None
    path = _default_cache["path"] if _default_cache["decided"] else _configured_cache_dir()
    return program_dir(path)


set_default_directory(program_directory)


def jit_stored(fun, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` whose executables are stored with the compilation cache.

    A drop-in for ``jax.jit`` on the package's own functions (:class:`sfm_jax._program_cache.CachedProgram`,
    :func:`program_directory`): a top-level call in a new process loads the stored executable instead of
    tracing, with the same results; a call under a transformation is the plain jit. ``.lower`` is the
    plain jit's.
    """
    import jax

    jitted = jax.jit(fun, **jit_kwargs)
    program = CachedProgram(
        jitted,
        fun,
        key=tuple(sorted(jit_kwargs.items())),
        static_argnums=_as_tuple(jit_kwargs.get("static_argnums", ())),
        static_argnames=_as_tuple(jit_kwargs.get("static_argnames", ())),
    )

    @functools.wraps(fun)
    def call(*args, **kwargs):
        return program(*args, **kwargs)

    call.lower = jitted.lower  # type: ignore[attr-defined]
    return call


def jit_with_cpu_options(
    fun, fallback, *, options: dict | None = None, name: str | None = None, **jit_kwargs
):
    """``fun`` compiled by ``jax.jit(**jit_kwargs)`` with :func:`cpu_compiler_options`, else ``fallback``.

    The returned callable runs the tuned program when it is called at top level; under an enclosing
    transformation (traced arguments, or a jit over closed-over data: compile options are refused on a
    nested jit), or where no option applies, it calls ``fallback`` (the same function, jitted plainly) with
    the same arguments. ``options`` replaces :data:`CPU_COMPILER_OPTIONS` (probed the same way). The tuned
    program's executables are kept per argument shapes and static values, and stored with the compilation
    cache (:class:`sfm_jax._program_cache.CachedProgram`, :func:`program_directory`), so that a new
    process loads them instead of tracing; ``name`` identifies the program there (default: ``fun``'s
    module and qualified name).
    """
    import jax
    from jax.core import Tracer

    @functools.cache
    def tuned(options: tuple):
        jitted = jax.jit(fun, compiler_options=dict(options), **jit_kwargs)
        return CachedProgram(
            jitted,
            fun,
            directory=program_directory,
            key=(options, tuple(sorted(jit_kwargs.items()))),
            static_argnums=_as_tuple(jit_kwargs.get("static_argnums", ())),
            static_argnames=_as_tuple(jit_kwargs.get("static_argnames", ())),
            name=name,
        )

    wanted = None if options is None else tuple(sorted(options.items()))

    @functools.wraps(fun)
    def call(*args, **kwargs):
        options = cpu_compiler_options() if wanted is None else _accepted_options(wanted)
        if options and not any(isinstance(x, Tracer) for x in jax.tree.leaves((args, kwargs))):
            try:
                return tuned(options)(*args, **kwargs)
            except ValueError as err:  # a nested jit (traced by an enclosing transformation)
                if "compiler_options" not in str(err):
                    raise
        return fallback(*args, **kwargs)

    return call


def jit_quick_when_small(
    fun, *, max_elements: int | None = None, large_options: dict | None = None, **jit_kwargs
):
    """``jax.jit(fun, **jit_kwargs)`` that compiles small problems with :data:`QUICK_COMPILE_OPTIONS`.

    A call whose array arguments hold at most ``max_elements`` elements in all (default
    :data:`QUICK_COMPILE_MAX_ELEMENTS`) runs the quickly compiled program; a larger one runs the plain
    jit, or the program compiled with ``large_options`` when given; one under an enclosing transformation
    runs the plain jit. The size is static (shapes), so one problem size always gets the same program and
    a pipeline that repeats a shape compiles once. The option sets differ only in rounding (LLVM's
    instruction selection), never in the algorithm.
    """
    import jax

    limit = QUICK_COMPILE_MAX_ELEMENTS if max_elements is None else int(max_elements)
    plain = jax.jit(fun, **jit_kwargs)
    quick = jit_with_cpu_options(fun, plain, options=QUICK_COMPILE_OPTIONS, **jit_kwargs)
    if large_options is not None:
        plain = jit_with_cpu_options(fun, plain, options=large_options, **jit_kwargs)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        size = 0
        for x in jax.tree.leaves((args, kwargs)):
            shape = getattr(x, "shape", None)
            if shape is not None:
                size += math.prod(shape)
        return (quick if size <= limit else plain)(*args, **kwargs)

    call.plain = plain  # type: ignore[attr-defined]
    return call


def _filtered(fun):
    """``fun`` as a function of ``(dynamic, static)``: the arrays, and the rest as a hashable pair.

    Returns ``(plain, split, joined, inner)``: ``equinox.filter_jit(fun)``; ``split(args, kwargs)`` ->
    ``(dynamic, static)`` (arrays traced, everything else static, as ``filter_jit`` splits them);
    ``joined(dynamic, static)`` -> ``(args, kwargs)``; and ``inner(dynamic, static)``, which calls ``fun``,
    to be jitted with ``static_argnums=(1,)``.
    """
    import equinox as eqx
    import jax

    plain = eqx.filter_jit(fun)

    def split(args, kwargs):
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, treedef = jax.tree.flatten(static, is_leaf=lambda x: x is None)
        return dynamic, (treedef, tuple(leaves))

    def joined(dynamic, static):
        treedef, leaves = static
        return eqx.combine(dynamic, jax.tree.unflatten(treedef, leaves))

    def inner(dynamic, static):
        args, kwargs = joined(dynamic, static)
        return fun(*args, **kwargs)

    inner.__name__ = inner.__qualname__ = getattr(fun, "__name__", "inner")  # the program's name in logs
    inner.__wrapped__ = fun  # type: ignore[attr-defined]  # what the stored program is of
    return plain, split, joined, inner


def _name(fun) -> str:
    return f"{getattr(fun, '__module__', '?')}.{getattr(fun, '__qualname__', '?')}"


def filter_jit_quick_when_small(fun, *, max_elements: int | None = None):
    """``equinox.filter_jit(fun)`` that compiles small problems with :data:`QUICK_COMPILE_OPTIONS`.

    As :func:`jit_quick_when_small`, for functions whose arguments mix arrays and static objects (the
    arrays are traced, everything else is static, as in ``filter_jit``); ``fun`` must return a pytree of
    arrays. Larger problems and calls under a transformation run ``equinox.filter_jit(fun)``.
    """
    import jax

    limit = QUICK_COMPILE_MAX_ELEMENTS if max_elements is None else int(max_elements)
    plain, split, joined, inner = _filtered(fun)

    def fallback(dynamic, static):
        args, kwargs = joined(dynamic, static)
        return plain(*args, **kwargs)

    quick = jit_with_cpu_options(
        inner, fallback, options=QUICK_COMPILE_OPTIONS, name=_name(fun), static_argnums=(1,)
    )

    @functools.wraps(fun)
    def call(*args, **kwargs):
        dynamic, static = split(args, kwargs)
        size = sum(math.prod(x.shape) for x in jax.tree.leaves(dynamic))
        if size > limit:
            return plain(*args, **kwargs)
        try:
            hash(static)
        except TypeError:  # an unhashable static argument: equinox's own handling
            return plain(*args, **kwargs)
        return quick(dynamic, static)

    return call


def filter_jit_stored(fun):
    """``equinox.filter_jit(fun)`` whose executables are stored with the compilation cache.

    As :func:`jit_stored`, for functions whose arguments mix arrays and static objects (the arrays are
    traced, everything else is static, as in ``filter_jit``); ``fun`` must return a pytree of arrays. Calls
    under a transformation, or with a static argument that cannot be hashed, run ``filter_jit(fun)``.
    """
    import jax
    from jax.core import Tracer

    plain, split, _, inner = _filtered(fun)
    program = CachedProgram(jax.jit(inner, static_argnums=(1,)), inner, name=_name(fun), static_argnums=(1,))

    @functools.wraps(fun)
    def call(*args, **kwargs):
        dynamic, static = split(args, kwargs)
        if any(isinstance(x, Tracer) for x in jax.tree.leaves(dynamic)):
            return plain(*args, **kwargs)
        try:
            hash(static)
        except TypeError:  # an unhashable static argument: equinox's own handling
            return plain(*args, **kwargs)
        return program(dynamic, static)

    return call


def uses_compilation_cache(fun):
    """Decorate a public entry point: it calls :func:`use_default_compilation_cache` before it runs.

    While it runs, with the package's own default cache (not one the user configured), JAX stores every
    program it compiles, however quickly (:func:`stores_small_programs`).
    """

    @functools.wraps(fun)
    def call(*args, **kwargs):
        use_default_compilation_cache()
        with stores_small_programs():
            return fun(*args, **kwargs)

    return call


@contextlib.contextmanager
def stores_small_programs() -> Iterator[None]:
    """JAX's persistent cache stores every program compiled in this block, in this thread.

    JAX stores only programs that took 1 s or more to compile (its default
    ``jax_persistent_cache_min_compile_time_secs``): the host-side operations and small programs of an
    entry point (bundle adjustment's gathers and scatters, ...), each compiled in tens of milliseconds,
    were compiled again in every process. Within the block the threshold is 0, through JAX's
    thread-local context of that setting, so nothing outside it changes; only with the package's default
    cache (:func:`use_default_compilation_cache`): a cache the user configured keeps the user's threshold.
    """
    if not _default_cache["ours"]:
        yield
        return
    from jax._src import config

    with config.persistent_cache_min_compile_time_secs(0.0):
        yield


#: Values of ``SFM_JAX_CACHE`` that turn the library's default compilation cache off.
CACHE_OFF = ("0", "off", "false", "no")

_default_cache = {"decided": False, "path": None, "ours": False}


def _configured_cache_dir() -> str | None:
    """JAX's current ``jax_compilation_cache_dir`` (None or empty when no cache is configured)."""
    import jax

    return getattr(jax.config, "jax_compilation_cache_dir", None)


def default_cache_dir() -> str:
    """The directory of the persistent compilation cache the package uses when none is configured.

    ``$SFM_JAX_CACHE`` when it names a directory, else ``$XDG_CACHE_HOME/sfm_jax/jax``, else
    ``~/.cache/sfm_jax/jax`` (the XDG default of ``XDG_CACHE_HOME``).
    """
    env = os.environ.get("SFM_JAX_CACHE", "")
    if env and env.lower() not in CACHE_OFF + ("1", "on", "true", "yes"):
        return env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "sfm_jax", "jax")


def enable_compilation_cache(path: str | None = None, min_compile_time_secs: float = 0.0) -> str:
    """Turn on JAX's persistent compilation cache so that a second process does not recompile.

    A process-wide JAX setting (``jax_compilation_cache_dir`` and the two size / time thresholds), made
    because the caller asked for it; the command line calls it. Library entry points call
    :func:`use_default_compilation_cache` instead, which changes less and can be opted out of.

    Args:
        path: cache directory; default: the directory the user already configured
            (``jax_compilation_cache_dir``), else :func:`default_cache_dir`.
        min_compile_time_secs: cache only programs that took at least this long to compile.

    Returns:
        The cache directory used.
    """
    import jax

    if path is None:
        path = _configured_cache_dir() or default_cache_dir()
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_secs)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _default_cache.update(decided=True, path=path)
    return path


def disable_compilation_cache() -> None:
    """Opt out of the package's default persistent compilation cache for this process.

    Call it before the first solve (or set ``SFM_JAX_CACHE=0`` in the environment): the entry points then
    never touch JAX's cache setting. Called after the package turned its default cache on, it turns that
    off again (JAX's setting back to no cache); a cache the user configured is left alone.
    """
    import jax

    if _default_cache["path"] is not None and _configured_cache_dir() == _default_cache["path"]:
        from jax._src import compilation_cache

        jax.config.update("jax_compilation_cache_dir", None)
        compilation_cache.reset_cache()
    _default_cache.update(decided=True, path=None, ours=False)


def use_default_compilation_cache() -> str | None:
    """Use a persistent compilation cache for the package's programs unless the user opted out (once).

    Called by every public entry point that compiles (:func:`sfm_jax.factorize`, :func:`sfm_jax.refine`,
    :func:`sfm_jax.bundle_adjust`, :func:`sfm_jax.reconstruct_robust`, :func:`sfm_jax.reject_outliers`,
    :func:`sfm_jax.lowrank.low_rank`, :func:`sfm_jax.flow.fit`, :func:`sfm_jax.uniqueness.analyze`, the
    :mod:`sfm_jax.sensitivity` and :mod:`sfm_jax.studies` runners, ...; :func:`uses_compilation_cache`):
    the first call in a process decides, the others return at once. Opt-out, and what it changes:

    * ``SFM_JAX_CACHE=0`` (also ``off``, ``false``, ``no``) or :func:`disable_compilation_cache`: nothing
      is changed, nothing is written.
    * a cache the user configured (``jax_compilation_cache_dir``, e.g. ``JAX_COMPILATION_CACHE_DIR``) is
      used as it is: nothing is changed.
    * otherwise JAX's ``jax_compilation_cache_dir`` is set, for the rest of the process, to
      :func:`default_cache_dir` (``$SFM_JAX_CACHE``, ``$XDG_CACHE_HOME/sfm_jax/jax`` or
      ``~/.cache/sfm_jax/jax``), announced once on the ``sfm_jax`` logger: INFO where the user named the
      place (``SFM_JAX_CACHE`` or ``XDG_CACHE_HOME``), WARNING (shown on stderr by default) where the
      cache falls back to the home directory. This is the one process
      setting an entry point changes: a cache only stores compiled programs, keyed by their HLO, compile
      options and the jax/jaxlib versions, so it never changes a result; JAX's thresholds for what is
      stored are left at their defaults, except that while an entry point runs, programs of any compile
      time are stored (:func:`stores_small_programs`, thread-local). An unwritable directory means no
      cache (logged), not an error.

    Returns:
        The cache directory in use, or None.
    """
    if _default_cache["decided"]:
        return _default_cache["path"]
    import logging

    import jax

    _default_cache["decided"] = True
    if os.environ.get("SFM_JAX_CACHE", "").lower() in CACHE_OFF:
        return None
    configured = _configured_cache_dir()
    if configured:
        _default_cache["path"] = configured
        return configured
    path = default_cache_dir()
    log = logging.getLogger("sfm_jax")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        log.warning("sfm_jax: no persistent compilation cache (%s)", err)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    _default_cache.update(path=path, ours=True)
    # In the home directory without the user having named a place: said on stderr (WARNING reaches
    # Python's last-resort handler when logging is not configured), once per process.
    in_home = path == os.path.join(os.path.expanduser("~"), ".cache", "sfm_jax", "jax")
    log.log(
        logging.WARNING if in_home else logging.INFO,
        "sfm_jax: compiled programs are cached in %s (SFM_JAX_CACHE=DIR moves it, =0 turns it off)",
        path,
    )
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

    XLA:CPU runs Cholesky and LU through scipy's OpenBLAS, whose threads compete with XLA's own: a BAL
    problem-49 Cholesky solve is faster with one OpenBLAS thread than with one per core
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
