"""Perspective refinement of a reconstruction (Poelman & Kanade 1997 section 5, eqs. 40-44).

:func:`refine` minimises eq. (43), the sum over frames f and points p of the squared difference between the
tracked image coordinates and their perspective projections (eq. 41, unit focal length)

    u_fp = (i_f . s_p + x_f) / (k_f . s_p + z_f),    v_fp = (j_f . s_p + y_f) / (k_f . s_p + z_f),

over 6F + 3P parameters: per frame three rotation parameters and the translation (x_f, y_f, z_f) of
eq. (42), per point s_p. Rotations are parametrised by axis-angle increments on the current rotation
(``sfm_jax.rotations.rotation_from_axis_angle``), which has no gimbal singularity and is differentiable at
zero, unlike eq. (44)'s Euler angles. Two methods:

* ``method="joint"`` (default): Levenberg-Marquardt on all parameters at once, the engine of
  :mod:`sfm_jax.solve` (``optimistix.least_squares`` with its ``LevenbergMarquardt``): per-observation
  Jacobian blocks by forward-mode autodiff (of each residual pair with respect to its camera coordinates,
  with the rigid-motion chain rule exploited, so that 6 numbers per observation are stored instead of
  18), the point blocks eliminated by the Schur complement, the
  reduced camera system solved by Cholesky (small F) or by conjugate gradients with implicit Schur
  products and a 6x6 block-Jacobi preconditioner (large F; the diagonal blocks of the Schur complement,
  Ceres' SCHUR_JACOBI, or the damped camera blocks, Ceres' JACOBI), Ceres' damping update and
  termination tests on every step. The dense 2FP x (6F + 3P) Jacobian is never formed.
* ``method="alternating"``: the paper's method (section 5.2): a 6-parameter fit per frame with the shape
  fixed (all frames at once by ``jax.vmap``), then a 3-parameter fit per point with the motion fixed,
  repeated until a sweep gives no significant reduction.

Both reach the same minimum; ``joint`` converges in far fewer iterations.

Layouts (``layout=``, ``joint`` only): the dense ``(F, P)`` arrays above, with a weight of 0 for what is
missing, cost ``O(F P)`` per pass whatever the number N of observations; at low density ``layout="sparse"``
lists the N observed entries on the host once and solves them on the engine's observation lists
(:class:`sfm_jax.solve.ListSystem`, the bundle adjuster's backend), ``O(N)`` time and memory with no
``(F, P)`` array in the compiled solve. ``"auto"`` (default) picks sparse up to
:data:`AUTO_SPARSE_MAX_DENSITY` observed, when the pattern is known on the host (the crossover lies
between 10 % and 20 %).

Results are differentiable with respect to ``tracks`` through the optimum by the implicit function theorem
(``optimistix.ImplicitAdjoint``), for ``jax.grad`` and ``jax.jacfwd`` alike, in both layouts.

Gauge (section 5.2): the returned reconstruction has its origin at the points' centroid, is scaled so that
the first frame's depth (of the centroid) is 1, and rotated so that the first frame's axes are the world
axes. Perspective data break the mirror tie of affine factorization: when ``init`` carries a ``mirror``
both are refined and the better one is returned, the other on ``.mirror``.

Example::

    rec = sj.factorize(tracks, "paraperspective")
    refined = sj.refine(tracks, rec)
    refined.stats.rms, refined.stats.num_accepted
    sj.refine(tracks, rec, options=sj.LMOptions(linear_solver="pcg", rtol=1e-8))

Costs (``stats.initial_cost``, ``stats.final_cost``) are ``0.5 sum rho``, half of eq. (43), as in
``bundle_adjust`` and Ceres.
"""

from __future__ import annotations

from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import ArrayLike, Bool, Float

from .. import gauge as _gauge
from .._results import raise_if_failed
from ..reconstruction import Reconstruction
from ..runtime import jit_quick_when_small, scoped_blas_threads, uses_compilation_cache
from ..solve import (
    GridSystem,
    Layout,
    ListSystem,
    LMOptions,
    Loss,
    auto_linear_solver,
    default_adjoint,
)
from . import _observations as list_layout
from ._program import COLLAPSE_TOL as COLLAPSE_TOL
from ._program import STATIC_TOL as STATIC_TOL
from ._program import GridObservations, Systems, pick, refine_start

__all__ = [
    "refine",
    "canonical_gauge",
    "METHODS",
    "LAYOUTS",
    "AUTO_SPARSE_MAX_DENSITY",
    "COLLAPSE_TOL",
    "STATIC_TOL",
]

