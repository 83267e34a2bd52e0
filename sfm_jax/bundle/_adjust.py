"""``bundle_adjust``: the Levenberg-Marquardt engine (:mod:`sfm_jax.solve`) over observation lists."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import ArrayLike, Float

from .._results import RESULTS, raise_if_failed
from ..intrinsics import get_model
from ..runtime import (
    CPU_COMPILER_OPTIONS,
    QUICK_COMPILE_MAX_ELEMENTS,
    QUICK_COMPILE_OPTIONS,
    jit_with_cpu_options,
    scoped_blas_threads,
    uses_compilation_cache,
)
from ..solve import (
    Layout,
    ListSystem,
    LMOptions,
    Loss,
    SolverStats,
    Spec,
    auto_linear_solver,
    default_adjoint,
)
from ..solve import num_pairs as _num_pairs
from ..solve._list_linearize import camera_coords, residuals
from ..solve._list_system import solve_list
from ..solve._options import Behind
from ._layout import analyze as analyze
from ._problem import BundleProblem, check_problem

__all__ = ["bundle_adjust", "analyze", "BundleResult", "BEHIND"]

BEHIND: tuple[Behind, ...] = get_args(Behind)


class BundleResult(eqx.Module):
    """The outcome of :func:`bundle_adjust`."""

    problem: BundleProblem
    """The refined problem (same observations; refined cameras, intrinsics, points)."""
    stats: SolverStats
    """Costs, iteration counts and the time split."""
    result: RESULTS
    """``RESULTS.successful``, ``not_converged`` (step limit), ``stagnated``, ``degenerate`` or ``nonfinite``
    (the engine's outcome, :class:`sfm_jax.solve.Solution`)."""


def _rms_behind(x, base, obs_s, spec: Spec, lay: Layout):
    R, T, kc, ks, S = x
    sq = dataclasses.replace(spec, loss="squared")
    r = residuals(R, T, kc, ks, S, base, obs_s, sq, lay, jnp.asarray(1.0, S.dtype))
    return jnp.sqrt(jnp.mean(r * r)), jnp.sum(camera_coords(R, T, S, lay)[1][2] <= 0)


def _base_intrinsics(intr, spec: Spec, num_cameras: int):
    """The intrinsics the solve starts from: ``(K,)`` when shared, ``(C, K)`` per camera.

    ``intr``: ``problem.intrinsics`` as given, ``(K,)`` or ``(C, K)``; shared ones given per camera are
    their mean over the cameras, per-camera ones given shared are broadcast.
    """
    if spec.shared:
        return intr if intr.ndim == 1 else jnp.mean(intr, axis=0)
    return jnp.broadcast_to(intr, (num_cameras, spec.num_intrinsics)) if intr.ndim == 1 else intr


def _free_intrinsics(base, spec: Spec, num_cameras: int):
    """``(kc (C, free), ks (free,))``: the free per-camera or shared intrinsics of ``base``."""
    idx = jnp.asarray(spec.free, jnp.int32)
    none = jnp.zeros((0,), base.dtype)
    if spec.shared:
        return jnp.zeros((num_cameras, 0), base.dtype), base[idx] if spec.free else none
    return base[:, idx] if spec.free else jnp.zeros((num_cameras, 0), base.dtype), none


def _solve_impl(obs, R0, T0, intr, S0, lay, scale, *, spec, system, max_steps, options, adjoint):
    """The solve from the problem's arrays: ``((R, T, intrinsics, S), stats)``.

    ``intr``: ``problem.intrinsics`` as given; the base intrinsics (shared: their mean over cameras when
    given per camera; per camera: broadcast when given shared), their free entries and the refined
    intrinsics are formed here, in the program, rather than by one small program each.
    """
    C = R0.shape[0]
    base = _base_intrinsics(intr, spec, C)
    kc0, ks0 = _free_intrinsics(base, spec, C)
    obs_s = obs[lay.order]
    sol = solve_list(
        system,
        obs_s,
        (R0, T0, kc0, ks0, S0),
        base,
        lay,
        spec,
        scale,
        max_steps=max_steps,
        options=options,
        adjoint=adjoint,
    )
    rms0, behind0 = _rms_behind((R0, T0, kc0, ks0, S0), base, obs_s, spec, lay)
    rms, behind = _rms_behind(sol.x, base, obs_s, spec, lay)
    result = RESULTS.where(~jnp.isfinite(sol.initial_cost), RESULTS.nonfinite, sol.result)
    stats = SolverStats(
        initial_cost=sol.initial_cost,
        final_cost=sol.final_cost,
        initial_rms=rms0,
        rms=rms,
        num_steps=sol.num_steps,
        num_accepted=sol.num_accepted,
        num_rejected=sol.num_rejected,
        cg_iterations=sol.cg_iterations,
        num_observations=jnp.asarray(obs.shape[0]),
        num_behind_initial=behind0,
        num_behind=behind,
        result=result,
        linear_solver=system.linear_solver,
        layout="sparse",
    )
    R, T, kc, ks, S = sol.x
    if spec.free:
        idx = jnp.asarray(spec.free, jnp.int32)
        base = base.at[idx].set(ks) if spec.shared else base.at[:, idx].set(kc)
    return (R, T, base, S), stats


_STATIC = ("spec", "system", "max_steps", "options", "adjoint")

#: Compile options of the solve program (:data:`sfm_jax.runtime.CPU_COMPILER_OPTIONS`: no YNNPACK fusions,
#: which cost an LM step more CPU than they save on problem-49).
SOLVE_COMPILER_OPTIONS = CPU_COMPILER_OPTIONS

#: Those of the Cholesky solve: also XLA:CPU's memory-optimised schedule. Its default schedule runs all of
#: the camera-pair gathers before their products, so that every gathered table is live at once; the
#: program's scratch memory (templeRing: 84 MB, problem-49: 77 MB) is allocated afresh and first touched
#: (page faults) in every call. In this order it is 36 MB and 33 MB, and one solve of templeRing takes
#: about 15% less time (benchmarks/colmap.py). PCG keeps the default: it has no such tables, and its
#: steps on the shrink-1800 subsample took longer in this order.
CHOLESKY_COMPILER_OPTIONS = {
    **CPU_COMPILER_OPTIONS,
    "xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED",
}


#: Those of a small problem's solve (at most :data:`sfm_jax.runtime.QUICK_COMPILE_MAX_ELEMENTS` array
#: elements in its arguments, e.g. 24 cameras x 400 points): also
#: :data:`sfm_jax.runtime.QUICK_COMPILE_OPTIONS` (LLVM at -O0, classic emitters). The solve program then
#: compiles in about a third of the time (24 x 400 points: the first call 5.6 s -> about 2 s,
#: benchmarks/compile.py), and its solves, a few tens of milliseconds each, take several times longer: a
#: user of a small problem waits for the compilation, not for the solves.
QUICK_SOLVE_COMPILER_OPTIONS = {**CPU_COMPILER_OPTIONS, **QUICK_COMPILE_OPTIONS}

_solve_filter = eqx.filter_jit(_solve_impl)
_solve_programs = {
    (quick, cholesky): jit_with_cpu_options(
        _solve_impl,
        _solve_filter,
        options={
            **(QUICK_SOLVE_COMPILER_OPTIONS if quick else SOLVE_COMPILER_OPTIONS),
            **(CHOLESKY_COMPILER_OPTIONS if cholesky else {}),
        },
        static_argnames=_STATIC,
    )
    for quick in (False, True)
    for cholesky in (False, True)
}


def _solve(*args, **kw):
    """The solve as its own program with :data:`SOLVE_COMPILER_OPTIONS`, or by equinox's filtered jit.

    :data:`CHOLESKY_COMPILER_OPTIONS` for the Cholesky solve, and :data:`QUICK_SOLVE_COMPILER_OPTIONS`
    added for a small problem (the size is static: one problem size always gets the same program).
    Equinox's filtered jit when the call is traced (under ``jit``, ``grad``, ``vmap``: compile options are
    only for top-level programs; :func:`sfm_jax.runtime.jit_with_cpu_options`) or a static argument is not
    hashable (e.g. an adjoint holding arrays).
    """
    try:
        hash(tuple(kw[k] for k in _STATIC))
    except TypeError:
        return _solve_filter(*args, **kw)
    size = sum(int(getattr(x, "size", 0)) for x in jax.tree.leaves((args, kw)))
    quick = size <= QUICK_COMPILE_MAX_ELEMENTS
    return _solve_programs[quick, kw["system"].linear_solver == "cholesky"](*args, **kw)


def _intrinsics_layout(problem: BundleProblem, model, shared, fixed):
    unknown = [n for n in fixed if n not in model.names]
    if unknown:
        raise ValueError(
            f"`bundle_adjust(fixed=...)` must name intrinsics of camera_model={model.name!r} {model.names}; "
            f"got {unknown}"
        )
    free = tuple(j for j, n in enumerate(model.names) if n not in fixed)
    if shared is None:
        shared = jnp.ndim(problem.intrinsics) == 1
    return bool(shared), free


def _spec(problem: BundleProblem, model, shared, fixed, loss, behind) -> Spec:
    """The :class:`Spec` of a problem: the free intrinsics, shared or per camera, and the rules.

    ``fixed``: names held fixed, one name, or None for the camera model's
    :attr:`~sfm_jax.intrinsics.CameraModel.fixed`. The intrinsics the solve starts from are
    :func:`_base_intrinsics` of ``problem.intrinsics`` (``bundle_adjust`` forms them in its solve program).
    """
    fixed = model.fixed if fixed is None else (fixed,) if isinstance(fixed, str) else fixed
    shared, free = _intrinsics_layout(problem, model, shared, tuple(fixed))
    return Spec(
        project=model.project,
        num_intrinsics=len(model.names),
        free=free,
        shared=shared,
        loss=loss,
        behind=behind,
    )


@uses_compilation_cache
@scoped_blas_threads()
def bundle_adjust(
    problem: BundleProblem,
    *,
    camera_model: str | None = None,
    shared_intrinsics: bool | None = None,
    fixed: str | Sequence[str] | None = None,
    loss: Loss = "squared",
    loss_scale: float | Float[ArrayLike, ""] | None = None,
    behind: Behind = "drop",
    max_steps: int = 100,
    options: LMOptions | None = None,
    layout: Layout | str = "auto",
    adjoint: optx.AbstractAdjoint | None = None,
    throw: bool = True,
) -> BundleResult:
    """Bundle adjustment: minimise ``0.5 sum_i rho(|pi(X_i, k) - x_i|^2)`` over cameras, intrinsics, points.

    The Levenberg-Marquardt engine of :mod:`sfm_jax.solve` (Ceres' damping and termination rules on
    optimistix) over the problem's observation lists (:class:`sfm_jax.solve.ListSystem`): the point blocks
    are eliminated by the Schur complement and the reduced system over cameras (6 + free per-camera
    intrinsics each) and the shared-intrinsics block is solved by a dense Cholesky or by PCG with
    implicit products. The solve is one compiled program with no host synchronisation; index preparation
    (:func:`analyze`) runs once on the host. The OpenBLAS threads of the Cholesky factorisation are
    limited to one for the call and restored after (:func:`sfm_jax.runtime.scoped_blas_threads`).

    Args:
        problem: a :class:`BundleProblem` (e.g. ``sj.io.load_bal(path)``).
        camera_model: override ``problem.camera_model`` (a key of ``sfm_jax.intrinsics.MODELS``).
        shared_intrinsics: one set of intrinsics for all cameras (True), one per camera (False), or as
            ``problem.intrinsics`` is laid out (None: 1-D shared, 2-D per camera). Per-camera intrinsics
            made shared start from their mean.
        fixed: names of intrinsics held fixed (e.g. ``("k2",)``, ``("cx", "cy")``); the rest are refined.
            Default (None): the camera model's :attr:`~sfm_jax.intrinsics.CameraModel.fixed` (the
            principal point for COLMAP's models, as COLMAP does; nothing for the others); ``()`` frees all.
        loss: ``"squared"``, ``"huber"`` or ``"cauchy"`` on each observation's squared error norm.
        loss_scale: the robust loss's scale in the observations' units (default 2.5 x the robust sigma of
            the initial errors).
        behind: observations whose point is at or behind the camera (``Z <= 0``): ``"drop"`` (residual
            0, re-evaluated at every iterate: COLMAP's and so Ceres-through-pycolmap's convention) or
            ``"keep"`` (projected by the camera model's formula whatever the sign of ``Z``: BAL's
            definition of the cost). ``stats.num_behind`` counts them either way.
        max_steps: LM iteration limit.
        options: the engine's tuning (:class:`sfm_jax.solve.LMOptions`: tolerances, linear solver, CG,
            precisions); default ``LMOptions()``.
        layout: how the observations are stored during the solve: ``"auto"`` or ``"sparse"`` (the
            observation lists, analysed here), or a precomputed :func:`analyze` of this problem's lists
            (reused across calls with the same observations; built with ``pairs=True`` for Cholesky).
        adjoint: how to differentiate through the optimum; default ``optimistix.ImplicitAdjoint`` (dense
            SVD solve up to 3000 parameters, CG beyond); the SVD case without optimistix's host
            callback (:class:`sfm_jax.solve.ImplicitAdjoint`), so that its programs persist in JAX's
            compilation cache.
        throw: raise when the result is not successful: a plain ``ResultError`` when called eagerly, at
            run time through ``eqx.error_if`` under a user's ``jit``.

    Returns:
        A :class:`BundleResult`, its ``stats`` a :class:`sfm_jax.SolverStats`.
    """
    t_start = time.perf_counter()
    if camera_model is not None and isinstance(problem, BundleProblem):
        get_model(camera_model, "bundle_adjust(camera_model=...)")
        problem = dataclasses.replace(problem, camera_model=camera_model)
    check_problem(problem)
    from .._checks import check_option

    options = LMOptions() if options is None else options
    if not isinstance(options, LMOptions):
        raise ValueError(f"`bundle_adjust(options=...)` must be a sfm_jax.solve.LMOptions; got {options!r}")
    options.check("bundle_adjust")
    check_option("bundle_adjust", "loss", loss, ("squared", "huber", "cauchy"))
    check_option("bundle_adjust", "behind", behind, BEHIND)
    if not isinstance(layout, Layout):
        check_option("bundle_adjust", "layout", layout, ("auto", "sparse"))
    model = get_model(problem.camera_model)
    spec = _spec(problem, model, shared_intrinsics, fixed, loss, behind)
    C = problem.num_cameras
    linear_solver = options.linear_solver
    N = problem.num_observations
    if linear_solver == "auto":
        n_pairs = _num_pairs(problem.point_index, problem.num_points)
        linear_solver = auto_linear_solver(C * spec.dc + spec.ns, n_pairs, spec.dc, N)
    schur_dtype, jacobian_dtype = options.precisions(linear_solver, problem.points.dtype, "list", N)
    spec = dataclasses.replace(spec, jacobian_dtype=jacobian_dtype)
    shared, free = spec.shared, spec.free
    t0 = time.perf_counter()
    if not isinstance(layout, Layout):
        layout = analyze(problem, pairs=linear_solver == "cholesky")
        t_an = time.perf_counter() - t0
    else:
        t_an = 0.0
        if linear_solver == "cholesky" and layout.pair_tabs is None:
            raise ValueError(
                "`bundle_adjust(layout=...)` must come from analyze(problem, pairs=True) for "
                "linear_solver='cholesky'; got a layout without pairs"
            )
    dtype = problem.points.dtype
    if adjoint is None:
        num_free = len(free) * (1 if shared else C)
        adjoint = default_adjoint(6 * C + 3 * problem.num_points + num_free)
    system = ListSystem(
        linear_solver=linear_solver,
        preconditioner=options.preconditioner_for("list"),
        cg_rtol=float(options.cg_rtol),
        cg_max_iter=int(options.cg_max_iter),
        schur_precision=schur_dtype,
        phased=options.phased(linear_solver, problem.points.dtype, "list", N),
    )
    t1 = time.perf_counter()
    (R, T, intr, S), stats = _solve(
        problem.observations,
        problem.rotations,
        problem.translations,
        jnp.asarray(problem.intrinsics),
        problem.points,
        layout,
        None if loss_scale is None else jnp.asarray(loss_scale, dtype),
        spec=spec,
        system=system,
        max_steps=int(max_steps),
        options=options,
        adjoint=adjoint,
    )
    jax.block_until_ready(S)  # a no-op on tracers
    t2 = time.perf_counter()
    out = eqx.tree_at(
        lambda p: (p.rotations, p.translations, p.intrinsics, p.points), problem, (R, T, intr, S)
    )
    stats = dataclasses.replace(
        stats, time_analyze=t_an, time_solve=t2 - t1, time_total=time.perf_counter() - t_start
    )
    res = BundleResult(problem=out, stats=stats, result=stats.result)
    return raise_if_failed(res, res.result, throw, where="bundle_adjust")
