"""Monte Carlo studies at scale: a sharded, chunked, vmapped study runner and the paper's Figs. 5 and 6.

The runner
----------
:func:`run` evaluates a pipeline ``pipeline(key, *args) -> pytree`` over many PRNG keys (and per-trial
arguments) as **one** compiled program: the pipeline is ``jax.vmap``-ed over a chunk of trials and
``jax.jit``-ed with the chunk sharded over every JAX device (``jax.sharding.NamedSharding`` on a 1-D mesh
``("trials",)`` of ``jax.devices()``, so under ``jax.distributed`` the trials spread over every host's
devices too). Chunks are sized to memory (a bound on the bytes one trial needs, from its jaxpr, against a
fraction of the device memory), the last chunk is padded so nothing recompiles, and a ``tqdm`` bar shows
progress. Pipelines must not raise on numerical failure: call the solvers with ``throw=False`` and return
their ``result`` (a :class:`~sfm_jax.RESULTS` item or its integer code); :class:`Table` turns the codes into
the member names, so failures are counted, not raised.

On one CPU a single device is the right choice: jaxlib's LAPACK kernels already spread a vmapped batch over
the cores. Forcing several host devices (``--xla_force_host_platform_device_count=N`` with N at least the
number of CPUs) makes jaxlib 0.10.2 deadlock in those kernels; if you need it, set ``PJRT_NPROC`` to at least
2 N before JAX starts (``benchmarks/README.md`` has the details).

The output is the pipeline's pytree with every leaf a NumPy array with a leading trial axis, which
:meth:`Table.from_arrays` turns into a table (no pandas needed): :meth:`Table.to_csv`,
:meth:`Table.to_json`, :meth:`Table.to_markdown` (also ``str(table)``); :meth:`Table.to_pandas` and
:meth:`Table.from_pandas` convert to and from a ``pandas.DataFrame`` when pandas is installed.

Several hosts
-------------
Under ``jax.distributed`` (one process per host or per GPU, ``jax.distributed.initialize()`` called first)
:func:`run` shards every chunk over the devices of all processes and gathers the outputs, so every process
returns the same full result. Only process 0 should write files: guard writes with
``jax.process_index() == 0`` (:func:`demo` and the ``sfm-jax study`` / ``demo`` commands do). See the docs
page "Studies on many hosts" for a SLURM example.

The paper's studies (Poelman & Kanade 1997, section 6)
------------------------------------------------------
* :func:`fig5`: rotation, shape, X-Y offset and Z offset errors (section 6.2) against object depth for
  orthographic, scaled orthographic and paraperspective factorization, paraperspective followed by
  perspective refinement, and refinement started from the true solution (section 6.3), 2 px noise.
* :func:`fig6`: paraperspective errors against depth for noise of 0 to 4 px (section 6.4).
* :func:`demo`: the main job (``make demo``): a small Fig. 5 study in under a minute, with the table,
  the CSV and a Fig. 5-like PNG.

Both figure functions return one row per trial and method (a :class:`Table`); :func:`summarize` averages
them per method and depth (over the successful trials), as the paper's figures do.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ._results import RESULTS

__all__ = [
    "ERRORS",
    "METHODS",
    "Table",
    "demo",
    "fig5",
    "fig6",
    "result_names",
    "run",
    "summarize",
    "trial_pipeline",
]

METHODS = (
    "orthographic",
    "scaled_orthographic",
    "paraperspective",
    "paraperspective+refine",
    "truth+refine",
)
"""The five methods of Fig. 5: the three factorizations, paraperspective followed by perspective
refinement (section 5), and perspective refinement started from the true solution (the paper's "best one
could hope to achieve")."""

ERRORS = ("rotation", "shape", "xy_offset", "z_offset")
"""The four error measures of section 6.2 (radians for rotation; object sizes for the others)."""

_CPU_REFINE_CHUNK = 4
"""Trials per device and chunk for studies with refinement on CPU (see :func:`fig5`)."""

_RESULT_NAMES = tuple(sorted(RESULTS._name_to_item, key=lambda n: int(RESULTS._name_to_item[n]._value)))


def result_names(codes) -> np.ndarray:
    """Names of :class:`~sfm_jax.RESULTS` members (``"successful"``, ...) for an array of integer codes."""
    codes = np.asarray(codes).astype(int)
    return np.array(_RESULT_NAMES, dtype=object)[codes].astype(str)


# ----------------------------------------------------------------------------------------------------
# Table
# ----------------------------------------------------------------------------------------------------


class Table:
    """A column table of equal-length 1-D NumPy arrays (no pandas dependency).

    ``table["depth"]`` is a column, ``len(table)`` the number of rows, ``table.columns`` the ordered
    names, ``table.meta`` a dict of extra information (timings, the study's parameters) that
    :meth:`to_json` keeps.
    """

    def __init__(self, columns: Mapping[str, Any], meta: Mapping[str, Any] | None = None):
        """Build a table from a mapping of names to equal-length 1-D arrays (or sequences)."""
        cols = {}
        n = None
        for name, values in columns.items():
            arr = np.asarray(values)
            if arr.ndim != 1:
                raise ValueError(f"`Table(columns=...)` column {name!r} must be 1-D; got shape {arr.shape}")
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise ValueError(
                    f"`Table(columns=...)` columns must have equal lengths; {name!r} has {arr.shape[0]}, "
                    f"expected {n}"
                )
            cols[str(name)] = arr
        self._cols = cols
        self.meta = dict(meta or {})

    # -- construction --------------------------------------------------------------------------------
    @classmethod
    def from_arrays(cls, outputs: Any, meta: Mapping[str, Any] | None = None) -> Table:
        """A table from a runner output: a (nested) mapping or eqx.Module of arrays with a leading trial axis.

        Nested names are joined with ``"."``; trailing axes become columns ``name[i]``; a
        :class:`~sfm_jax.RESULTS` item becomes a column of member names.
        """
        cols: dict[str, np.ndarray] = {}

        def add(prefix, value):
            if isinstance(value, eqx._enum.EnumerationItem):
                cols[prefix] = result_names(np.asarray(value._value))
                return
            if isinstance(value, Mapping):
                items = value.items()
            elif isinstance(value, eqx.Module):
                items = ((f, getattr(value, f)) for f in value.__dataclass_fields__)
            else:
                if value is None or isinstance(value, str):
                    return
                arr = np.asarray(value)
                if arr.ndim == 1:
                    cols[prefix] = arr
                else:
                    flat = arr.reshape(arr.shape[0], -1)
                    for i, idx in enumerate(np.ndindex(*arr.shape[1:])):
                        cols[f"{prefix}[{','.join(map(str, idx))}]"] = flat[:, i]
                return
            for k, v in items:
                add(f"{prefix}.{k}" if prefix else str(k), v)

        add("", outputs)
        return cls(cols, meta)

    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> Table:
        """Read a table written by :meth:`to_csv` (numeric columns come back as floats or ints)."""
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
        header, body = rows[0], rows[1:]
        cols = {}
        for j, name in enumerate(header):
            raw = [r[j] for r in body]
            for conv in (int, float):
                try:
                    cols[name] = np.array([conv(x) for x in raw])
                    break
                except ValueError:
                    continue
            else:
                cols[name] = np.array(raw, dtype=str)
        return cls(cols)

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> Table:
        """Read a table written by :meth:`to_json`."""
        with open(path) as fh:
            data = json.load(fh)
        rows = data["rows"]
        names = data.get("columns") or (list(rows[0]) if rows else [])
        cols = {n: np.array([np.nan if r[n] is None else r[n] for r in rows]) for n in names}
        return cls(cols, data.get("meta"))

    @classmethod
    def from_pandas(cls, frame: Any, meta: Mapping[str, Any] | None = None) -> Table:
        """A table from a ``pandas.DataFrame`` (its index is dropped; ``frame.attrs`` becomes ``meta``).

        Text columns (pandas ``object`` or string dtype) become NumPy string arrays, like the columns of
        :func:`fig5`'s tables; numeric and boolean columns keep their dtype. ``meta`` given here is merged
        over ``frame.attrs``.
        """
        cols = {}
        for name in frame.columns:
            series = frame[name]
            kind = getattr(series.dtype, "kind", "O")
            if kind in "biufcmM":
                cols[str(name)] = series.to_numpy()
            else:
                cols[str(name)] = np.asarray(series.astype(str).to_numpy(), dtype=str)
        return cls(cols, {**dict(getattr(frame, "attrs", {}) or {}), **dict(meta or {})})

    # -- access --------------------------------------------------------------------------------------
    @property
    def columns(self) -> list[str]:
        """Column names, in order."""
        return list(self._cols)

    def __len__(self) -> int:
        """Number of rows."""
        return 0 if not self._cols else len(next(iter(self._cols.values())))

    def __getitem__(self, name: str) -> np.ndarray:
        """The column ``name``."""
        return self._cols[name]

    def __contains__(self, name: str) -> bool:
        """Whether ``name`` is a column."""
        return name in self._cols

    def where(self, mask=None, **equal) -> Table:
        """Rows where the boolean ``mask`` holds and every ``column=value`` in ``equal`` matches."""
        keep = np.ones(len(self), bool) if mask is None else np.asarray(mask, bool)
        for name, value in equal.items():
            keep = keep & (self._cols[name] == value)
        return Table({k: v[keep] for k, v in self._cols.items()}, self.meta)

    def unique(self, name: str) -> list:
        """Distinct values of a column, in order of first appearance."""
        seen = {}
        for v in self._cols[name].tolist():
            seen.setdefault(v, None)
        return list(seen)

    def rows(self) -> list[dict[str, Any]]:
        """The rows as a list of dicts of Python scalars."""
        names = self.columns
        lists = [self._cols[n].tolist() for n in names]
        return [dict(zip(names, vals, strict=True)) for vals in zip(*lists, strict=True)]

    # -- export --------------------------------------------------------------------------------------
    def to_csv(self, path: str | os.PathLike | None = None) -> str:
        """Write the table as CSV (to ``path`` if given; parent folders are created); return the text."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(self.columns)
        for row in self.rows():
            writer.writerow([_fmt_csv(v) for v in row.values()])
        text = buf.getvalue()
        _write(path, text)
        return text

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """Write ``{"columns", "rows", "meta"}`` as JSON (NaN as null); return the text."""
        rows = [{k: _json_value(v) for k, v in r.items()} for r in self.rows()]
        text = json.dumps(
            {"columns": self.columns, "rows": rows, "meta": _json_value(self.meta)}, indent=1, allow_nan=False
        )
        _write(path, text)
        return text

    def to_pandas(self) -> Any:
        """The table as a ``pandas.DataFrame`` (pandas is optional: imported here, on use).

        One column per column, in order; ``meta`` goes to ``DataFrame.attrs``. Round trip:
        ``Table.from_pandas(table.to_pandas())``.

        Raises:
            ImportError: when pandas is not installed (``pip install pandas``).
        """
        try:
            import pandas as pd
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("`Table.to_pandas()` needs pandas: pip install pandas") from err
        frame = pd.DataFrame({name: col for name, col in self._cols.items()})
        frame.attrs.update(self.meta)
        return frame

    def to_markdown(self, floatfmt: str = ".3g") -> str:
        """A GitHub-flavoured markdown table."""
        names = self.columns
        body = [[_fmt_md(v, floatfmt) for v in r.values()] for r in self.rows()]
        widths = [max([len(n)] + [len(row[j]) for row in body]) for j, n in enumerate(names)]
        lines = [
            "| " + " | ".join(n.ljust(w) for n, w in zip(names, widths, strict=True)) + " |",
            "|" + "|".join("-" * (w + 2) for w in widths) + "|",
        ]
        lines += [
            "| " + " | ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) + " |" for row in body
        ]
        return "\n".join(lines)

    def __str__(self) -> str:
        """The markdown table."""
        return self.to_markdown()

    def __repr__(self) -> str:
        """Short description."""
        return f"Table({len(self)} rows, columns={self.columns})"


def _write(path, text: str) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def _fmt_csv(v) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _fmt_md(v, floatfmt: str) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else format(v, floatfmt)
    return str(v)


def _json_value(v):
    if isinstance(v, Mapping):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_value(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# ----------------------------------------------------------------------------------------------------
# The runner
# ----------------------------------------------------------------------------------------------------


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


_COMPILED: dict[Any, Any] = {}


def run(
    pipeline: Callable[..., Any],
    keys,
    *args,
    chunk_size: int | None = None,
    memory_fraction: float = 0.25,
    max_chunks: int | None = 8,
    progress: bool = True,
    desc: str = "trials",
    devices: Sequence[jax.Device] | None = None,
    timings: dict | None = None,
) -> Any:
    """Evaluate ``pipeline(key, *args)`` for every trial: vmapped, jitted once, chunked and sharded.

    Args:
        pipeline: ``(key, *per_trial_args) -> pytree`` of arrays for ONE trial (unbatched). Use
            ``throw=False`` in the solvers and return their ``result``; never raise on numerical failure.
            Pass the same function object again to reuse the compiled program.
        keys: ``(N,)`` PRNG keys (typed or raw ``uint32 (N, 2)``), or an int N (keys split from
            ``jax.random.key(0)``).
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
        ValueError: when ``keys`` or ``args`` do not share a leading axis N >= 1.
    """
    from tqdm import tqdm

    if isinstance(keys, int):
        keys = jax.random.split(jax.random.key(0), keys)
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
    cache_key = (pipeline, typed, str(impl), tuple((s.shape, str(s.dtype)) for s in in_specs), tuple(devices))
    bar = tqdm(total=n, desc=desc, unit="trial", disable=not progress or jax.process_index() != 0)
    t0 = time.perf_counter()
    c0 = time.process_time()
    compiled = _COMPILED.get(cache_key)
    if compiled is None:
        bar.set_postfix_str("compiling (one program)")
        compiled = jax.jit(batched, in_shardings=sharding, out_shardings=sharding).lower(*in_specs).compile()
        if len(_COMPILED) > 64:
            _COMPILED.clear()
        _COMPILED[cache_key] = compiled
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


# ----------------------------------------------------------------------------------------------------
# The paper's studies
# ----------------------------------------------------------------------------------------------------


def _truth_reconstruction(scene):
    """The true shape and motion of a scene as a perspective :class:`~sfm_jax.Reconstruction` in the gauge."""
    from .reconstruction import Reconstruction
    from .sensitivity import gauge_fixed

    F = scene.rotations.shape[0]
    P_ = scene.points.shape[0]
    depths = jnp.einsum("fj,fj->f", -scene.positions, scene.rotations[:, 2, :])
    dtype = scene.tracks.dtype
    rec = Reconstruction(
        rotations=scene.rotations,
        positions=scene.positions,
        points=scene.points,
        depths=depths,
        M=jnp.zeros((2 * F, 3), dtype),
        T=jnp.zeros((2 * F,), dtype),
        singular_values=jnp.zeros((min(2 * F, P_),), dtype),
        Q=jnp.eye(3, dtype=dtype),
        result=RESULTS.successful,
        model="perspective",
    )
    return gauge_fixed(rec)


def _code(result) -> jax.Array:
    return jnp.asarray(result._value if hasattr(result, "_value") else result, jnp.int32)


@functools.lru_cache(maxsize=32)
def trial_pipeline(
    methods: tuple[str, ...] = METHODS,
    objects: tuple[str, ...] | None = None,
    num_frames: int = 60,
    num_points: int = 60,
    refine_options: tuple[tuple[str, Any], ...] = (),
) -> Callable[..., dict[str, jax.Array]]:
    """The per-trial pipeline of the section-6 studies (cached: the same arguments give the same function).

    ``pipeline(key, depth, object_index, noise_px)`` draws a :func:`sfm_jax.synthetic.poelman_kanade_scene`
    (the object chosen by a traced index through ``lax.switch``, so one program serves every object), runs
    each method with ``throw=False`` and scores it with :func:`sfm_jax.metrics.errors`.

    Args:
        methods: a sub-tuple of :data:`METHODS`, in any order.
        objects: object names (default: all of :data:`sfm_jax.synthetic.OBJECTS`).
        num_frames: F of the scenes.
        num_points: P of the scenes.
        refine_options: extra keyword arguments for :func:`sfm_jax.refine`, as ``(name, value)`` pairs.

    Returns:
        The pipeline; it returns ``{"rotation", "shape", "xy_offset", "z_offset", "result", "steps"}``,
        each of shape ``(len(methods),)`` (``result`` the integer :class:`~sfm_jax.RESULTS` code,
        ``steps`` the refiner's iteration count, 0 for the factorizations).
    """
    from . import metrics, synthetic
    from .factorization import factorize

    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(
            f"`trial_pipeline(methods=...)` must be a non-empty sub-tuple of {METHODS}; got {methods}"
        )
    objects = tuple(synthetic.OBJECTS if objects is None else objects)
    bad = [o for o in objects if o not in synthetic.OBJECTS]
    if bad or not objects:
        raise ValueError(
            f"`trial_pipeline(objects=...)` must be a non-empty sub-tuple of {synthetic.OBJECTS}; "
            f"got {objects}"
        )
    needs_refine = any(m.endswith("+refine") for m in methods)
    refine = None
    if needs_refine:
        from .refine import refine
    options = dict(refine_options)

    def make_scene(o):
        def build(key, depth, noise_px):
            return synthetic.poelman_kanade_scene(
                key, depth, noise_px, num_frames=num_frames, num_points=num_points, object=o
            )

        return build

    builders = [make_scene(o) for o in objects]

    def pipeline(key, depth, object_index, noise_px):
        if len(builders) == 1:
            scene = builders[0](key, depth, noise_px)
        else:
            scene = jax.lax.switch(object_index, builders, key, depth, noise_px)
        tracks = scene.tracks
        cache = {}

        def fact(model):
            if model not in cache:
                cache[model] = factorize(tracks, model, throw=False)
            return cache[model]

        rows = []
        for m in methods:
            if m == "paraperspective+refine":
                rec = refine(tracks, fact("paraperspective"), throw=False, **options)
            elif m == "truth+refine":
                rec = refine(tracks, _truth_reconstruction(scene), throw=False, **options)
            else:
                rec = fact(m)
            e = metrics.errors(rec, scene)
            rows.append(
                (
                    jnp.asarray(e.rotation, tracks.dtype),
                    jnp.asarray(e.shape, tracks.dtype),
                    jnp.asarray(e.xy_offset, tracks.dtype),
                    jnp.asarray(e.z_offset, tracks.dtype),
                    _code(rec.result),
                    jnp.asarray(0 if rec.stats is None else rec.stats.num_steps, jnp.int32),
                )
            )
        cols = list(zip(*rows, strict=True))
        return {
            "rotation": jnp.stack(cols[0]),
            "shape": jnp.stack(cols[1]),
            "xy_offset": jnp.stack(cols[2]),
            "z_offset": jnp.stack(cols[3]),
            "result": jnp.stack(cols[4]),
            "steps": jnp.stack(cols[5]),
        }

    return pipeline


def _study(
    *,
    methods,
    trials,
    depths,
    objects,
    noise_levels,
    seed,
    progress,
    num_frames,
    num_points,
    chunk_size,
    desc,
    refine_options=(),
) -> Table:
    from . import synthetic

    if not isinstance(trials, int) or trials < 1:
        raise ValueError(f"`trials` must be an int >= 1; got {trials!r}")
    objects = tuple(synthetic.OBJECTS if objects is None else objects)
    depths = tuple(float(d) for d in depths)
    noise_levels = tuple(float(s) for s in noise_levels)
    if not depths or min(depths) <= 0:
        raise ValueError(f"`depths` must be a non-empty sequence of positive numbers; got {depths}")
    if not noise_levels or min(noise_levels) < 0:
        raise ValueError(f"noise levels must be a non-empty sequence of numbers >= 0; got {noise_levels}")
    pipeline = trial_pipeline(tuple(methods), objects, num_frames, num_points, tuple(refine_options))
    grid = [
        (oi, d, s, t)
        for oi in range(len(objects))
        for d in depths
        for s in noise_levels
        for t in range(trials)
    ]
    obj_idx = np.array([g[0] for g in grid], np.int32)
    depth = np.array([g[1] for g in grid])
    noise = np.array([g[2] for g in grid])
    trial = np.array([g[3] for g in grid], np.int64)
    keys = jax.random.split(jax.random.key(seed), len(grid))
    if chunk_size is None and any(m.endswith("+refine") for m in methods) and jax.default_backend() == "cpu":
        # The refiner's iteration loop runs in lockstep under vmap (a chunk takes as many steps as its
        # slowest trial): on CPU small chunks are several times faster (measured: 4 trials per chunk
        # 3.5x faster than 23 or 60).
        chunk_size = _CPU_REFINE_CHUNK * jax.device_count()
    timings: dict[str, Any] = {}
    out = run(
        pipeline,
        keys,
        depth,
        obj_idx,
        noise,
        chunk_size=chunk_size,
        progress=progress,
        desc=desc,
        timings=timings,
    )
    M = len(methods)
    rep = lambda x: np.repeat(x, M)  # noqa: E731 - row-major (trial, method)
    cols = {
        "object": rep(np.array(objects, dtype=str)[obj_idx]),
        "depth": rep(depth),
        "noise_px": rep(noise),
        "trial": rep(trial),
        "method": np.tile(np.array(methods, dtype=str), len(grid)),
    }
    for name in ERRORS:
        cols[name] = out[name].reshape(-1)
    cols["result"] = result_names(out["result"].reshape(-1))
    cols["steps"] = out["steps"].reshape(-1)
    meta = {
        "methods": list(methods),
        "objects": list(objects),
        "depths": list(depths),
        "noise_px": list(noise_levels),
        "trials": trials,
        "seed": seed,
        "num_frames": num_frames,
        "num_points": num_points,
        **timings,
    }
    return Table(cols, meta)


def fig5(
    *,
    trials: int = 3,
    depths: Sequence[float] = (3, 5, 10, 20, 30, 60),
    objects: Sequence[str] | None = None,
    noise_px: float = 2.0,
    seed: int = 0,
    progress: bool = True,
    refine: bool = True,
    num_frames: int = 60,
    num_points: int = 60,
    chunk_size: int | None = None,
) -> Table:
    """The study of Poelman & Kanade 1997 Fig. 5: methods compared against object depth, 2 px noise.

    For every object (:data:`sfm_jax.synthetic.OBJECTS` by default), depth and trial, one scene of section
    6.1 is drawn and solved by each of :data:`METHODS` (without the two refinement rows when ``refine`` is
    False); errors as in section 6.2. One compiled program runs every trial (see :func:`run`).

    Args:
        trials: trials per object and depth (the paper used 3).
        depths: first-frame object depths in object sizes.
        objects: object names (default: all three).
        noise_px: image noise in pixels.
        seed: the study's PRNG seed.
        progress: show a progress bar.
        refine: include paraperspective + perspective refinement and refinement from the truth.
        num_frames: F (60 in the paper).
        num_points: P (60 in the paper).
        chunk_size: trials per compiled call (default: sized to memory, see :func:`run`; with refinement
            on CPU, 4 per device, because the refiner's loop runs in lockstep across a chunk).

    Returns:
        A :class:`Table`, one row per (object, depth, trial, method): ``object, depth, noise_px, trial,
        method, rotation, shape, xy_offset, z_offset, result, steps`` (``z_offset`` is NaN for
        orthographic; ``result`` names the :class:`~sfm_jax.RESULTS` member; ``steps`` counts the
        refiner's iterations, 0 for the factorizations). ``meta`` holds the parameters and timings.
        Average it with :func:`summarize`; draw it with :func:`sfm_jax.plotting.fig5`.
    """
    methods = METHODS if refine else METHODS[:3]
    return _study(
        methods=methods,
        trials=trials,
        depths=depths,
        objects=objects,
        noise_levels=(noise_px,),
        seed=seed,
        progress=progress,
        num_frames=num_frames,
        num_points=num_points,
        chunk_size=chunk_size,
        desc="fig5",
    )


def fig6(
    *,
    trials: int = 3,
    depths: Sequence[float] = (3, 5, 10, 20, 30, 60),
    noise_levels: Sequence[float] = (0.0, 1.0, 2.0, 3.0, 4.0),
    objects: Sequence[str] | None = None,
    seed: int = 0,
    progress: bool = True,
    num_frames: int = 60,
    num_points: int = 60,
    chunk_size: int | None = None,
) -> Table:
    """The study of Poelman & Kanade 1997 Fig. 6: paraperspective errors against depth by noise level.

    Args:
        trials: trials per object, depth and noise level.
        depths: first-frame object depths in object sizes.
        noise_levels: image noise standard deviations in pixels (the paper: 0 to 4).
        objects: object names (default: all three).
        seed: the study's PRNG seed.
        progress: show a progress bar.
        num_frames: F.
        num_points: P.
        chunk_size: trials per compiled call (default: sized to memory).

    Returns:
        A :class:`Table` like :func:`fig5`'s with ``method == "paraperspective"`` only; draw it with
        :func:`sfm_jax.plotting.fig6`.
    """
    return _study(
        methods=("paraperspective",),
        trials=trials,
        depths=depths,
        objects=objects,
        noise_levels=noise_levels,
        seed=seed,
        progress=progress,
        num_frames=num_frames,
        num_points=num_points,
        chunk_size=chunk_size,
        desc="fig6",
    )


def summarize(table: Table, by: Sequence[str] = ("method", "depth")) -> Table:
    """Average the errors per group (default: per method and depth), over the successful trials.

    The paper's figures show average errors; failed trials (``result != "successful"``) are counted in
    the ``failed`` column and left out of the means (a NaN error, e.g. orthographic Z offset, stays NaN).

    Args:
        table: a per-trial table from :func:`fig5` or :func:`fig6`.
        by: the grouping columns (e.g. ``("noise_px", "depth")`` for Fig. 6).

    Returns:
        A :class:`Table` with the ``by`` columns, ``trials``, ``failed`` and the mean of each error.
    """
    by = tuple(by)
    groups: dict[tuple, list[int]] = {}
    keys = list(zip(*[table[b].tolist() for b in by], strict=True))
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    ok = table["result"] == "successful" if "result" in table else np.ones(len(table), bool)
    cols: dict[str, list] = {b: [] for b in by}
    cols.update(trials=[], failed=[], **{e: [] for e in ERRORS if e in table})
    for k, idx in groups.items():
        idx = np.array(idx)
        good = idx[ok[idx]]
        for b, v in zip(by, k, strict=True):
            cols[b].append(v)
        cols["trials"].append(len(idx))
        cols["failed"].append(len(idx) - len(good))
        for e in ERRORS:
            if e in table:
                vals = table[e][good]
                cols[e].append(float(np.mean(vals)) if len(vals) else float("nan"))
    return Table(cols, table.meta)


def demo(out_dir: str | os.PathLike = "out", *, trials: int = 3, seed: int = 0, progress: bool = True) -> str:
    """The main job: the section-6 comparison of Poelman & Kanade 1997 (``make demo``).

    Depths 3, 5, 10, 20, 30, 60; 2 px noise; the three objects; ``trials`` trials each; every method of
    :data:`METHODS`. Writes ``fig5.csv`` (one row per trial and method), ``fig5_summary.csv`` and
    ``fig5.png`` (a Fig. 5-like plot: errors against depth, log axes) under ``out_dir`` (under
    ``jax.distributed``, on process 0 only).

    Args:
        out_dir: output folder (created).
        trials: trials per object and depth.
        seed: PRNG seed.
        progress: show a progress bar.

    Returns:
        The report to print: a markdown table of the four mean errors per method and depth, the timings
        and the paths written.
    """
    from .plotting import fig5 as plot_fig5

    out = Path(out_dir)
    t0 = time.perf_counter()
    table = fig5(trials=trials, seed=seed, progress=progress, refine=True)
    summary = summarize(table)
    if jax.process_index() == 0:  # under jax.distributed every process has the table; one writes it
        out.mkdir(parents=True, exist_ok=True)
        table.to_csv(out / "fig5.csv")
        summary.to_csv(out / "fig5_summary.csv")
        plot_fig5(table, out / "fig5.png")
    total = time.perf_counter() - t0
    m = table.meta
    failed = int(np.sum(table["result"] != "successful"))
    lines = [
        "Poelman & Kanade 1997, section 6 / Fig. 5: mean errors per method and first-frame depth",
        f"({len(m['objects'])} objects x {len(m['depths'])} depths x {trials} trials, "
        f"{m['num_frames']} frames x {m['num_points']} points, noise 2 px; rotation in radians, "
        "the others in object sizes)",
        "",
        summary.to_markdown(),
        "",
        f"failed solves: {failed} of {len(table)}",
        f"time: {total:.1f} s in all (compile {m.get('compile_s', float('nan')):.1f} s, "
        f"run {m.get('run_s', float('nan')):.1f} s on {m.get('num_devices', 1)} device(s))",
        f"wrote {out / 'fig5.csv'}, {out / 'fig5_summary.csv'}, {out / 'fig5.png'}",
    ]
    return "\n".join(lines)