Method = Literal["joint", "alternating"]
LayoutName = Literal["auto", "dense", "sparse"]
METHODS = ("joint", "alternating")
LAYOUTS = ("auto", "dense", "sparse")
#: ``layout="auto"`` refines over the list of observed entries when at most this fraction of the
#: ``F x P`` entries is observed, on the dense ``(F, P)`` grids above it: the density at which one LM step
#: costs the same on both layouts (``benchmarks/layout_crossover.py``, ``docs/missing_data.md``).
AUTO_SPARSE_MAX_DENSITY = 0.15


def canonical_gauge(
    rotations: Float[ArrayLike, "F 3 3"], trans: Float[ArrayLike, "F 3"], points: Float[ArrayLike, "P 3"]
) -> tuple[Float[jax.Array, "F 3 3"], Float[jax.Array, "F 3"], Float[jax.Array, "P 3"]]:
    """Put a perspective solution in the gauge of section 5.2 (see :func:`sfm_jax.gauge.canonical_gauge`)."""
    return _gauge.canonical_gauge(jnp.asarray(rotations), jnp.asarray(trans), jnp.asarray(points))


def _check_init(init, F: int, P: int):
    if not isinstance(init, Reconstruction):
        raise ValueError(f"`refine(init=...)` must be a sfm_jax.Reconstruction; got {type(init).__name__}")
    shapes = {
        "rotations": (init.rotations, (F, 3, 3)),
        "positions": (init.positions, (F, 3)),
        "points": (init.points, (P, 3)),
    }
    for name, (arr, shape) in shapes.items():
        if tuple(jnp.shape(arr)) != shape:
            raise ValueError(
                f"`refine(init=...)` must have init.{name} of shape {shape} to match tracks (F, P) = "
                f"({F}, {P}); got {tuple(jnp.shape(arr))}"
            )


