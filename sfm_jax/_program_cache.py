"""Compiled programs kept across processes: a new process loads a program's executable instead of tracing it.

JAX's persistent compilation cache is keyed by the lowered program (its HLO), so a process that finds a
program there still traces and lowers it first: for the package's larger programs (the missing-data
factorization, the refiner, the tracker's frame scan) that Python work takes 1 to 3 s, several times the
call itself. :class:`CachedProgram` keys a compiled program instead by what decides it before tracing:

* the package's source (a hash of its ``.py`` files) and the versions of Python, jax, jaxlib, equinox,
  optimistix, lineax, jaxtyping and numpy;
* the backend (platform, its version, the devices' kinds and count), ``XLA_FLAGS``, the machine and its CPU's
  model and instruction-set flags;
* JAX's trace-time settings (``jax_enable_x64`` among them: the same tuple of settings that ``jax.jit``
  keys its own trace cache by);
* the program's name, its compile options and ``jax.jit`` options, the values of its static arguments
  and the tree structure, shapes, dtypes and weak types of its array arguments.

The first call of a program with a new key in a process traces, lowers and compiles it
(``jax.jit(...).lower(...).compile()``, by XLA rather than from JAX's cache: :func:`_compile_afresh`) and
writes the executable to ``<compilation cache>/sfm_jax-programs/<key hash>.program``, where the
compilation cache is the one the package uses (:func:`sfm_jax.runtime.program_directory`); a later
process with the same key
deserializes it (``jax.experimental.serialize_executable``) and calls it without tracing. The executable is
the one that was compiled, so its results are bitwise those of the traced program. Within a process each
key's executable is kept, and later calls run it directly.

When nothing is stored, and what is used instead:

* calls under a transformation (tracer arguments: ``grad``, ``vmap``, a user's ``jit``), with
  ``jax_disable_jit``, with arrays on several devices or not on the default device, or with static
  arguments that cannot be hashed: the plain ``jax.jit`` call;
* programs with host callbacks, ordered effects or hoisted constants, functions that close over values
  (no key sees those), static values without a stable text form (an object printed with its address),
  backends other than XLA:CPU, or a cache directory that cannot be written: compiled (through JAX's
  cache) and kept for the process only;
* no compilation cache (``SFM_JAX_CACHE=0``, :func:`sfm_jax.runtime.disable_compilation_cache`): the same,
  nothing is read or written.

An entry is written to a temporary file in the same directory and renamed into place, so a reader never
sees part of one; an entry that does not load (truncated, from another build, or for another key: the key
is stored in the entry and compared) is ignored and rewritten. Past :data:`MAX_BYTES` in all, the least
recently used entries are removed (those of a former package source go first). Loading an entry runs
machine code that it holds, as JAX's own cache does: the directory must be as trusted as the package.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import io
import logging
import os
import pickle
import re
import secrets
import threading
import zlib
from collections.abc import Callable
from typing import Any

__all__ = ["CachedProgram", "accepted_marker", "program_dir", "set_default_directory", "default_directory"]

#: The layout of a stored entry; part of every key.
FORMAT = 1

#: Folder of the stored programs inside the compilation cache directory.
SUBDIR = "sfm_jax-programs"

_log = logging.getLogger("sfm_jax")
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_PYTHON_SCALARS = (bool, int, float, complex)


def program_dir(cache_dir: str | None) -> str | None:
    """The folder of the stored programs for the compilation cache ``cache_dir`` (None: no cache)."""
    return None if not cache_dir else os.path.join(cache_dir, SUBDIR)


def accepted_marker(folder: str | None, options: tuple) -> str | None:
    """The file in ``folder`` whose presence says that this XLA accepts the compile ``options`` (or None)."""
    if not folder or not _on_cpu():
        return None
    text = repr((_environment(), "accepted compile options", options))
    return os.path.join(folder, "accepted-" + hashlib.sha256(text.encode()).hexdigest()[:32])


_DIRECTORY: list[Callable[[], str | None]] = []


def set_default_directory(directory: Callable[[], str | None]) -> None:
    """Name the function that gives the folder of the programs made without a ``directory``.

    :mod:`sfm_jax.runtime` sets it on import (the package's compilation cache); until then such programs
    are kept for the process only.
    """
    _DIRECTORY[:] = [directory]


def default_directory() -> str | None:
    """The folder that :func:`set_default_directory` named, or None."""
    return _DIRECTORY[0]() if _DIRECTORY else None


@functools.cache
def _source_hash() -> str:
    """sha256 of the package's ``.py`` files (paths and contents): a changed source is a new key."""
    root = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                digest.update(os.path.relpath(path, root).encode() + b"\0")
                with open(path, "rb") as f:
                    digest.update(f.read() + b"\0")
    return digest.hexdigest()


def _cpu_features() -> str:
    """The host CPU's model and instruction-set flags, as the OS reports them ("" where it does not).

    XLA:CPU compiles for the host's instruction sets, so an executable made on one CPU may not run on
    another (a cache folder on a disk that several machines share): the flags are part of every key.
    """
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
    except OSError:  # not Linux: the processor name, where the OS gives one
        import platform

        return platform.processor()
    wanted = ("model name", "flags", "Features", "CPU implementer", "CPU part")
    seen = {}
    for line in lines:
        name, _, value = line.partition(":")
        name = name.strip()
        if name in wanted and name not in seen:
            seen[name] = " ".join(sorted(value.split()))
    return repr(sorted(seen.items()))


@functools.cache
def _environment() -> str:
    """The text of everything outside a call that decides its executable (see the module docstring)."""
    import importlib.metadata
    import platform
    import sys

    import jax

    versions = []
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "lineax", "jaxtyping", "numpy"):
        try:
            versions.append((dist, importlib.metadata.version(dist)))
        except importlib.metadata.PackageNotFoundError:  # pragma: no cover
            versions.append((dist, None))
    backend = jax.devices()[0].client
    devices = tuple(d.device_kind for d in jax.devices())
    return repr(
        (
            FORMAT,
            _source_hash(),
            sys.version,
            tuple(versions),
            backend.platform,
            backend.platform_version,
            devices,
            os.environ.get("XLA_FLAGS", ""),
            platform.machine(),
            platform.processor(),
            _cpu_features(),
        )
    )


