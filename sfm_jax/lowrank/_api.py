"""``low_rank`` and ``affine_low_rank``: random starts of the core, the best pick, gauge and results."""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, PRNGKeyArray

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


def _options(W, max_steps, rtol, damping, max_trials):
    """The numeric options as arrays (traced in the program: a new value is no new program)."""
    dtype = np.dtype(W.dtype)
    return (np.int32(max_steps), np.asarray(rtol, dtype), np.asarray(damping, dtype), np.int32(max_trials))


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


def _starts(prob, obs, W, key, r, num_starts, max_steps, rtol, damping, max_trials, vmap_starts):
    """Every random start of the engine (``_rowvp``) and the summary, inside one program.

    The starts run one after another inside the program (``lax.map``; ``vmap_starts`` batches them instead),
    so that one call is one execution: independent solves dispatched as separate programs ran concurrently
    on XLA:CPU's intra-op thread pool, each parking pool workers, and on the SIFT tracks of templeRing
    (47 x 7,484) the pool could wedge with every worker waiting.
    """
    m = W.shape[0]
    q = prob.C.shape[1]
    dtype = W.dtype
    keys = _keys(key, num_starts)
    U0 = jax.vmap(lambda k: jax.random.normal(k, (m, r + q), dtype))(keys)  # (S, m, r + q) ~ N(0, 1)
    consts = (_rowvp.DOWN, _rowvp.MU0, _rowvp.MU_DECAY)

    def one(u0):
        return _rowvp._solve(prob, u0, max_steps, rtol, damping, max_trials, *consts)

    if vmap_starts:
        U, V, cost, iters, trials, stop, _ = jax.vmap(one)(U0)
    else:
        U, V, cost, iters, trials, stop, _ = jax.lax.map(one, U0)
    rms, status, best, agree = _summary(prob, obs, W, r, U, V, cost, stop)
    return U[best], V[best], cost, rms, iters, trials, status, best, agree


def _low_rank_fit(prob, obs, W, key, opts, r, num_starts, vmap_starts) -> LowRankResult:
    """:func:`low_rank`'s computation after the host-side preparation (one program)."""
    max_steps, rtol, damping, max_trials = opts
    U, V, cost, rms, iters, trials, status, best, agree = _starts(
        prob, obs, W, key, r, num_starts, max_steps, rtol, damping, max_trials, vmap_starts
    )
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


def _affine_fit(prob, obs, W, key, opts, num_starts, vmap_starts) -> AffineLowRankResult:
    """:func:`affine_low_rank`'s computation after the host-side preparation (traced: one program)."""
    max_steps, rtol, damping, max_trials = opts
    U, V, cost, rms, iters, trials, status, best, agree = _starts(
        prob, obs, W, key, 3, num_starts, max_steps, rtol, damping, max_trials, vmap_starts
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


_low_rank_jit = jit_quick_when_small(_low_rank_fit, static_argnames=("r", "num_starts", "vmap_starts"))
_affine_jit = jit_quick_when_small(_affine_fit, static_argnames=("num_starts", "vmap_starts"))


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
    opts = _options(W, max_steps, rtol, damping, max_trials)
    res = _low_rank_jit(
        prob, obs, W, _key_arg(key), opts, r=rank, num_starts=num_starts, vmap_starts=bool(vmap_starts)
    )
    return jax.block_until_ready(res)  # the solve runs inside the BLAS-thread scope (no-op on tracers)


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

    Returns:
        An :class:`AffineLowRankResult`; ``result`` is ``insufficient_data`` for every start when a point
        is observed in fewer than 3 rows (a single frame) or a row has fewer than 4 observed points.

    Raises:
        ValueError: for a W that is not an ``(m, n)`` matrix with m, n >= 4, a mask or weights of another
            shape, bad weights, or a bad ``num_starts`` / ``max_steps`` / ``max_trials`` / ``damping``.
    """
    use_default_compilation_cache()
    prob, obs, W, seed, opts = _affine_setup(
        "affine_low_rank", W, mask, weights, key, num_starts, max_steps, rtol, damping, max_trials
    )
    res = _affine_jit(prob, obs, W, seed, opts, num_starts=num_starts, vmap_starts=bool(vmap_starts))
    return jax.block_until_ready(res)  # the solve runs inside the BLAS-thread scope (no-op on tracers)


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
):
    """Checks and host-side preparation of :func:`affine_low_rank`: ``(prob, obs, W, key, opts)``."""
    _check_options(fn, num_starts, max_steps, max_trials, damping)
    W, D, Wc, obs = _prepare(fn, W, mask, weights, 4, 4)
    n = W.shape[1]
    Dg, group = _groups(D)
    pairs, inv = _pairs(Dg, group)
    xp = np if isinstance(D, np.ndarray) else jnp
    prob = _Problem(Wc=Wc, D=D, C=xp.ones((n, 1), W.dtype), Dg=Dg, group=group, pairs=pairs, inv=inv)
    return prob, obs, W, _key_arg(key), _options(W, max_steps, rtol, damping, max_trials)
