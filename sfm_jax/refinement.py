"""Perspective refinement of a reconstruction (Poelman & Kanade 1997 section 5, eqs. 40-44).

:func:`refine` minimises eq. (43), the sum over frames f and points p of the squared difference between the
tracked image coordinates and their perspective projections (eq. 41, unit focal length)

    u_fp = (i_f . s_p + x_f) / (k_f . s_p + z_f),    v_fp = (j_f . s_p + y_f) / (k_f . s_p + z_f),

over 6F + 3P parameters: per frame three rotation parameters and the translation (x_f, y_f, z_f) of
eq. (42), per point s_p. Rotations are parametrised by axis-angle increments on the current rotation
(``sfm_jax.rotations.rotation_from_axis_angle``), which has no gimbal singularity and is differentiable at
zero, unlike eq. (44)'s Euler angles. Two methods:

* ``method="joint"`` (default): Levenberg-Marquardt on all parameters at once, built on optimistix
  (``optimistix.least_squares`` with the custom solver ``SchurLevenbergMarquardt``): per-observation
  Jacobian blocks by forward-mode autodiff (of each residual pair with respect to its camera coordinates,
  with the rigid-motion chain rule exploited, so that 6 numbers per observation are stored instead of
  18), the point blocks eliminated by the Schur complement, the
  reduced camera system solved by Cholesky (small F) or by conjugate gradients with implicit Schur
  products and a 6x6 block-Jacobi preconditioner (large F; the damped camera blocks as in Ceres'
  ITERATIVE_SCHUR + JACOBI, or the diagonal blocks of the Schur complement), Ceres' damping update and
  termination tests on every step. The dense 2FP x (6F + 3P) Jacobian is never formed.
* ``method="alternating"``: the paper's method (section 5.2): a 6-parameter fit per frame with the shape
  fixed (all frames at once by ``jax.vmap``), then a 3-parameter fit per point with the motion fixed,
  repeated until a sweep gives no significant reduction.

Both reach the same minimum; ``joint`` converges in far fewer iterations.

Layouts (``layout=``, ``joint`` only): the dense ``(F, P)`` arrays above, with a weight of 0 for what is
missing, cost ``O(F P)`` per pass whatever the number N of observations; at low density ``layout="sparse"``
lists the N observed entries on the host once and solves with the bundle adjuster's engine
(``sfm_jax.bundle``, through ``sfm_jax/_refine/_sparse.py``), ``O(N)`` time and memory with no ``(F, P)``
array in the compiled solve. ``"auto"`` (default) picks sparse up to :data:`AUTO_SPARSE_MAX_DENSITY`
observed, when the pattern is known on the host (benchmarks/bundle_vs_refine.py measured the crossover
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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import ArrayLike, Bool, Float

from . import gauge as _gauge
from ._adjoint import default_adjoint
from ._refine import _sparse as sparse_layout
from ._refine._losses import LOSSES
from ._refine._solve import COLLAPSE_TOL as COLLAPSE_TOL
from ._refine._solve import STATIC_TOL as STATIC_TOL
from ._refine._solve import _degenerate as _degenerate
from ._refine._solve import _solve as _solve
from ._refine._solve import orthonormalize as _orthonormalize  # noqa: F401
from ._refine._solve import pick as _pick
from ._refine._solve import reconstruction_from as _reconstruction_from  # noqa: F401
from ._refine._solve import refine_one as _refine_one
from ._refine._stats import RefineStats as RefineStats
from ._results import raise_if_failed
from .reconstruction import Reconstruction

# The private names of the solve imported above (_degenerate, _solve, _orthonormalize, _reconstruction_from)
# stay importable from here for older code; the sparse layout (_refine/_sparse.py) imports them from _solve.

__all__ = [
    "refine",
    "refine_sparse",
    "RefineStats",
    "canonical_gauge",
    "METHODS",
    "LINEAR_SOLVERS",
    "PRECONDITIONERS",
    "AUTO_CHOLESKY_MAX_FRAMES",
    "LAYOUTS",
    "AUTO_SPARSE_MAX_DENSITY",
    "COLLAPSE_TOL",
    "STATIC_TOL",
]

METHODS = ("joint", "alternating")
LINEAR_SOLVERS = ("auto", "cholesky", "pcg")
PRECONDITIONERS = ("jacobi", "schur_jacobi")
#: ``linear_solver="auto"`` uses Cholesky on the formed reduced camera system up to this many frames,
#: implicit-Schur PCG beyond (measured in benchmarks/refine.py).
AUTO_CHOLESKY_MAX_FRAMES = 32
LAYOUTS = ("auto", "dense", "sparse")
#: ``layout="auto"`` refines over the list of observed entries (the bundle adjuster's sparse engine) when at
#: most this fraction of the ``F x P`` entries is observed, on the dense ``(F, P)`` arrays above it
#: (measured in benchmarks/bundle_vs_refine.py: at 100 frames x 1,000 points the dense layout is 1.35-1.45x
#: faster at 20 % density, the sparse one 2.3-10x faster at 10 % and 17-19x at 5 %; dense is 9-11x faster
#: fully visible).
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


def refine(
    tracks: Float[ArrayLike, "F P 2"],
    init: Reconstruction,
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
    weights: Float[ArrayLike, "F P"] | None = None,
    method: str = "joint",
    loss: str = "squared",
    loss_scale: float | Float[ArrayLike, ""] | None = None,
    max_steps: int | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-10,
    xtol: float = 1e-8,
    linear_solver: str = "auto",
    preconditioner: str = "jacobi",
    try_mirror: bool = True,
    adjoint: optx.AbstractAdjoint | None = None,
    force: bool = False,
    layout: str = "auto",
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
        method: ``"joint"`` (all 6F + 3P parameters by Schur-complement LM) or ``"alternating"`` (the
            paper's per-frame / per-point fits, section 5.2).
        loss: ``"squared"`` (eq. 43), or the robust ``"huber"`` or ``"cauchy"`` applied to each
            observation's squared error norm.
        loss_scale: the robust loss's scale in normalized image units (where it turns from quadratic);
            default 2.5 sigma with sigma = median(|e_fp|) / 1.1774 at the start.
        max_steps: iteration limit: LM steps (``joint``, default 100) or sweeps (``alternating``, default
            500).
        rtol: relative cost decrease at which an accepted step (``joint``) or sweep (``alternating``)
            ends the solve (Ceres' ``function_tolerance``).
        atol: ``joint`` also stops when the largest gradient component is at most ``atol``.
        xtol: ``joint`` also stops when the step is below ``xtol * (|x| + xtol)``.
        linear_solver: reduced camera solver for ``joint``: ``"cholesky"``, ``"pcg"`` or ``"auto"``
            (Cholesky up to ``AUTO_CHOLESKY_MAX_FRAMES`` frames, PCG beyond).
        preconditioner: block-Jacobi preconditioner of the ``"pcg"`` solver: ``"jacobi"`` (the damped 6x6
            camera blocks, free to build; Ceres' JACOBI for ITERATIVE_SCHUR) or ``"schur_jacobi"`` (the
            6x6 diagonal blocks of the reduced system: one more pass over the Jacobians per step, often
            fewer iterations).
        try_mirror: when ``init.mirror`` is set, also refine the mirror solution and keep the better.
        adjoint: how to differentiate through the solve; default ``optimistix.ImplicitAdjoint`` with a
            dense SVD solve of the Hessian (which has the 7-dimensional gauge null space) up to 3000
            parameters, conjugate gradients beyond. The SVD case is the same pseudo-inverse solve without
            optimistix's host callback (``sfm_jax._adjoint``), so that its programs persist in JAX's
            compilation cache.
        layout: how the observations are stored during the solve (``method="joint"`` only):
            ``"dense"``: ``(F, P)`` arrays with a weight of 0 for what is missing, time and memory
            ``O(F P)`` (the fastest layout when most entries are observed); ``"sparse"``: the list of the
            N observed entries, built on the host from ``mask`` (and the NaN test of ``tracks``), solved
            by the bundle adjuster's engine (``sfm_jax.bundle``), time and memory ``O(N)`` (and
            ``O(sum_p n_p^2)`` for its direct solver) with no ``(F, P)`` array inside the solve;
            ``"auto"`` (default): ``"sparse"`` when the observed fraction ``N / (F P)`` is at most
            :data:`AUTO_SPARSE_MAX_DENSITY` and known on the host (``tracks`` and ``mask`` concrete),
            ``"dense"`` otherwise (and always with ``weights``), so under ``jit``, ``vmap`` or ``grad`` with
            traced tracks it stays dense.
            ``"sparse"`` needs the pattern on the host: a concrete ``mask``, or concrete ``tracks``; with
            traced ``tracks`` the mask alone decides and a NaN inside it gives ``RESULTS.nonfinite``. Both
            layouts minimise the same cost with the same LM rules and return the same fields and codes
            (they agree to about 1e-9 relative in cost); in the sparse layout ``linear_solver="auto"``
            follows ``sj.bundle_adjust`` (Cholesky on the formed reduced system up to 2000 unknowns) and
            ``"pcg"`` always uses the ``"schur_jacobi"`` preconditioner. Each new observation pattern
            compiles its own program.
        force: refine even when ``init.result`` is a hard failure (``sfm_jax._results.is_hard_failure``:
            rank deficient, non-finite, insufficient data, degenerate, ...); without it such a start gives
            ``RESULTS.bad_init``. A soft code of ``init`` (a corrected, not positive definite Q; the mirror
            ambiguity; a step limit) never stops refinement; ``stats.init_result`` keeps it, so a caller
            can tell whether refinement recovered.
        throw: raise when the result is not successful: a plain ``ResultError`` when called eagerly, at
            run time through ``eqx.error_if`` under a user's ``jit``; use ``throw=False`` under
            ``jax.vmap`` and inspect ``result``.

    Returns:
        A ``Reconstruction`` with ``model="perspective"``, in the gauge of section 5.2, its ``stats`` a
        :class:`RefineStats`, ``M`` and ``T`` the paraperspective linearisation of the refined cameras
        (eqs. 20, 21), ``singular_values`` and ``Q`` carried over from ``init``, and ``mirror`` the refined
        mirror solution (or None). ``result`` is ``RESULTS.successful``, ``not_converged`` (step limit),
        ``stagnated`` or ``degenerate`` (the optimistix solve's own failure, kept by
        :func:`sfm_jax._results.from_optimistix`: a diverging or stagnating solve, a singular linear solve),
        ``insufficient_data`` (a frame with 1 or 2 or a point with a single
        observation: those parameters are set by the damping alone; frames and points with no
        observation at all are ignored and stay where ``init`` put them, as after
        :func:`reject_outliers`), ``behind_camera`` (an observed point at or behind its
        camera at the start or the end), ``nonfinite`` (NaN / inf in ``init`` or during the solve),
        ``collapsed`` (the points collapsed onto one or no camera moves: a zero cost there proves nothing)
        or ``bad_init`` (``init`` had failed hard and ``force`` was not given).

    Raises:
        ValueError: for bad shapes or options (at trace time).
    """
    from ._checks import check_option, check_tracks, check_weights, warn_if_pixels

    check_option("refine", "method", method, METHODS)
    check_option("refine", "loss", loss, LOSSES)
    check_option("refine", "linear_solver", linear_solver, LINEAR_SOLVERS)
    check_option("refine", "preconditioner", preconditioner, PRECONDITIONERS)
    check_option("refine", "layout", layout, LAYOUTS)
    if layout == "sparse" and method != "joint":
        raise ValueError(f"`refine(layout='sparse')` needs method='joint'; got method={method!r}")
    if layout == "sparse" and weights is not None:
        raise ValueError(
            "`refine(layout='sparse')` takes no `weights` (the bundle engine weighs every observation "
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
    if mask is not None:
        if not isinstance(mask, jax.Array | np.ndarray):  # lists, scalars: to NumPy (jax arrays stay put)
            mask = np.asarray(mask)
        if tuple(mask.shape) != (F, P):
            raise ValueError(f"`refine(mask=...)` must have shape ({F}, {P}); got {tuple(mask.shape)}")
    sparse = None
    if method == "joint" and layout != "dense":
        if layout == "auto":
            fraction = sparse_layout.observed_fraction(tracks, mask)
            use = weights is None and fraction is not None and fraction <= AUTO_SPARSE_MAX_DENSITY
        else:
            use = True
        if use:
            pattern = sparse_layout.observation_pattern(tracks, mask)
            if pattern is None:
                raise ValueError(
                    "`refine(layout='sparse')` must be able to list the observed entries on the host: "
                    "give a concrete `mask` (or concrete `tracks`); got traced tracks and "
                    f"{'no mask' if mask is None else 'a traced mask'}"
                )
            sparse = sparse_layout.prepare(tracks, pattern, init, linear_solver, dtype)
            warn_if_pixels("refine", sparse.observations)
            linear_solver = sparse.linear_solver
    if sparse is None:
        if not isinstance(tracks, jax.Array):
            tracks = check_tracks("refine", tracks, min_frames=2, min_points=3, check_values=False)
        if mask is not None:
            mask = jnp.asarray(mask)
        warn_if_pixels("refine", tracks, mask)
    if max_steps is None:
        max_steps = 100 if method == "joint" else 500
    if linear_solver == "auto":
        linear_solver = "cholesky" if F <= AUTO_CHOLESKY_MAX_FRAMES else "pcg"
    if adjoint is None:
        adjoint = default_adjoint(6 * F + 3 * P)
    if weights is not None:  # the package's convention: (F, P) non-negative inverse variances
        weights = check_weights("refine", weights, (F, P), dtype)
    if loss_scale is not None:
        loss_scale = jnp.asarray(loss_scale, dtype)
    steps, rtol, atol, xtol = int(max_steps), float(rtol), float(atol), float(xtol)
    sv, Q = jnp.asarray(init.singular_values), jnp.asarray(init.Q)

    def one(rec: Reconstruction) -> Reconstruction:
        R0, t0, S0 = (jnp.asarray(a, dtype) for a in (rec.rotations, rec.positions, rec.points))
        if sparse is not None:
            return sparse_layout.refine_one(
                sparse.observations,
                sparse.camera_index,
                sparse.point_index,
                sparse.layout,
                R0,
                t0,
                S0,
                sv,
                Q,
                loss_scale,
                init.result,
                bool(force),
                loss=loss,
                linear_solver=linear_solver,
                max_steps=steps,
                rtol=rtol,
                atol=atol,
                xtol=xtol,
                adjoint=adjoint,
            )
        return _refine_one(
            tracks,
            mask,
            R0,
            t0,
            S0,
            sv,
            Q,
            loss_scale,
            init.result,
            bool(force),
            weights=weights,
            method=method,
            loss=loss,
            linear_solver=linear_solver,
            preconditioner=preconditioner,
            max_steps=steps,
            rtol=rtol,
            atol=atol,
            xtol=xtol,
            adjoint=adjoint,
        )

    main = one(init)
    # The mirror start runs the same compiled program again. One vmapped program over both starts was
    # measured slower (benchmarks/refine_mirror_vmap.py: 1.3-1.8x the steady time, 1.3-2.8x the compile):
    # a vmapped while loop runs until both starts stop, doing both starts' work in every iteration.
    if try_mirror and init.mirror is not None:
        _check_init(init.mirror, F, P)
        main = _pick(main, one(init.mirror))
    return raise_if_failed(main, main.result, throw, where="refine")


def refine_sparse(
    tracks: Float[ArrayLike, "F P 2"],
    init: Reconstruction,
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
    **options,
) -> Reconstruction:
    """``sj.refine(tracks, init, mask=mask, layout="sparse", **options)``.

    Kept for the first version's callers (it was ``sj.bundle.refine_sparse``): the sparse layout lives in
    ``sj.refine`` itself, with the same arguments, mirror handling (both starts refined, the better kept),
    result codes and ``throw=``.
    """
    return refine(tracks, init, mask=mask, layout="sparse", **options)
