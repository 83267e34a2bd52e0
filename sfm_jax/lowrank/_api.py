"""``low_rank`` and ``affine_low_rank``: random starts of the core, the best pick, gauge and results."""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, PRNGKeyArray

from .._checks import is_concrete
from .._results import RESULTS
from ..runtime import jit_quick_when_small, scoped_blas_threads, use_default_compilation_cache
from . import _rowvp
from ._prepare import _check_int, _check_options, _groups, _pairs, _prepare
from ._rowvp import _Problem
from ._types import AffineLowRankResult, LowRankResult

NUM_STARTS = 5
"""Default number of random starts of :func:`low_rank`, :func:`affine_low_rank` and
``factorize(..., mask=)``."""


AGREE_RTOL = 1e-6
"""Starts whose cost is within ``AGREE_RTOL`` (relative) of the best start's count as agreeing with it
(``LowRankResult.agree``): several independent starts that agree are a cheap sign that the best is the
global optimum."""


def _key_arg(key):
    """``key`` as a program argument: a PRNG key as it is, ``None`` (seed 0) or an int seed as an array.

    The seed becomes a key inside the program, so that no seeding program is compiled eagerly.
    """
    if key is None:
        key = 0
    if isinstance(key, int | np.integer):
        return np.asarray(int(key), np.int64 if jax.config.read("jax_enable_x64") else np.int32)
    return key


def _keys(key, num_starts):
    """``num_starts`` keys split from ``key`` (a PRNG key or an integer seed; inside the program)."""
    if not jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key(key)
    return jax.random.split(key, num_starts)


def _slots(num_starts: int) -> int:
    """The starts a program has room for: ``num_starts``, at least :data:`NUM_STARTS`.

    Up to :data:`NUM_STARTS` starts (and with or without ``init``) one compiled program serves: the
    unused slots are skipped inside it, so that a warm-started re-fit (one start) reuses the program of
    the cold fit (five).
    """
    return max(int(num_starts), NUM_STARTS)


def _options(W, max_steps, rtol, damping, max_trials, num_starts):
    """The numeric options as arrays (traced in the program: a new value is no new program)."""
    dtype = np.dtype(W.dtype)
    return (
        np.int32(max_steps),
        np.asarray(rtol, dtype),
        np.asarray(damping, dtype),
        np.int32(max_trials),
        np.int32(num_starts),
    )


def _check_init(fn: str, init, m: int, dtype):
    """``affine_low_rank``'s ``init`` as ``(Ũ (m, 4), used)``: ``[M̂, T]`` of a previous fit, or zeros.

    ``init`` is None, an :class:`AffineLowRankResult` or a pair ``(Mhat (m, 3), T (m,))``; concrete values
    must be finite. ``used`` is a boolean array (traced in the program, so that a start from ``init`` and
    random starts only share one compiled program).
    """
    if init is None:
        return np.zeros((m, 4), dtype), np.asarray(False)
    if isinstance(init, AffineLowRankResult):
        init = (init.Mhat, init.T)
    if not isinstance(init, tuple | list) or len(init) != 2:
        raise ValueError(
            f"`{fn}(init=...)` must be a pair (Mhat, T) of shapes ({m}, 3) and ({m},), or an "
            f"AffineLowRankResult; got {type(init).__name__}"
        )
    Mhat, T = init
    shapes = (tuple(np.shape(Mhat)), tuple(np.shape(T)))
    if shapes != ((m, 3), (m,)):
        raise ValueError(
            f"`{fn}(init=...)` must be a pair (Mhat, T) of shapes ({m}, 3) and ({m},); got shapes "
            f"{shapes[0]} and {shapes[1]}"
        )
    if is_concrete(Mhat) and is_concrete(T):
        U = np.concatenate([np.asarray(Mhat, dtype), np.asarray(T, dtype)[:, None]], axis=1)
        if not np.all(np.isfinite(U)):
            bad = int(np.sum(~np.isfinite(U)))
            raise ValueError(f"`{fn}(init=...)` must be finite; got {bad} non-finite values")
        return U, np.asarray(True)
    U = jnp.concatenate([jnp.asarray(Mhat, dtype), jnp.asarray(T, dtype)[:, None]], axis=1)
    return U, np.asarray(True)