@functools.cache
def _on_cpu() -> bool:
    """Whether the default backend is XLA:CPU: the one backend whose loaded executables are tested here."""
    import jax

    return jax.default_backend() == "cpu"


def _jit_disabled() -> bool:
    from jax._src import config

    return bool(config.disable_jit.value)


def _trace_state_clean() -> bool:
    from jax._src import core

    return core.trace_state_clean()


def _trace_context():
    from jax._src import config

    return config.trace_context()


def _stable_text(value) -> str | None:
    """``repr(value)``, or None when it names a memory address (then not the same in another process)."""
    text = repr(value)
    return None if _ADDRESS.search(text) else text


def _static_positions(fun, argnums, argnames) -> tuple[frozenset, frozenset]:
    """The static positional indices and keyword names as ``jax.jit`` resolves them (each gives the other)."""
    nums, names = set(argnums), set(argnames)
    try:
        params = list(inspect.signature(fun).parameters.values())
    except (TypeError, ValueError):  # pragma: no cover
        return frozenset(nums), frozenset(names)
    for i, p in enumerate(params):
        positional = p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
        if positional and p.name in names:
            nums.add(i)
        if positional and i in nums and p.kind != p.POSITIONAL_ONLY:
            names.add(p.name)
    return frozenset(nums), frozenset(names)


