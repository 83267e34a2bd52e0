"""The study runner: a pipeline vmapped over trials, jitted once, chunked to memory, sharded over devices."""

from __future__ import annotations

import math
import os
import time
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import ArrayLike, PRNGKeyArray, UInt32

from ..runtime import uses_compilation_cache

__all__ = ["run"]


def _avals(jaxpr) -> int:
    """A bound on the bytes a jaxpr materialises: the sum of the sizes of every intermediate value."""
    total = 0
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            aval = getattr(v, "aval", None)
            shape = getattr(aval, "shape", None)
            dtype = getattr(aval, "dtype", None)
            if shape is not None and dtype is not None:
                try:
                    total += int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
                except TypeError:  # extended dtypes (PRNG keys)
                    total += 8 * int(np.prod(shape, dtype=np.int64))
        for param in eqn.params.values():
            for sub in param if isinstance(param, tuple | list) else (param,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    total += _avals(inner)
    return total


def _device_memory(device) -> int:
    try:
        stats = device.memory_stats() or {}
    except Exception:  # pragma: no cover - backends without memory stats
        stats = {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    try:
        host = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        host = 8 << 30
    return int(host) // max(1, len(jax.local_devices()))


_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Compiled programs per pipeline object (held weakly: an entry dies with its pipeline), then per key."""


def trial_keys(num_trials: int, seed: int = 0) -> PRNGKeyArray:
    """``(num_trials,)`` PRNG keys for :func:`run`: ``jax.random.split(jax.random.key(seed), num_trials)``."""
    if isinstance(num_trials, bool) or not isinstance(num_trials, int | np.integer) or num_trials < 1:
        raise ValueError(f"`trial_keys(num_trials=...)` must be an int >= 1; got {num_trials!r}")
    return jax.random.split(jax.random.key(int(seed)), int(num_trials))


@uses_compilation_cache
def run(
    pipeline: Callable[..., Any],
    keys: PRNGKeyArray | UInt32[ArrayLike, "N 2"] | int,
    *args,
    chunk_size: int | None = None,
    memory_fraction: float = 0.25,
    max_chunks: int | None = 8,
    progress: bool = True,
    desc: str = "trials",
    # jax exports Device as a variable (`Device = xla_client.Device`): type checkers reject it in annotations
    devices: Sequence[jax.Device] | None = None,  # pyright: ignore[reportInvalidTypeForm]
    timings: dict | None = None,
) -> Any:
    """Evaluate ``pipeline(key, *args)`` for every trial: vmapped, jitted once, chunked and sharded.

    Args:
        pipeline: ``(key, *per_trial_args) -> pytree`` of arrays for ONE trial (unbatched). Use
            ``throw=False`` in the solvers and return their ``result``; never raise on numerical failure.
            Pass the same function object again to reuse the compiled program.
        keys: ``(N,)`` PRNG keys (typed or raw ``uint32 (N, 2)``), e.g. :func:`trial_keys`.
        *args: per-trial arguments, arrays with leading axis N (e.g. depth, noise level, object index).
        chunk_size: trials per compiled call (rounded up to a multiple of the device count). Default: as
            many as fit in ``memory_fraction`` of each device's memory (bounded by the sum of the sizes of
            the pipeline's intermediates), and at most ``ceil(N / max_chunks)`` so the bar advances.
        memory_fraction: fraction of device memory a chunk may use (default 0.25).
        max_chunks: lower bound on the number of chunks when ``chunk_size`` is None (None: no bound).
        progress: show a tqdm bar (on process 0).
        desc: the bar's label.
        devices: devices to shard over (default: all, ``jax.devices()``, every host's under
            ``jax.distributed``).
        timings: optional dict filled with ``compile_s`` (wall), ``compile_cpu_s`` (this process's CPU
            time while compiling, a load-independent measure), ``run_s``, ``chunk_size``, ``num_chunks``,
            ``num_devices``.

    Returns:
        The pipeline's output pytree with every leaf a NumPy array with leading axis N (on every process).
        Convert it with :meth:`Table.from_arrays`.

    Raises:
        ValueError: when ``keys`` is not an array of keys (an int is a seed elsewhere in sfm_jax, not a
            count: pass ``trial_keys(N)``), or ``keys`` and ``args`` do not share a leading axis N >= 1.
    """
    from tqdm import tqdm

    if isinstance(keys, int | np.integer):
        raise ValueError(
            f"`sj.studies.run(keys=...)` must be (N,) PRNG keys, e.g. sj.studies.trial_keys(N); got the int "
            f"{keys!r}"
        )
    keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
    typed = jnp.issubdtype(keys.dtype, jax.dtypes.prng_key)
    key_data = np.asarray(jax.random.key_data(keys) if typed else keys)
    impl = jax.random.key_impl(keys) if typed else None
    n = key_data.shape[0]
    if n < 1:
        raise ValueError(f"`run(keys=...)` must hold at least one key; got {key_data.shape}")
    host_args = [np.asarray(a) for a in args]
    for i, a in enumerate(host_args):
        if a.ndim < 1 or a.shape[0] != n:
            raise ValueError(
                f"`run(args[{i}]=...)` must have leading axis {n} (one entry per key); got {a.shape}"
            )

    devices = list(jax.devices() if devices is None else devices)
    ndev = len(devices)

    def one(kd, *a):
        key = jax.random.wrap_key_data(kd, impl=impl) if typed else kd
        return pipeline(key, *a)

    batched = jax.vmap(one)

    if chunk_size is None:
        example = [key_data[0]] + [a[0] for a in host_args]
        per_trial = max(1, _avals(jax.make_jaxpr(one)(*example).jaxpr))
        budget = memory_fraction * _device_memory(devices[0])
        per_device = max(1, int(budget // per_trial))
        chunk_size = per_device * ndev
        if max_chunks:
            chunk_size = min(chunk_size, math.ceil(n / max_chunks))
    chunk_size = int(max(1, min(int(chunk_size), n)))
    chunk_size = math.ceil(chunk_size / ndev) * ndev
    num_chunks = math.ceil(n / chunk_size)
    padded = num_chunks * chunk_size

    def pad(x):
        if x.shape[0] == padded:
            return x
        return np.concatenate([x, np.repeat(x[-1:], padded - x.shape[0], axis=0)], axis=0)

    key_data = pad(key_data)
    host_args = [pad(a) for a in host_args]

    mesh = Mesh(np.array(devices), ("trials",))
    sharding = NamedSharding(mesh, P("trials"))
    in_specs = [
        jax.ShapeDtypeStruct((chunk_size, *x.shape[1:]), x.dtype, sharding=sharding)
        for x in [key_data, *host_args]
    ]
    cache_key = (typed, str(impl), tuple((s.shape, str(s.dtype)) for s in in_specs), tuple(devices))
    try:
        programs = _COMPILED.setdefault(pipeline, {})
    except TypeError:  # not weakly referenceable: compile without caching
        programs = {}
    bar = tqdm(total=n, desc=desc, unit="trial", disable=not progress or jax.process_index() != 0)
    t0 = time.perf_counter()
    c0 = time.process_time()
    compiled = programs.get(cache_key)
    if compiled is None:
        bar.set_postfix_str("compiling (one program)")
        compiled = jax.jit(batched, in_shardings=sharding, out_shardings=sharding).lower(*in_specs).compile()
        if len(programs) > 8:
            programs.clear()
        programs[cache_key] = compiled
    compile_s = time.perf_counter() - t0
    compile_cpu_s = time.process_time() - c0
    bar.set_postfix_str("")

    def put(x, start):
        block = x[start : start + chunk_size]
        return jax.make_array_from_callback(block.shape, sharding, lambda idx: block[idx])

    outs = []
    t1 = time.perf_counter()
    for c in range(num_chunks):
        start = c * chunk_size
        out = compiled(*[put(x, start) for x in [key_data, *host_args]])
        if jax.process_count() > 1:  # pragma: no cover - needs several hosts
            from jax.experimental import multihost_utils

            out = multihost_utils.process_allgather(out, tiled=True)
        out = jax.tree_util.tree_map(np.asarray, jax.device_get(out))
        outs.append(out)
        bar.update(min(chunk_size, n - start))
    run_s = time.perf_counter() - t1
    bar.close()
    result = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0)[:n], *outs)
    if timings is not None:
        timings.update(
            compile_s=compile_s,
            compile_cpu_s=compile_cpu_s,
            run_s=run_s,
            chunk_size=chunk_size,
            num_chunks=num_chunks,
            num_devices=ndev,
        )
    return result