def _first(res, num_starts: int):
    """``res`` with its per-start fields cut to the ``num_starts`` requested (from :func:`_slots`)."""
    if res.rms.shape[0] == num_starts:
        return res
    fields = lambda t: (t.rms, t.cost, t.iterations, t.evaluations, t.result)  # noqa: E731

    def cut(x):  # on the host when concrete: no slicing program is compiled
        return jax.device_put(np.asarray(x)[:num_starts]) if is_concrete(x) else x[:num_starts]

    return eqx.tree_at(fields, res, jax.tree.map(cut, fields(res)))


def _summary(prob, obs, W, r, U, V, cost, stop):
    """Per-start RMS and status, the best start and how many agree (U (S, m, r+q), V (S, n, r))."""
    num_starts, n = V.shape[0], W.shape[1]
    q = prob.C.shape[1]
    dtype = W.dtype
    nobs = jnp.sum(obs)
    row_counts = jnp.sum(obs, axis=1)
    col_counts = jnp.sum(obs, axis=0)
    # Rows or columns with no observation at all (e.g. tracks masked out by a rejection) are ignored
    # (their factor rows come out as zeros); any other with too few observations leaves the fit undetermined.
    insufficient = jnp.any((row_counts > 0) & (row_counts < r + q))
    insufficient = insufficient | jnp.any((col_counts > 0) & (col_counts < r))
    Vt = jnp.concatenate([V, jnp.broadcast_to(prob.C, (num_starts, n, q))], axis=2)
    fit = jnp.einsum("sik,sjk->sij", U, Vt)
    res = jnp.where(obs[None], fit - W[None], 0)
    rms = jnp.sqrt(jnp.sum(res * res, axis=(1, 2)) / jnp.maximum(nobs, 1))
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(U), axis=(1, 2))
    finite = finite & jnp.all(jnp.isfinite(V), axis=(1, 2))

    def code(stop_s, finite_s):
        status = RESULTS.where(stop_s == _rowvp._CONVERGED, RESULTS.successful, RESULTS.not_converged)
        status = RESULTS.where(stop_s == _rowvp._STAGNATED, RESULTS.stagnated, status)
        status = RESULTS.where(finite_s, status, RESULTS.nonfinite)
        return RESULTS.where(insufficient, RESULTS.insufficient_data, status)

    status = jax.vmap(code)(stop, finite)
    cost_ok = jnp.where(finite, cost, jnp.inf)
    best = jnp.argmin(cost_ok)
    agree = jnp.sum(cost_ok <= cost_ok[best] * (1 + AGREE_RTOL) + jnp.finfo(dtype).tiny)
    return rms, status, best, agree