class CachedProgram:
    """``jitted`` (a ``jax.jit`` of ``fun``) whose executables are kept per key, and across processes.

    Calling it is calling ``jitted``: the same arguments, the same results (the same executable). See the
    module docstring for the key, for where entries go and for when the plain ``jitted`` call is made.

    Args:
        jitted: ``jax.jit(fun, **jit_kwargs)``, with any compile options.
        fun: the Python function it compiles (its module and name identify the program).
        directory: returns the folder for stored entries, or None for none (called at each key's first
            call); default :func:`default_directory`.
        key: what else tells this program apart from others of ``fun`` (compile options, ``jax.jit``
            options): hashable, with a stable ``repr``.
        static_argnums: ``jitted``'s static positional arguments.
        static_argnames: ``jitted``'s static keyword arguments.
        name: the program's name in keys (default ``fun``'s module and qualified name).
    """

    def __init__(
        self,
        jitted: Callable,
        fun: Callable,
        *,
        directory: Callable[[], str | None] | None = None,
        key: Any = (),
        static_argnums: tuple[int, ...] = (),
        static_argnames: tuple[str, ...] = (),
        name: str | None = None,
    ):
        self.jitted = jitted
        self.directory = directory or default_directory
        self.name = name or f"{getattr(fun, '__module__', '?')}.{getattr(fun, '__qualname__', repr(fun))}"
        self.key = key
        self.static_argnums, self.static_argnames = _static_positions(fun, static_argnums, static_argnames)
        # a closure's behaviour depends on what it closed over, which no key can see: process-only (a
        # wrapper names the function it calls as ``__wrapped__``, which is then the one checked)
        inner = inspect.unwrap(fun)
        self.persistent = getattr(inner, "__closure__", None) is None and _stable_text(key) is not None
        self.programs: dict = {}

    def _split(self, args, kwargs):
        dyn_args = tuple(a for i, a in enumerate(args) if i not in self.static_argnums)
        static = tuple((i, a) for i, a in enumerate(args) if i in self.static_argnums)
        dyn_kwargs = {k: v for k, v in kwargs.items() if k not in self.static_argnames}
        static += tuple(sorted((k, v) for k, v in kwargs.items() if k in self.static_argnames))
        return dyn_args, dyn_kwargs, static

    def __call__(self, *args, **kwargs):
        """Run the program on ``args`` and ``kwargs`` (as ``jitted(*args, **kwargs)``)."""
        import jax

        if _jit_disabled() or not _trace_state_clean():  # under a trace: jax.jit decides
            return self.jitted(*args, **kwargs)
        dyn_args, dyn_kwargs, static = self._split(args, kwargs)
        leaves, treedef = jax.tree.flatten((dyn_args, dyn_kwargs))
        avals = _avals(leaves)
        if avals is None:  # tracers, arrays on other devices, unsupported leaves: jax.jit decides
            return self.jitted(*args, **kwargs)
        key = (static, treedef, avals, _trace_context())
        try:
            compiled = self.programs.get(key)
        except TypeError:  # an unhashable static argument: jax.jit's own error or handling
            return self.jitted(*args, **kwargs)
        if compiled is None:
            compiled = self._load_or_compile(key, args, kwargs)
            self.programs[key] = compiled
        return compiled(*dyn_args, **dyn_kwargs)

    def _disk_key(self, key) -> str | None:
        static, treedef, avals, context = key
        parts = [_stable_text(static), _stable_text(self.key), str(treedef)]
        if any(p is None for p in parts) or _ADDRESS.search(parts[2]):
            return None
        context = _ADDRESS.sub("", repr(context))
        return repr((_environment(), self.name, parts, avals, context))

    def _path(self, key) -> tuple[str, str] | None:
        if not self.persistent or not _on_cpu():
            return None
        folder = self.directory()
        text = self._disk_key(key) if folder else None
        if text is None or folder is None:
            return None
        return os.path.join(folder, hashlib.sha256(text.encode()).hexdigest() + ".program"), text

    def _load_or_compile(self, key, args, kwargs):
        where = self._path(key)
        if where is not None:
            compiled = _load(*where, key[1])
            if compiled is not None:
                return compiled
        lowered = self.jitted.lower(*args, **kwargs)
        if where is None:
            return lowered.compile()
        compiled = _compile_afresh(lowered)
        _store(compiled, *where)
        return compiled


_AFRESH_LOCK = threading.Lock()


def _compile_afresh(lowered):
    """``lowered.compile()``, compiled by XLA here and now: an executable that serializes whole.

    An executable that JAX loaded from its persistent cache does not serialize whole (XLA:CPU keeps no
    object code of a loaded one: the copy fails with "Function ... not found"), and JAX's in-memory memo of
    compilations may return such a one for the same program and options. So the programs stored here
    bypass both: JAX's persistent cache is off for this one compilation (JAX decides once per process
    whether its cache is used, so that decision is reset around it and the thread-local
    ``jax_enable_compilation_cache=False`` applies to it alone), and one more compile option, set to XLA's
    default (keep no IR in the executable), gives it a memo key of its own. The cost: after a change of
    the key (a new package source, new versions) such a program is compiled again rather than found in
    JAX's cache.
    """
    from jax._src import compilation_cache, config

    with _AFRESH_LOCK:
        compilation_cache.reset_cache()
        try:
            with config.enable_compilation_cache(False):
                return lowered.compile({"xla_embed_ir_in_executable": False})
        finally:
            compilation_cache.reset_cache()


def _avals(leaves) -> tuple | None:
    """``(shape, dtype, weak_type)`` of each leaf; None when one is not a plain array on the default device.

    None for a tracer, an array on several or other devices, or an object that ``jax.jit`` would reject.
    """
    import jax
    import numpy as np
    from jax.core import Tracer

    device = None
    out = []
    for x in leaves:
        if isinstance(x, jax.Array):
            if isinstance(x, Tracer):
                return None
            devices = x.sharding.device_set
            if len(devices) != 1:
                return None
            if device is None:
                device = jax.devices()[0]
            if next(iter(devices)) != device:
                return None
            out.append((x.shape, str(x.dtype), bool(getattr(x, "weak_type", False))))
        elif isinstance(x, np.ndarray | np.generic):
            out.append((x.shape, str(x.dtype), False))
        elif isinstance(x, _PYTHON_SCALARS):
            out.append(((), type(x).__name__, True))
        else:
            return None
    return tuple(out)


