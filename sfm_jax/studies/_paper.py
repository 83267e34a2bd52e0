"""The studies of Poelman & Kanade 1997 section 6 (Figs. 5 and 6): tables of errors per trial and method."""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._results import RESULTS
from ._runner import run
from ._table import Table, result_names

__all__ = ["ERRORS", "METHODS", "demo", "fig5", "fig6", "summarize", "trial_pipeline"]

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


def _truth_reconstruction(scene):
    """The true shape and motion of a scene as a perspective :class:`~sfm_jax.Reconstruction` in the gauge."""
    from ..gauge import gauge_fixed
    from ..reconstruction import Reconstruction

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
    each method with ``throw=False`` and scores it with :func:`sfm_jax.evaluation.errors`.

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
    from .. import evaluation, synthetic
    from ..factorization import factorize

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
    from ..refinement import refine
    from ..solve import SolverStats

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
            e = evaluation.errors(rec, scene)
            rows.append(
                (
                    jnp.asarray(e.rotation, tracks.dtype),
                    jnp.asarray(e.shape, tracks.dtype),
                    jnp.asarray(e.xy_offset, tracks.dtype),
                    jnp.asarray(e.z_offset, tracks.dtype),
                    _code(rec.result),
                    jnp.asarray(rec.stats.num_steps if isinstance(rec.stats, SolverStats) else 0, jnp.int32),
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
    from .. import synthetic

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
        # slowest trial): on CPU small chunks waste fewer of those steps (benchmarks/studies.py).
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


def demo(
    out_dir: str | os.PathLike = "out",
    *,
    trials: int = 3,
    seed: int = 0,
    progress: bool = True,
    plot: Callable[[Table, Path], Any] | None = None,
) -> str:
    """The main job: the section-6 comparison of Poelman & Kanade 1997 (``make demo``).

    Depths 3, 5, 10, 20, 30, 60; 2 px noise; the three objects; ``trials`` trials each; every method of
    :data:`METHODS`. Writes ``fig5.csv`` (one row per trial and method) and ``fig5_summary.csv`` under
    ``out_dir``, and ``fig5.png`` (a Fig. 5-like plot: errors against depth, log axes) when ``plot`` is
    given. Studies return data and plotting draws: pass ``plot=sfm_jax.plotting.fig5`` (the CLI's
    ``sfm-jax demo`` does).

    Args:
        out_dir: output folder (created).
        trials: trials per object and depth.
        seed: PRNG seed.
        progress: show a progress bar.
        plot: ``plot(table, path)`` draws the per-trial table to ``path`` (e.g.
            :func:`sfm_jax.plotting.fig5`); None: no figure.

    Returns:
        The report to print: a markdown table of the four mean errors per method and depth, the timings
        and the paths written.
    """
    out = Path(out_dir)
    t0 = time.perf_counter()
    table = fig5(trials=trials, seed=seed, progress=progress, refine=True)
    summary = summarize(table)
    written = [out / "fig5.csv", out / "fig5_summary.csv"]
    if jax.process_index() == 0:  # under jax.distributed every process has the table; one writes it
        out.mkdir(parents=True, exist_ok=True)
        table.to_csv(written[0])
        summary.to_csv(written[1])
        if plot is not None:
            plot(table, out / "fig5.png")
    if plot is not None:
        written.append(out / "fig5.png")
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
        f"wrote {', '.join(str(p) for p in written)}",
    ]
    return "\n".join(lines)