def _starts(prob, obs, W, key, r, slots, opts, vmap_starts, start=None):
    """Every start of the engine (``_rowvp``) and the summary, inside one program.

    ``slots`` (static) starts have room; the first ``opts[4]`` (traced) run, the others are skipped and
    never picked. ``start`` is ``(Ũ (m, r + q), used)``: when ``used``, the first start begins at Ũ with
    no ridge continuation (a warm start at or near an optimum: the ridge would pull it away), the others
    draw U from a standard normal. The starts run one after another inside the program (``lax.map``;
    ``vmap_starts`` batches them instead), so that one call is one execution: independent solves
    dispatched as separate programs ran concurrently on XLA:CPU's intra-op thread pool, each parking pool
    workers, and on the SIFT tracks of templeRing (47 x 7,484) the pool could wedge with every worker
    waiting.
    """
    max_steps, rtol, damping, max_trials, num_starts = opts
    m, n = W.shape
    q = prob.C.shape[1]
    dtype = W.dtype
    keys = _keys(key, slots)
    U0 = jax.vmap(lambda k: jax.random.normal(k, (m, r + q), dtype))(keys)  # (S, m, r + q) ~ N(0, 1)
    index = jnp.arange(slots)
    warm = jnp.zeros((slots,), bool)
    if start is not None:
        warm = (index == 0) & start[1]
        U0 = jnp.where(warm[:, None, None], jnp.asarray(start[0], dtype)[None], U0)
    mu0 = jnp.where(warm, 0, _rowvp.MU0).astype(dtype)
    active = index < num_starts

    def one(args):
        u0, mu0_s, active_s = args

        def solve(_):
            return _rowvp._solve(
                prob, u0, max_steps, rtol, damping, max_trials, _rowvp.DOWN, mu0_s, _rowvp.MU_DECAY
            )

        def skip(_):
            zero = jnp.asarray(0, jnp.int32)
            inf = jnp.asarray(jnp.inf, dtype)
            return u0, jnp.zeros((n, r), dtype), inf, zero, zero, zero, inf

        return jax.lax.cond(active_s, solve, skip, None)

    if vmap_starts:
        U, V, cost, iters, trials, stop, _ = jax.vmap(one)((U0, mu0, active))
    else:
        U, V, cost, iters, trials, stop, _ = jax.lax.map(one, (U0, mu0, active))
    rms, status, best, agree = _summary(prob, obs, W, r, U, V, jnp.where(active, cost, jnp.inf), stop)
    return U[best], V[best], cost, rms, iters, trials, status, best, agree


def _low_rank_fit(prob, obs, W, key, opts, r, slots, vmap_starts) -> LowRankResult:
    """:func:`low_rank`'s computation after the host-side preparation (one program, ``slots`` starts)."""
    out = _starts(prob, obs, W, key, r, slots, opts, vmap_starts)
    U, V, cost, rms, iters, trials, status, best, agree = out
    Ub, Vb, s = _balanced(U, V)
    return LowRankResult(
        U=Ub,
        V=Vb,
        singular_values=s,
        rms=rms,
        cost=cost,
        iterations=iters,
        evaluations=trials,
        best=best,
        agree=agree,
        result=status,
    )


def _affine_fit(prob, obs, W, key, opts, start, slots, vmap_starts) -> AffineLowRankResult:
    """:func:`affine_low_rank`'s computation after the host-side preparation (traced: one program).

    ``start`` is :func:`_check_init`'s ``(Ũ, used)``; ``slots`` (static) as in :func:`_starts`.
    """
    U, V, cost, rms, iters, trials, status, best, agree = _starts(
        prob, obs, W, key, 3, slots, opts, vmap_starts, start
    )
    # Gauge: centroid of the observed points at the origin (U = [U3, T], U3 orthonormal; V the points'
    # factor); points never observed (e.g. masked-out tracks) are put at the centroid, where they do not
    # move it.
    seen = jnp.any(prob.D != 0, axis=0)
    sbar = jnp.sum(jnp.where(seen[:, None], V, 0), axis=0) / jnp.maximum(jnp.sum(seen), 1)
    T = U[:, 3] + U[:, :3] @ sbar
    Mhat, Shat_t, s = _balanced(U[:, :3], jnp.where(seen[:, None], V - sbar[None, :], 0))
    return AffineLowRankResult(
        Mhat=Mhat,
        Shat=Shat_t.T,
        T=T,
        singular_values=s,
        rms=rms,
        cost=cost,
        iterations=iters,
        evaluations=trials,
        best=best,
        agree=agree,
        result=status,
    )


_low_rank_jit = jit_quick_when_small(
    _low_rank_fit, static_argnames=("r", "slots", "vmap_starts"), large_options=_rowvp.LARGE_COMPILE_OPTIONS
)
_affine_jit = jit_quick_when_small(
    _affine_fit, static_argnames=("slots", "vmap_starts"), large_options=_rowvp.LARGE_COMPILE_OPTIONS
)