@uses_compilation_cache
@scoped_blas_threads()
def refine(
    tracks: Float[ArrayLike, "F P 2"],
    init: Reconstruction,
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
    weights: Float[ArrayLike, "F P"] | None = None,
    method: Method = "joint",
    loss: Loss = "squared",
    loss_scale: float | Float[ArrayLike, ""] | None = None,
    max_steps: int | None = None,
    options: LMOptions | None = None,
    try_mirror: bool = True,
    adjoint: optx.AbstractAdjoint | None = None,
    force: bool = False,
    layout: LayoutName | Layout = "auto",
    throw: bool = True,
) -> Reconstruction:
    """Refine shape and motion under full perspective (Poelman & Kanade 1997 section 5).

    Args:
        tracks: ``(F, P, 2)`` normalized image coordinates (unit focal length, see ``sfm_jax.camera``).
            NaN entries are missing observations.
        init: the starting ``Reconstruction`` (any model: from ``sfm_jax.factorize`` or a user's own);
            only its ``rotations``, ``positions``, ``points`` and ``mirror`` are used.
        mask: optional ``(F, P)`` bool, True where observed; combined with the NaN test of ``tracks``.
        weights: optional ``(F, P)`` inverse variances of the observations (as for ``factorize``); 0 drops
            one. Each error is scaled by ``sqrt(weight)``: costs and RMS are those of the whitened errors.
        method: ``"joint"`` (all 6F + 3P parameters by the Schur-complement LM engine) or
            ``"alternating"`` (the paper's per-frame / per-point fits, section 5.2).
        loss: ``"squared"`` (eq. 43), or the robust ``"huber"`` or ``"cauchy"`` applied to each
            observation's squared error norm.
        loss_scale: the robust loss's scale in normalized image units (where it turns from quadratic);
            default 2.5 sigma with sigma = median(|e_fp|) / 1.1774 at the start.
        max_steps: iteration limit: LM steps (``joint``, default 100) or sweeps (``alternating``, default
            500).
        options: the engine's tuning (:class:`sfm_jax.solve.LMOptions`, shared with ``bundle_adjust``):
            ``rtol`` (relative cost decrease that ends the solve, also the sweeps of ``alternating``),
            ``atol``, ``xtol``, ``linear_solver`` (``"auto"``: Cholesky on the formed reduced system while
            it is small, :func:`sfm_jax.solve.auto_linear_solver`), the CG settings and, for the sparse
            layout, the precisions; default ``LMOptions()``.
        try_mirror: when ``init.mirror`` is set, also refine the mirror solution and keep the better.
        adjoint: how to differentiate through the solve; default ``optimistix.ImplicitAdjoint`` with a
            dense SVD solve of the Hessian (which has the 7-dimensional gauge null space) up to 3000
            parameters, conjugate gradients beyond (:func:`sfm_jax.solve.default_adjoint`).
        force: refine even when ``init.result`` is a hard failure (``sfm_jax._results.is_hard_failure``:
            rank deficient, non-finite, insufficient data, degenerate, ...); without it such a start gives
            ``RESULTS.bad_init``. A soft code of ``init`` (a corrected, not positive definite Q; the mirror
            ambiguity; a step limit) never stops refinement; ``stats.init_result`` keeps it, so a caller
            can tell whether refinement recovered.
        layout: how the observations are stored during the solve (``method="joint"`` only), as in
            ``bundle_adjust``: ``"dense"``: ``(F, P)`` grids with a weight of 0 for what is missing
            (:class:`sfm_jax.solve.GridSystem`), time and memory ``O(F P)`` (the fastest layout when most
            entries are observed); ``"sparse"``: the list of the N observed entries, built on the host
            from ``mask`` (and the NaN test of ``tracks``) (:class:`sfm_jax.solve.ListSystem`), time and
            memory ``O(N)`` (and ``O(sum_p n_p^2)`` for its direct solver) with no ``(F, P)`` array inside
            the solve; a :class:`sfm_jax.solve.Layout` of that list from an earlier call (its
            ``stats``-free index arrays, reused); ``"auto"`` (default): ``"sparse"`` when the observed
            fraction ``N / (F P)`` is at most :data:`AUTO_SPARSE_MAX_DENSITY` and known on the host
            (``tracks`` and ``mask`` concrete), ``"dense"`` otherwise (and always with ``weights``), so
            under ``jit``, ``vmap`` or ``grad`` with traced tracks it stays dense. ``"sparse"`` needs the
            pattern on the host: a concrete ``mask``, or concrete ``tracks``; with traced ``tracks`` the
            mask alone decides and a NaN inside it gives ``RESULTS.nonfinite``. Both layouts minimise the
            same cost with the same engine and return the same fields and codes (they agree to about
            1e-9 relative in cost). Each new observation pattern compiles its own program.
        throw: raise when the result is not successful: a plain ``ResultError`` when called eagerly, at
            run time through ``eqx.error_if`` under a user's ``jit``; use ``throw=False`` under
            ``jax.vmap`` and inspect ``result``.

    Returns:
        A ``Reconstruction`` with ``model="perspective"``, in the gauge of section 5.2, its ``stats`` a
        :class:`sfm_jax.SolverStats`, ``M`` and ``T`` the paraperspective linearisation of the refined
        cameras (eqs. 20, 21), ``singular_values`` and ``Q`` carried over from ``init``, and ``mirror``
        the refined mirror solution (or None). ``result`` is ``RESULTS.successful``, ``not_converged``
        (step limit), ``stagnated`` or ``degenerate`` (the optimistix solve's own failure, kept by
        :func:`sfm_jax._results.from_optimistix`: a diverging or stagnating solve, a singular linear
        solve), ``insufficient_data`` (a frame with 1 or 2 or a point with a single
        observation: those parameters are set by the damping alone; frames and points with no
        observation at all are ignored and stay where ``init`` put them, as after
        :func:`reject_outliers`), ``behind_camera`` (an observed point at or behind its
        camera at the start or the end), ``nonfinite`` (NaN / inf in ``init`` or during the solve),
        ``collapsed`` (the points collapsed onto one or no camera moves: a zero cost there proves nothing)
        or ``bad_init`` (``init`` had failed hard and ``force`` was not given).

    Raises:
        ValueError: for bad shapes or options (at trace time).
    """
    from .._checks import check_mask, check_option, check_tracks, check_weights, warn_if_pixels

    check_option("refine", "method", method, METHODS)
    check_option("refine", "loss", loss, ("squared", "huber", "cauchy"))
    options = LMOptions() if options is None else options
    if not isinstance(options, LMOptions):
        raise ValueError(f"`refine(options=...)` must be a sfm_jax.solve.LMOptions; got {options!r}")
    options.check("refine")
    given_layout = layout if isinstance(layout, Layout) else None
    if given_layout is not None:
        layout = "sparse"
    check_option("refine", "layout", layout, LAYOUTS)
    if layout == "sparse" and method != "joint":
        raise ValueError(f"`refine(layout='sparse')` needs method='joint'; got method={method!r}")
    if layout == "sparse" and weights is not None:
        raise ValueError(
            "`refine(layout='sparse')` takes no `weights` (the list layout weighs every observation "
            "alike); got weights: use layout='dense' or 'auto', which is dense when weights are given"
        )
    if isinstance(tracks, jax.Array) or layout == "dense" or method != "joint":  # jax arrays: no copy
        tracks = check_tracks(
            "refine", tracks, min_frames=2, min_points=3, check_values=False
        )  # NaN: missing
        dtype = tracks.dtype
    else:  # host arrays stay on the host until the layout is known: the sparse one gathers N entries only
        tracks = np.asarray(tracks)
        if tracks.ndim != 3 or tracks.shape[-1] != 2 or tracks.shape[0] < 2 or tracks.shape[1] < 3:
            check_tracks("refine", tracks, min_frames=2, min_points=3, check_values=False)  # raises
        dtype = jax.dtypes.canonicalize_dtype(tracks.dtype)
        if not jnp.issubdtype(dtype, jnp.floating):
            dtype = jnp.result_type(float)
    F, P = tracks.shape[:2]
    _check_init(init, F, P)
    if isinstance(mask, jax.Array):
        mask = check_mask("refine", mask, (F, P))
    elif mask is not None:  # host masks stay on the host (the list layout reads the pattern there)
        mask = np.asarray(mask).astype(bool)
        if mask.shape != (F, P):
            raise ValueError(f"`refine(mask=...)` must have shape {(F, P)}; got {mask.shape}")
    linear_solver = options.linear_solver
    data = None
    if method == "joint" and layout != "dense":
        if layout == "auto":
            fraction = list_layout.observed_fraction(tracks, mask)
            use = weights is None and fraction is not None and fraction <= AUTO_SPARSE_MAX_DENSITY
        else:
            use = True
        if use:
            pattern = list_layout.observation_pattern(tracks, mask)
            if pattern is None:
                raise ValueError(
                    "`refine(layout='sparse')` must be able to list the observed entries on the host: "
                    "give a concrete `mask` (or concrete `tracks`); got traced tracks and "
                    f"{'no mask' if mask is None else 'a traced mask'}"
                )
            data, linear_solver = list_layout.prepare(
                tracks, pattern, F, P, linear_solver, dtype, given_layout
            )
            warn_if_pixels("refine", data.obs)
    if data is None:
        if not isinstance(tracks, jax.Array):
            tracks = check_tracks("refine", tracks, min_frames=2, min_points=3, check_values=False)
        if mask is not None:
            mask = jnp.asarray(mask)
        warn_if_pixels("refine", tracks, mask)
        if weights is not None:  # the package's convention: (F, P) non-negative inverse variances
            weights = check_weights("refine", weights, (F, P), dtype)
        if linear_solver == "auto":
            linear_solver = auto_linear_solver(6 * F, P * F * (F - 1) // 2, 6)
        data = _grid_observations(tracks, mask, weights)
    if max_steps is None:
        max_steps = 100 if method == "joint" else 500
    if adjoint is None:
        adjoint = default_adjoint(6 * F + 3 * P)
    if loss_scale is not None:
        loss_scale = jnp.asarray(loss_scale, dtype)
    cg: dict[str, Any] = dict(
        linear_solver=linear_solver, cg_rtol=float(options.cg_rtol), cg_max_iter=int(options.cg_max_iter)
    )
    schur_dtype, jacobian_dtype = options.precisions(linear_solver, dtype)
    systems = Systems(
        grid_system=GridSystem(**cg, preconditioner=options.preconditioner_for("grid")),
        list_system=ListSystem(
            **cg, preconditioner=options.preconditioner_for("list"), schur_precision=schur_dtype
        ),
        jacobian_dtype=jacobian_dtype,
    )
    sv, Q = jnp.asarray(init.singular_values), jnp.asarray(init.Q)

    def one(rec: Reconstruction) -> Reconstruction:
        R0, t0, S0 = (jnp.asarray(a, dtype) for a in (rec.rotations, rec.positions, rec.points))
        return refine_start(
            data,
            R0,
            t0,
            S0,
            sv,
            Q,
            loss_scale,
            init.result,
            bool(force),
            systems=systems,
            method=method,
            loss=loss,
            max_steps=int(max_steps),
            options=options,
            adjoint=adjoint,
        )

    main = one(init)
    # The mirror start runs the same compiled program again. One vmapped program over both starts was
    # measured slower (1.3-1.8x the steady time, 1.3-2.8x the compile): a vmapped while loop runs until
    # both starts stop, doing both starts' work in every iteration.
    if try_mirror and init.mirror is not None:
        _check_init(init.mirror, F, P)
        main = pick(main, one(init.mirror))
    main = jax.block_until_ready(main)  # the solve runs inside the BLAS-thread scope (a no-op on tracers)
    return raise_if_failed(main, main.result, throw, where="refine")


def _grid_observations_impl(tracks, mask, weights) -> GridObservations:
    """``(F, P)`` observations ``u``, ``v`` and weights ``w`` (``sqrt`` of inverse variances, 0 missing)."""
    observed = jnp.all(jnp.isfinite(tracks), axis=-1)
    if mask is not None:
        observed = observed & mask.astype(bool)
    w = observed.astype(tracks.dtype)
    if weights is not None:  # residuals scaled by sqrt(weight) (double where: no NaN gradient)
        ok = observed & (weights > 0)
        w = jnp.where(ok, jnp.sqrt(jnp.where(ok, weights, 1.0)), 0.0)
    u = jnp.where(observed, tracks[..., 0], 0.0)
    v = jnp.where(observed, tracks[..., 1], 0.0)
    return GridObservations(u=u, v=v, w=w)


_grid_observations = jit_quick_when_small(_grid_observations_impl)