def _sentinels() -> dict:
    """Module-level sentinel objects found in pytree aux data, compared by identity (pickled by name)."""
    from equinox._module import _flatten

    return {"equinox.MISSING": _flatten.MISSING}


class _TreePickler(pickle.Pickler):
    """Pickles an output tree structure, with its sentinels by name (they must unpickle to themselves)."""

    def persistent_id(self, obj):  # noqa: D102
        for name, sentinel in _sentinels().items():
            if obj is sentinel:
                return name
        return None


class _TreeUnpickler(pickle.Unpickler):
    def persistent_load(self, pid):  # noqa: D102
        return _sentinels()[pid]


@functools.cache
def _prepare_runtime() -> None:
    """What lowering a program sets up before it runs, and a loaded executable needs too.

    XLA:CPU's LAPACK kernels (Cholesky, eigh, SVD, ...) find their LAPACK routines through function
    pointers that jaxlib fills in when it first lowers such an operation; an executable that is loaded
    without lowering would call through unset pointers (a crash), so they are filled in first.
    """
    from jax._src.lax import linalg

    linalg.initialize_lapack()


def _load(path: str, text: str, in_tree):
    """The executable stored at ``path`` for the key ``text``, or None (missing, damaged, another key)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    try:
        from jax.experimental.serialize_executable import deserialize_and_load

        version, stored_text, payload, out_tree = pickle.loads(zlib.decompress(data))
        if version != FORMAT or stored_text != text:
            return None
        out_tree = _TreeUnpickler(io.BytesIO(out_tree)).load()
        _prepare_runtime()
        compiled = deserialize_and_load(payload, in_tree, out_tree)
        os.utime(path)  # used: the last to be pruned
        return compiled
    except Exception as err:
        _log.debug("sfm_jax: ignoring the stored program %s (%s)", path, err)
        return None


def _serializable(compiled) -> bool:
    """Whether the executable stands alone: no host callbacks, effects, kept objects or hoisted constants."""
    unloaded = getattr(compiled._executable, "_unloaded_executable", None)
    if unloaded is None:
        return False
    for field in ("host_callbacks", "ordered_effects", "keepalive"):
        if getattr(unloaded, field, None):
            return False
    params = getattr(compiled, "_params", None)
    return not getattr(params, "const_args", None)


#: Most bytes the stored programs may take; past it the least recently used go, down to half.
MAX_BYTES = 1 << 30


def _prune(folder: str, limit: int = MAX_BYTES) -> None:
    """Keep ``folder`` under ``limit`` bytes: entries of old keys (a former package source) pile up."""
    try:
        entries = [(e.stat().st_mtime, e.stat().st_size, e.path) for e in os.scandir(folder) if e.is_file()]
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    if total <= limit:
        return
    for _, size, path in sorted(entries):
        if total <= limit // 2:
            break
        try:
            os.remove(path)
            total -= size
        except OSError:  # removed by another process first
            pass


def _store(compiled, path: str, text: str) -> None:
    """Write ``compiled`` for the key ``text`` to ``path`` atomically; skip silently when it cannot be."""
    if not _serializable(compiled):
        return
    tmp = None
    try:
        from jax.experimental.serialize_executable import serialize

        payload, _, out_tree = serialize(compiled)
        tree = io.BytesIO()
        _TreePickler(tree, protocol=pickle.HIGHEST_PROTOCOL).dump(out_tree)
        data = pickle.dumps((FORMAT, text, payload, tree.getvalue()), protocol=pickle.HIGHEST_PROTOCOL)
        data = zlib.compress(data, 1)  # XLA:CPU object code: about a quarter of the size, read back in ms
        folder = os.path.dirname(path)
        os.makedirs(folder, exist_ok=True)
        # a new name in the same folder (the umask's permissions, as the compilation cache's files), then
        # renamed over the entry: a reader sees the old entry, none, or the whole new one
        tmp = os.path.join(folder, f".tmp-{os.getpid()}-{secrets.token_hex(8)}.program")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
        tmp = None
        _prune(folder)
    except Exception as err:  # an unwritable folder, an executable that does not serialize
        _log.debug("sfm_jax: not storing the program %s (%s)", path, err)
    finally:
        if tmp is not None:
            try:
                os.remove(tmp)
            except OSError:
                pass