def _balanced(Q, V):
    """Balanced SVD form of ``Q Vᵀ`` with Q orthonormal (m, r): (U, V, singular values)."""
    Y, s, Zt = jnp.linalg.svd(V, full_matrices=False)  # V = Y s Zt
    root = jnp.sqrt(s)
    return (Q @ Zt.T) * root[None, :], Y * root[None, :], s


@scoped_blas_threads()
def low_rank(
    W: Float[ArrayLike, "m n"],
    mask: Bool[ArrayLike, "m n"] | None,
    rank: int,
    *,
    weights: Float[ArrayLike, "m n"] | None = None,
    key: PRNGKeyArray | int | None = None,
    num_starts: int = NUM_STARTS,
    max_steps: int = 500,
    rtol: float = 1e-10,
    damping: float = 1e-4,
    max_trials: int = 50,
    vmap_starts: bool = False,
    side: Literal["auto", "rows", "columns"] = "auto",
) -> LowRankResult:
    """Weighted rank-``rank`` factorization ``W ≈ U Vᵀ`` on the observed entries (damped RW2 VarPro).

    Minimises ``½ Σ mask·weight·(U Vᵀ − W)²`` over U and V (no centring, no constraint) by variable
    projection (Hong & Fitzgibbon's DRW2P with a ridge continuation; see the module docstring): the
    factor of the shorter side is iterated with Levenberg–Marquardt steps on its Grassmannian, the other
    is eliminated in closed form, from ``num_starts`` random starts, and the best is returned. With
    complete data and unit weights the optimum is the truncated SVD of W (Eckart–Young), which this
    reaches from any start.

    Args:
        W: ``(m, n)`` matrix; entries where ``mask`` is false may hold anything, NaN included.
        mask: ``(m, n)`` boolean (or 0/1) array, true where W is observed; ``None`` means "where W is
            finite". Non-finite entries of W count as missing whatever the mask says.
        rank: the rank r of the fit, ``1 <= r <= min(m, n)``.
        weights: optional ``(m, n)`` confidence weights, multiplying the squared residuals: use
            ``weight = 1 / sigma**2`` (inverse variance) for a measurement of standard deviation sigma.
            Must be finite and >= 0 on the observed entries; 0 means missing.
        key: a ``jax.random`` key (or an integer seed) for the random starts (default
            ``jax.random.key(0)``); each start draws the iterated factor from a standard normal.
        num_starts: number of random starts (>= 1, default :data:`NUM_STARTS`). Starts are independent;
            the one with the lowest cost is returned, every start's RMS and status are reported and
            ``agree`` counts the starts that reached the best cost.
        max_steps: cap on accepted Levenberg–Marquardt steps per start (status ``not_converged``).
        rtol: stop when an accepted step lowers the cost by less than ``rtol`` times the cost (status
            ``successful``), once the continuation is over. Keep it tight (1e-10): looser tolerances
            stop on plateaus.
        damping: initial Levenberg–Marquardt damping, relative to the mean diagonal of the Gauss–Newton
            matrix at the start (multiplied by 10 after a rejected trial, divided by 10 after an
            accepted one, floor 1e-14 of that scale).
        max_trials: rejected trials in a row after which a start stops as ``stagnated``.
        vmap_starts: run the starts as one vmapped solve rather than one after another (a vmapped loop
            runs every start to the slowest one).
        side: which factor is iterated: ``"rows"`` (U, one row per row of W; the linear system has
            ``m * rank`` unknowns), ``"columns"`` (V: the same on the transpose) or ``"auto"`` (default:
            the shorter side, i.e. the smaller system).

    Returns:
        A :class:`LowRankResult`; ``result`` holds each start's status.

    Raises:
        ValueError: for a W that is not a matrix, a mask or weights of another shape, negative or
            non-finite weights (concrete input), a bad ``rank``, ``num_starts``, ``max_steps``,
            ``max_trials``, ``damping`` or ``side``.
    """
    fn = "low_rank"
    W0 = W if isinstance(W, jax.Array) else jnp.asarray(W)
    if W0.ndim != 2:
        raise ValueError(f"`{fn}(W=...)` must be a matrix of shape (m, n); got shape {tuple(W0.shape)}")
    _check_int(fn, "rank", rank, 1, min(W0.shape))
    _check_options(fn, num_starts, max_steps, max_trials, damping, side)
    use_default_compilation_cache()
    if side == "columns" or (side == "auto" and W0.shape[0] > W0.shape[1]):
        tr = lambda x: None if x is None else jnp.asarray(x).T  # noqa: E731
        res = low_rank(
            W0.T,
            tr(mask),
            rank,
            weights=tr(weights),
            key=key,
            num_starts=num_starts,
            max_steps=max_steps,
            rtol=rtol,
            damping=damping,
            max_trials=max_trials,
            vmap_starts=vmap_starts,
            side="rows",
        )
        return eqx.tree_at(lambda t: (t.U, t.V), res, (res.V, res.U))
    W, D, Wc, obs = _prepare(fn, W0, mask, weights, 1, 1)
    n = W.shape[1]
    Dg, group = _groups(D)
    pairs, inv = _pairs(Dg, group)
    prob = _Problem(Wc=Wc, D=D, C=np.zeros((n, 0), W.dtype), Dg=Dg, group=group, pairs=pairs, inv=inv)
    opts = _options(W, max_steps, rtol, damping, max_trials, num_starts)
    res = _low_rank_jit(
        prob, obs, W, _key_arg(key), opts, r=rank, slots=_slots(num_starts), vmap_starts=bool(vmap_starts)
    )
    # the solve runs inside the BLAS-thread scope (no-op on tracers)
    return jax.block_until_ready(_first(res, num_starts))


