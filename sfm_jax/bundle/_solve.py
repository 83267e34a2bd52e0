"""``bundle_adjust``: Schur-complement Levenberg-Marquardt over observation lists, on optimistix.

The pieces: :mod:`._layout` (``analyze``), :mod:`._lm` (the optimistix solver ``BundleLM``), :mod:`._stats`
(the result types) and :mod:`._linear` (the linear algebra).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import ArrayLike, Float

from .._adjoint import default_adjoint
from .._refine._losses import LOSSES
from .._refine._problem import rotate
from .._results import RESULTS, from_optimistix, raise_if_failed
from ..intrinsics import get_model
from ..runtime import CPU_COMPILER_OPTIONS, jit_with_cpu_options
from . import _linear as ln
from ._layout import analyze as analyze
from ._layout import num_pairs as num_pairs
from ._lm import Args as Args
from ._lm import BundleLM as BundleLM
from ._lm import _half_cost, _residuals
from ._problem import BundleProblem, check_problem
from ._stats import BundleResult as BundleResult
from ._stats import BundleStats as BundleStats

__all__ = ["bundle_adjust", "analyze", "BundleStats", "BundleResult", "LINEAR_SOLVERS"]

LINEAR_SOLVERS = ("auto", "cholesky", "pcg")
BEHIND = ("drop", "keep")
SCHUR_PRECISIONS = ("float64", "float32")
#: ``linear_solver="auto"`` forms the reduced camera system and factors it when it has at most this many
#: unknowns and its camera-pair blocks fit in ``AUTO_MAX_PAIR_BYTES``; PCG with implicit products beyond.
AUTO_CHOLESKY_MAX_UNKNOWNS = 2000
AUTO_MAX_PAIR_BYTES = 1 << 30


# --------------------------------------------------------------------------------------------------
# The entry point


def _rms(R, T, kc, ks, S, a: Args):
    spec = dataclasses.replace(a.spec, loss="squared")
    r = ln.residuals(R, T, kc, ks, S, a.base, a.obs, spec, a.lay, a.scale)
    return jnp.sqrt(jnp.mean(r * r)), jnp.sum(camera_z(R, T, S, a.lay) <= 0)


def camera_z(R, T, S, lay):
    """``(N,)`` depths ``Z`` of the sorted observations."""
    return ln.camera_coords(R, T, S, lay)[1][2]


def _solve_impl(
    obs,
    R0,
    T0,
    base,
    kc0,
    ks0,
    S0,
    lay,
    loss_scale,
    *,
    spec,
    method,
    max_steps,
    rtol,
    atol,
    xtol,
    cg_rtol,
    cg_max_iter,
    adjoint,
    schur_precision=None,
):
    dtype = S0.dtype
    obs_s = obs[lay.order]
    args = Args(base=base, obs=obs_s, R0=R0, scale=jnp.asarray(1.0, dtype), lay=lay, spec=spec)
    if spec.loss != "squared":
        if loss_scale is None:
            sq = dataclasses.replace(spec, loss="squared")
            r = ln.residuals(R0, T0, kc0, ks0, S0, base, obs_s, sq, lay, args.scale)
            sigma = jnp.median(jnp.sqrt(jnp.sum(r * r, axis=-1))) / 1.1774
            loss_scale = jax.lax.stop_gradient(jnp.where(jnp.isfinite(sigma) & (sigma > 0), 2.5 * sigma, 1.0))
        args = eqx.tree_at(lambda a: a.scale, args, jnp.asarray(loss_scale, dtype))
    solver = BundleLM(
        rtol=rtol,
        atol=atol,
        xtol=xtol,
        linear_solver=method,
        cg_rtol=cg_rtol,
        cg_max_iter=cg_max_iter,
        schur_precision=schur_precision,
    )
    C = R0.shape[0]
    y0 = (jnp.zeros((C, 3), dtype), T0, kc0, ks0, S0)
    sol = optx.least_squares(
        _residuals,
        solver,
        y0,
        args,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
        tags=frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag}),
    )
    omega, T, kc, ks, S = sol.value
    R = rotate(omega, R0)
    st = sol.state
    rms0, behind0 = _rms(R0, T0, kc0, ks0, S0, args)
    rms, behind = _rms(R, T, kc, ks, S, args)
    finite = (
        jnp.all(jnp.isfinite(R))
        & jnp.all(jnp.isfinite(T))
        & jnp.all(jnp.isfinite(S))
        & jnp.all(jnp.isfinite(kc))
        & jnp.all(jnp.isfinite(ks))
    )
    result = from_optimistix(sol.result)  # the solver's own failure (step limit, stagnation, ...)
    result = RESULTS.where(
        ~finite | ~jnp.isfinite(st.initial_cost) | (sol.result == optx.RESULTS.nonfinite),
        RESULTS.nonfinite,
        result,
    )
    stats = BundleStats(
        initial_cost=st.initial_cost,
        final_cost=jnp.where(
            jnp.isfinite(st.cost), _half_cost(R, T, kc, ks, S, args), st.cost
        ),  # differentiable
        initial_rms=rms0,
        rms=rms,
        num_steps=sol.stats["num_steps"],
        num_accepted=st.num_accepted,
        num_rejected=st.num_rejected,
        cg_iterations=st.cg_iterations,
        num_behind_initial=behind0,
        num_behind=behind,
        result=result,
        linear_solver=method,
    )
    return R, T, kc, ks, S, stats


_STATIC = ("spec", "method", "max_steps", "rtol", "atol", "xtol", "cg_rtol", "cg_max_iter", "adjoint")
_STATIC += ("schur_precision",)

#: Compile options of the solve program (:data:`sfm_jax.runtime.CPU_COMPILER_OPTIONS`: no YNNPACK fusions;
#: one LM step on problem-49 took 10 % less CPU without them, benchmarks/results/bundle_ideas_precision.md).
SOLVE_COMPILER_OPTIONS = CPU_COMPILER_OPTIONS


_solve_filter = eqx.filter_jit(_solve_impl)
_solve_tuned = jit_with_cpu_options(_solve_impl, _solve_filter, static_argnames=_STATIC)


def _solve(*args, **kw):
    """The solve as its own program with :data:`SOLVE_COMPILER_OPTIONS`, or by equinox's filtered jit.

    The latter when the call is traced (under ``jit``, ``grad``, ``vmap``: compile options are only for
    top-level programs; :func:`sfm_jax.runtime.jit_with_cpu_options`) or a static argument is not hashable
    (e.g. an adjoint holding arrays).
    """
    try:
        hash(tuple(kw[k] for k in _STATIC))
    except TypeError:
        return _solve_filter(*args, **kw)
    return _solve_tuned(*args, **kw)


def _intrinsics_layout(problem: BundleProblem, model, shared, fixed):
    K = len(model.names)
    unknown = [n for n in fixed if n not in model.names]
    if unknown:
        raise ValueError(
            f"`bundle_adjust(fixed=...)` must name intrinsics of camera_model={model.name!r} {model.names}; "
            f"got {unknown}"
        )
    free = tuple(j for j, n in enumerate(model.names) if n not in fixed)
    intr = jnp.asarray(problem.intrinsics)
    if shared is None:
        shared = intr.ndim == 1
    if shared:
        base = intr if intr.ndim == 1 else jnp.mean(intr, axis=0)
    else:
        base = jnp.broadcast_to(intr, (problem.num_cameras, K)) if intr.ndim == 1 else intr
    return bool(shared), free, base


def bundle_adjust(
    problem: BundleProblem,
    *,
    camera_model: str | None = None,
    shared_intrinsics: bool | None = None,
    fixed: str | Sequence[str] | None = None,
    loss: str = "squared",
    loss_scale: float | Float[ArrayLike, ""] | None = None,
    behind: str = "drop",
    max_steps: int = 100,
    rtol: float = 1e-6,
    atol: float = 1e-10,
    xtol: float = 1e-8,
    linear_solver: str = "auto",
    cg_rtol: float = 0.1,
    cg_max_iter: int = 100,
    schur_precision: str = "float64",
    jacobian_precision: str = "float64",
    layout: ln.Layout | None = None,
    adjoint: optx.AbstractAdjoint | None = None,
    throw: bool = True,
) -> BundleResult:
    """Bundle adjustment: minimise ``0.5 sum_i rho(|pi(X_i, k) - x_i|^2)`` over cameras, intrinsics, points.

    Levenberg-Marquardt with Ceres' damping and termination rules (``sfm_jax._refine._lm``) on optimistix;
    the point blocks are eliminated by the Schur complement and the reduced system over cameras (6 +
    free per-camera intrinsics each) and the shared-intrinsics block is solved by a dense Cholesky or by
    PCG with implicit products (see ``sfm_jax.bundle._linear``). The solve is one compiled program with no
    host synchronisation; index preparation (:func:`analyze`) runs once on the host.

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
        rtol: relative cost decrease that ends the solve (Ceres' ``function_tolerance``).
        atol: gradient max-norm that ends the solve (``gradient_tolerance``).
        xtol: relative step size that ends the solve (``parameter_tolerance``).
        linear_solver: ``"cholesky"`` (form and factor the reduced system), ``"pcg"`` (implicit, camera
            block-Jacobi / Ceres' SCHUR_JACOBI) or ``"auto"`` (Cholesky up to
            ``AUTO_CHOLESKY_MAX_UNKNOWNS`` unknowns). The factorisation runs through scipy's OpenBLAS, whose
            threads compete with XLA's: on a small machine call
            :func:`sfm_jax.runtime.limit_blas_threads` once first (as ``sfm-jax`` does; on 2 cores a
            problem-49 Cholesky solve took 0.69 s with one OpenBLAS thread, 1.25 s with its default two).
        cg_rtol: PCG's forcing term (Ceres' ``eta``): CG stops when the relative decrease of the quadratic
            model in one iteration, times the iteration count, is below it (Nash and Sofer's test, the
            one Ceres' Levenberg-Marquardt uses).
        cg_max_iter: PCG's iteration limit per LM step.
        schur_precision: ``"float64"`` or ``"float32"``: the dtype of the per-observation products of
            the Schur complement: PCG's ``W V^-1 W^T x`` in each product, or the Cholesky path's
            off-diagonal camera-pair blocks. The camera blocks, the diagonal blocks, the CG recurrences,
            the factorisation, the step, the costs and the gain ratio stay in the problem's dtype.
            ``"float32"`` halves the memory traffic of those products; the LM step only needs to be a
            good descent direction, and its gain ratio is evaluated in the problem's dtype
            (benchmarks/results/bundle_ideas.md measures it on problem-49).
        jacobian_precision: ``"float64"`` or ``"float32"``: the dtype in which the per-observation
            Jacobian blocks are evaluated and stored. The residuals, the costs, the gain ratio and every
            sum of the blocks' products (the normal equations, the reduced system) stay in the problem's
            dtype; ``"float32"`` rounds the Jacobian entries (about 6e-8 relative), which changes the
            LM steps, not the cost they are judged by. The linearisation takes about half the CPU time
            (docs/bundle_adjustment.md); whether a whole solve is faster depends on how many LM steps
            the changed rounding takes (on BAL problem-49: 31 to 36, against 32 in float64).
        layout: a precomputed :func:`analyze` of this problem's observation lists.
        adjoint: how to differentiate through the optimum; default ``optimistix.ImplicitAdjoint`` (dense
            SVD solve up to 3000 parameters, CG beyond); the SVD case without optimistix's host
            callback (``sfm_jax._adjoint``), so that its programs persist in JAX's compilation cache.
        throw: raise at run time when the result is not successful.

    Returns:
        A :class:`BundleResult`.
    """
    t_start = time.perf_counter()
    if camera_model is not None and isinstance(problem, BundleProblem):
        get_model(camera_model, "bundle_adjust(camera_model=...)")
        problem = dataclasses.replace(problem, camera_model=camera_model)
    check_problem(problem)
    from .._checks import check_option

    check_option("bundle_adjust", "loss", loss, LOSSES)
    check_option("bundle_adjust", "linear_solver", linear_solver, LINEAR_SOLVERS)
    check_option("bundle_adjust", "behind", behind, BEHIND)
    check_option("bundle_adjust", "schur_precision", schur_precision, SCHUR_PRECISIONS)
    check_option("bundle_adjust", "jacobian_precision", jacobian_precision, SCHUR_PRECISIONS)
    model = get_model(problem.camera_model)
    fixed = model.fixed if fixed is None else (fixed,) if isinstance(fixed, str) else fixed
    shared, free, base = _intrinsics_layout(problem, model, shared_intrinsics, tuple(fixed))
    spec = ln.Spec(
        project=model.project,
        num_intrinsics=len(model.names),
        free=free,
        shared=shared,
        loss=loss,
        behind=behind,
        jacobian_dtype=(  # only ever lowers the precision (a float32 problem keeps float32 blocks)
            str(jacobian_precision)
            if jnp.dtype(jacobian_precision).itemsize < jnp.dtype(problem.points.dtype).itemsize
            else None
        ),
    )
    C = problem.num_cameras
    n_unknowns = C * spec.dc + spec.ns
    if linear_solver == "auto":
        small = n_unknowns <= AUTO_CHOLESKY_MAX_UNKNOWNS
        linear_solver = (
            "cholesky" if small and num_pairs(problem) * spec.dc**2 * 8 <= AUTO_MAX_PAIR_BYTES else "pcg"
        )
    t0 = time.perf_counter()
    if layout is None:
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
    if shared:
        kc0 = jnp.zeros((C, 0), dtype)
        ks0 = base[jnp.asarray(free, jnp.int32)] if free else jnp.zeros((0,), dtype)
    else:
        kc0 = base[:, jnp.asarray(free, jnp.int32)] if free else jnp.zeros((C, 0), dtype)
        ks0 = jnp.zeros((0,), dtype)
    if adjoint is None:
        adjoint = default_adjoint(6 * C + 3 * problem.num_points + kc0.size + ks0.size)
    t1 = time.perf_counter()
    R, T, kc, ks, S, stats = _solve(
        problem.observations,
        problem.rotations,
        problem.translations,
        base,
        kc0,
        ks0,
        problem.points,
        layout,
        None if loss_scale is None else jnp.asarray(loss_scale, dtype),
        spec=spec,
        method=linear_solver,
        max_steps=int(max_steps),
        rtol=float(rtol),
        atol=float(atol),
        xtol=float(xtol),
        cg_rtol=float(cg_rtol),
        cg_max_iter=int(cg_max_iter),
        adjoint=adjoint,
        schur_precision=None if jnp.dtype(schur_precision) == dtype else str(schur_precision),
    )
    intr = base
    if free:
        idx = jnp.asarray(free, jnp.int32)
        intr = intr.at[idx].set(ks) if shared else intr.at[:, idx].set(kc)
    jax.block_until_ready(S)  # a no-op on tracers
    t2 = time.perf_counter()
    out = eqx.tree_at(
        lambda p: (p.rotations, p.translations, p.intrinsics, p.points), problem, (R, T, intr, S)
    )
    stats = dataclasses.replace(
        stats, time_analyze=t_an, time_solve=t2 - t1, time_total=time.perf_counter() - t_start
    )
    res = BundleResult(problem=out, stats=stats, result=stats.result)
    return raise_if_failed(res, res.result, throw)