@scoped_blas_threads()
def affine_low_rank(
    W: Float[ArrayLike, "m n"],
    mask: Bool[ArrayLike, "m n"] | None,
    *,
    weights: Float[ArrayLike, "m n"] | None = None,
    key: PRNGKeyArray | int | None = None,
    num_starts: int = NUM_STARTS,
    max_steps: int = 500,
    rtol: float = 1e-10,
    damping: float = 1e-4,
    max_trials: int = 50,
    vmap_starts: bool = False,
    init: AffineLowRankResult | tuple[Float[ArrayLike, "m 3"], Float[ArrayLike, " m"]] | None = None,
) -> AffineLowRankResult:
    """Affine factorization ``W ≈ M̂ Ŝ + T 1ᵀ`` with missing and weighted entries, T estimated jointly.

    This is :func:`low_rank` with rank 4 whose last column of V is held fixed to ones, ``U = [M̂, T]``,
    ``V = [Ŝᵀ, 1]``: the constraint is built into the variable projection (the same engine, iterating
    ``U = [M̂, T]`` with M̂'s columns orthonormal, each point's column of Ŝ eliminated in closed form, T
    iterated jointly with M̂), not applied by centring afterwards. The gauge is then fixed so that Ŝ's rows
    have zero mean over the points, which with complete, unit-weight data makes T the row means of W (eq. 25)
    and ``M̂ Ŝ`` the rank-3 SVD of W* = W − T1ᵀ (eqs. 26-27, Poelman & Kanade 1997); section 7.2 uses
    this confidence-weighted decomposition for its aerial sequence.

    Args:
        W: ``(2F, P)`` measurement matrix (eq. 5 layout; any ``(m, n)`` with m >= 4, n >= 4 works).
        mask: ``(2F, P)`` boolean, true where observed (a point missing in frame f is false in both its u
            and v rows), or ``None`` for "where W is finite".
        weights: optional ``(2F, P)`` confidence weights multiplying the squared residuals,
            ``weight = 1 / sigma**2``.
        key: a ``jax.random`` key (or an integer seed) for the random starts (default
            ``jax.random.key(0)``); each start draws the iterated factor from a standard normal.
        num_starts: number of random starts (>= 1, default :data:`NUM_STARTS`). Starts are independent;
            the one with the lowest cost is returned, every start's RMS and status are reported and
            ``agree`` counts the starts that reached the best cost.
        max_steps: cap on accepted Levenberg–Marquardt steps per start (status ``not_converged``).
        rtol: stop when an accepted step lowers the cost by less than ``rtol`` times the cost (status
            ``successful``). Keep it tight (1e-10): looser tolerances stop on plateaus.
        damping: initial Levenberg–Marquardt damping, relative to the mean diagonal of the Gauss–Newton
            matrix at the start (multiplied by 10 after a rejected trial, divided by 10 after an
            accepted one, floor 1e-14), as in :func:`low_rank`.
        max_trials: rejected trials in a row after which a start stops as ``stagnated``.
        vmap_starts: run the starts as one vmapped solve rather than one after another. Default False:
            one after another is faster per start (``benchmarks/lowrank.py``), since a vmapped loop
            runs every start to the slowest. Either way all starts are one compiled program, run once.
        init: a warm start, ``(Mhat (m, 3), T (m,))`` or the :class:`AffineLowRankResult` of a previous
            fit (e.g. of the same W with a few entries masked out since): the first start begins at
            ``[M̂, T]``, with no ridge continuation (it would pull a start that is already near an
            optimum away from it), and the other ``num_starts - 1`` are random. With ``num_starts=1`` the
            fit is a local refinement of ``init``; ``agree`` then says nothing. Up to :data:`NUM_STARTS`
            starts, with or without ``init``, share one compiled program.

    Returns:
        An :class:`AffineLowRankResult`; ``result`` is ``insufficient_data`` for every start when a point
        is observed in fewer than 3 rows (a single frame) or a row has fewer than 4 observed points.

    Raises:
        ValueError: for a W that is not an ``(m, n)`` matrix with m, n >= 4, a mask or weights of another
            shape, bad weights, a bad ``num_starts`` / ``max_steps`` / ``max_trials`` / ``damping``, or
            an ``init`` that is not a pair of shapes ``(m, 3)`` and ``(m,)`` or (concrete) not finite.
    """
    use_default_compilation_cache()
    prob, obs, W, seed, opts, start = _affine_setup(
        "affine_low_rank", W, mask, weights, key, num_starts, max_steps, rtol, damping, max_trials, init
    )
    res = _affine_jit(
        prob, obs, W, seed, opts, start, slots=_slots(num_starts), vmap_starts=bool(vmap_starts)
    )
    # the solve runs inside the BLAS-thread scope (no-op on tracers)
    return jax.block_until_ready(_first(res, num_starts))


def _affine_setup(
    fn,
    W,
    mask,
    weights,
    key=None,
    num_starts=NUM_STARTS,
    max_steps=500,
    rtol=1e-10,
    damping=1e-4,
    max_trials=50,
    init=None,
):
    """Checks and host-side preparation of :func:`affine_low_rank`: ``(prob, obs, W, key, opts, start)``."""
    _check_options(fn, num_starts, max_steps, max_trials, damping)
    W, D, Wc, obs = _prepare(fn, W, mask, weights, 4, 4)
    start = _check_init(fn, init, W.shape[0], W.dtype)
    n = W.shape[1]
    Dg, group = _groups(D)
    pairs, inv = _pairs(Dg, group)
    xp = np if isinstance(D, np.ndarray) else jnp
    prob = _Problem(Wc=Wc, D=D, C=xp.ones((n, 1), W.dtype), Dg=Dg, group=group, pairs=pairs, inv=inv)
    opts = _options(W, max_steps, rtol, damping, max_trials, num_starts)
    return prob, obs, W, _key_arg(key), opts, start
