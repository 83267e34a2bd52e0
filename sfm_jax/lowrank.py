"""Weighted low-rank factorization with missing entries: damped Wiberg / variable projection in JAX.

This is the engine under ``factorize(..., mask=...)`` (Poelman & Kanade 1997, section 7.2 and its
reference [7]): when entries of the measurement matrix W are missing, or weighted by confidence, its SVD
is replaced by the minimisation, over the observed entries only, of::

    f(U, V) = 1/2 sum_ij d_ij ((U Vᵀ)_ij - W_ij)²,    d_ij = mask_ij * weight_ij.

**Weights** multiply the squared residuals: a weight is an *inverse variance*, ``weight = 1 / sigma**2``
(not its square root); weight 0 is the same as a missing entry. Only ratios matter to the fit.

**Method** (variable projection with the Ruhe–Wedin-2 / "approximate Wiberg" Jacobian, damped by
Levenberg–Marquardt, with a projection constraint and a QR retraction: RW2P of Hong & Fitzgibbon,
"Secrets of matrix factorization", ICCV 2015; Okatani & Deguchi, IJCV 2007). For a given U, every column
v_j of V is eliminated in closed form by a ``rank x rank`` weighted least-squares solve, so the cost is a
function of U alone (in fact of its column span). Each step is a Levenberg–Marquardt step on U with the
projected Jacobian ``J_j = (I - P_j) D_j^{1/2} (v_j^T ⊗ I)``, where ``P_j`` projects onto the weighted
span of U restricted to column j's observed rows, and the exact gradient ``(D ∘ R) V``. The gauge
directions ``δU = U A`` (which do not change the cost) are removed by a penalty that leaves the step
unchanged, and U is re-orthonormalised by a QR decomposition after each step. Columns with the same
pattern of weights share their ``rank x rank`` factorizations and their ``m x m`` projector blocks,
which makes band-shaped visibility (a turntable, a flyover) cheap. The solver stops when an accepted step
lowers the cost by less than ``rtol`` (default 1e-10) relative, after ``max_steps`` trial steps (status
``not_converged``), or when no step can lower the cost any more (damping at its cap: a numerical
stationary point). Random starts matter: the cost has local minima and long plateaus, so run several
(``num_starts``) and keep the best; a loose tolerance such as 1e-6 stops on the plateaus.

Measured (``benchmarks/lowrank.py``, float64, a shared 2-core CPU): on a synthetic 72 x 319 turntable
matrix with 77% missing, 12 of 20 random rank-4 starts (17 of 20 for the affine fit) reach the best
optimum, 0.7 s (affine 0.24 s) per start; on a 60 x 200 band with 80% missing, 20 of 20 in 0.06 s each.
Running the starts in a Python loop was faster than vmapping them (the vmapped while loop runs every
start to the slowest one's step count, with both branches of the linearisation taken).

Two entry points:

* :func:`low_rank` fits ``W ≈ U Vᵀ`` (no centring, no constraint).
* :func:`affine_low_rank` fits ``W ≈ M̂ Ŝ + T 1ᵀ``, i.e. :func:`low_rank` with rank 4 whose last column
  of V is held fixed to ones (the translation, eq. 25's registration, estimated jointly with the
  rank-3 part rather than from the means of incomplete rows).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import is_concrete
from ._results import RESULTS

__all__ = ["LowRankResult", "AffineLowRankResult", "low_rank", "affine_low_rank"]


class LowRankResult(eqx.Module):
    """Result of :func:`low_rank`: ``W ≈ U Vᵀ`` on the observed entries, best of ``num_starts`` starts.

    Gauge: the factors are returned in the balanced SVD form of their product, ``U = O₁ Σ^{1/2}`` and
    ``V = O₂ Σ^{1/2}`` with ``U Vᵀ = O₁ Σ O₂ᵀ`` (as in Tomasi–Kanade's M̂ = O₁Σ^{1/2}, Ŝ = Σ^{1/2}O₂ᵀ);
    any ``(U A, V A⁻ᵀ)`` fits equally well.
    """

    U: jax.Array
    """``(m, rank)`` left factor of the best start (lowest weighted cost)."""
    V: jax.Array
    """``(n, rank)`` right factor of the best start."""
    singular_values: jax.Array
    """``(rank,)`` singular values of ``U Vᵀ`` of the best start, in decreasing order."""
    rms: jax.Array
    """``(num_starts,)`` RMS residual over the observed entries reached by each start,
    ``sqrt(Σ mask·(U Vᵀ − W)² / Σ mask)`` (unweighted, in the units of W)."""
    cost: jax.Array
    """``(num_starts,)`` weighted cost ``½ Σ mask·weight·(U Vᵀ − W)²`` reached by each start (the
    objective that was minimised; the best start is the one with the lowest finite cost)."""
    iterations: jax.Array
    """``(num_starts,)`` number of Levenberg–Marquardt trial steps (accepted or rejected) of each start."""
    best: jax.Array
    """Index of the best start (``()`` integer)."""
    result: RESULTS
    """``(num_starts,)`` status of each start: ``successful``; ``not_converged`` (``max_steps`` reached);
    ``insufficient_data`` (a row or column has fewer observations than its unknowns, ``rank``: the
    factors are then not determined); ``nonfinite`` (a NaN or inf appeared)."""


class AffineLowRankResult(eqx.Module):
    """Result of :func:`affine_low_rank`: ``W ≈ M̂ Ŝ + T 1ᵀ`` on the observed entries, best start.

    Gauge: Ŝ's rows have zero mean over the points (the centroid at the origin), so that with complete
    data T is the registration of eq. (25) (the row means of W) and ``M̂ Ŝ`` is the rank-3 SVD of the
    registered matrix W*; ``M̂ = O₁ Σ^{1/2}``, ``Ŝ = Σ^{1/2} O₂ᵀ`` as in eqs. (26)-(27). M̂ and Ŝ are
    determined up to an invertible 3x3 A (``M̂ A``, ``A⁻¹ Ŝ``), which the metric step fixes.
    """

    Mhat: jax.Array
    """``(2F, 3)`` affine motion matrix M̂ of the best start (``O₁ Σ^{1/2}``)."""
    Shat: jax.Array
    """``(3, P)`` affine shape matrix Ŝ of the best start (``Σ^{1/2} O₂ᵀ``), rows of zero mean."""
    T: jax.Array
    """``(2F,)`` translation (registration) vector T, estimated jointly with M̂ and Ŝ."""
    singular_values: jax.Array
    """``(3,)`` singular values Σ of the fitted rank-3 part ``M̂ Ŝ`` (the registered, completed
    W*), in decreasing order."""
    rms: jax.Array
    """``(num_starts,)`` RMS residual over the observed entries, ``sqrt(Σ mask·(M̂Ŝ + T1ᵀ − W)² / Σ mask)``,
    reached by each start (unweighted, in the units of W)."""
    cost: jax.Array
    """``(num_starts,)`` weighted cost ``½ Σ mask·weight·(M̂Ŝ + T1ᵀ − W)²`` reached by each start."""
    iterations: jax.Array
    """``(num_starts,)`` number of Levenberg–Marquardt trial steps of each start."""
    best: jax.Array
    """Index of the best start (``()`` integer)."""
    result: RESULTS
    """``(num_starts,)`` status of each start: ``successful``, ``not_converged``, ``insufficient_data``
    (a point seen in fewer than 3 rows, i.e. in a single frame, or a row with fewer than 4 points) or
    ``nonfinite``."""


# --------------------------------------------------------------------------------------------------
# The unbatched, jittable core.
# --------------------------------------------------------------------------------------------------


class _Problem(eqx.Module):
    """Data of one factorization problem, shared by every start."""

    Wc: jax.Array  # (m, n) data, zero where unobserved
    D: jax.Array  # (m, n) effective weights mask*weight (0 = missing)
    C: jax.Array  # (n, q) fixed columns of V (q = 0 for low_rank, ones for the affine case)
    Dg: jax.Array  # (G, m) the distinct weight patterns of the columns
    group: jax.Array  # (n,) int, pattern index of each column


def _orthonormalize(Ua, Ub):
    Q, _ = jnp.linalg.qr(Ua)
    return Q, Ub - Q @ (Q.T @ Ub)


def _eliminate(prob: _Problem, Ua, Ub):
    """Closed-form V for given U: returns V (n, r), the weighted cost and the group inverses."""
    r = Ua.shape[1]
    dtype = Ua.dtype
    eye = jnp.eye(r, dtype=dtype)
    Y = prob.Wc - Ub @ prob.C.T  # (m, n): targets for the free part
    B = jnp.einsum("gi,ik,il->gkl", prob.Dg, Ua, Ua)  # (G, r, r)
    scale = jnp.trace(B, axis1=1, axis2=2) / r
    tiny = jnp.finfo(dtype).tiny
    ridge = 100 * jnp.finfo(dtype).eps * scale + tiny
    B = B + ridge[:, None, None] * eye[None]
    L = jnp.linalg.cholesky(B)
    Binv = jax.vmap(lambda Lg: jax.scipy.linalg.cho_solve((Lg, True), eye))(L)  # (G, r, r)
    rhs = (prob.D * Y).T @ Ua  # (n, r)
    V = jnp.einsum("jkl,jl->jk", Binv[prob.group], rhs)
    R = Ua @ V.T - Y  # (m, n) residual U Vt^T - W
    cost = 0.5 * jnp.sum(prob.D * R * R)
    return V, R, cost, Binv


def _linearize(prob: _Problem, Ua, V, R, Binv):
    """Gradient (m, r') and RW2 Gauss-Newton matrix (m r', m r') of the projected cost at U."""
    m = Ua.shape[0]
    Vt = jnp.concatenate([V, prob.C], axis=1)  # (n, r')
    rp = Vt.shape[1]
    G = prob.Dg.shape[0]
    grad = (prob.D * R) @ Vt  # (m, r'): exact gradient of the projected cost (envelope theorem)
    Gg = prob.Dg[:, :, None] * Ua[None]  # (G, m, r)
    A = -jnp.einsum("gak,gkl,gbl->gab", Gg, Binv, Gg)  # (G, m, m): -D U B^-1 U^T D per pattern
    idx = jnp.arange(m)
    A = A.at[:, idx, idx].add(prob.Dg)  # + diag(d_g): A_g = D^1/2 (I - P_g) D^1/2
    V2 = jax.ops.segment_sum(Vt[:, :, None] * Vt[:, None, :], prob.group, num_segments=G)  # (G, r', r')
    H = jnp.einsum("gab,gkl->akbl", A, V2).reshape(m * rp, m * rp)
    return grad, H


class _State(eqx.Module):
    Ua: jax.Array
    Ub: jax.Array
    V: jax.Array
    R: jax.Array
    cost: jax.Array
    grad: jax.Array
    H: jax.Array
    lam: jax.Array
    step: jax.Array
    done: jax.Array
    converged: jax.Array


def _solve(prob: _Problem, U0: jax.Array, max_steps, rtol, lam0=1e-4):
    """One start of damped RW2P from ``U0`` ``(m, r + q)``; returns (Ua, Ub, V, cost, steps, converged)."""
    q = prob.C.shape[1]
    r = U0.shape[1] - q
    m = U0.shape[0]
    rp = r + q
    dtype = U0.dtype
    eps = jnp.finfo(dtype).eps
    rtol = jnp.maximum(jnp.asarray(rtol, dtype), 10 * eps)
    atol = (eps * jnp.sqrt(jnp.sum(prob.D * prob.Wc * prob.Wc))) ** 2  # exact fit to rounding
    eye_rp = jnp.eye(rp, dtype=dtype)
    eye = jnp.eye(m * rp, dtype=dtype)

    Ua, Ub = _orthonormalize(U0[:, :r], U0[:, r:])
    V, R, cost, Binv = _eliminate(prob, Ua, Ub)
    grad, H = _linearize(prob, Ua, V, R, Binv)
    hscale = jnp.maximum(jnp.mean(jnp.diagonal(H)), jnp.finfo(dtype).tiny)
    lam0 = lam0 * hscale
    lam_max = 1e12 * hscale

    def cond(s: _State):
        return (~s.done) & (s.step < max_steps)

    def body(s: _State):
        # Gauge penalty (P_U ⊗ I): zero on the step space, makes the system definite.
        P = s.Ua @ s.Ua.T
        M = s.H + s.lam * eye + hscale * jnp.kron(P, eye_rp)
        Lc = jnp.linalg.cholesky(M)
        g = s.grad.reshape(-1)
        delta = -jax.scipy.linalg.cho_solve((Lc, True), g)
        dU = delta.reshape(m, rp)
        Ua_t, Ub_t = _orthonormalize(s.Ua + dU[:, :r], s.Ub + dU[:, r:])
        V_t, R_t, cost_t, Binv_t = _eliminate(prob, Ua_t, Ub_t)
        ok = jnp.isfinite(cost_t) & jnp.all(jnp.isfinite(delta))
        accept = ok & (cost_t < s.cost)
        # Damping: divided by 10 on success, multiplied by 10 on failure (as in Hong & Fitzgibbon's RW2P).
        # Measured on the benchmark's turntable matrix: 60% of random starts reach the best optimum with
        # this rule against 40% with Nielsen's gain-ratio rule, at about twice the iterations.
        lam = jnp.where(accept, jnp.maximum(0.1 * s.lam, 1e-15 * hscale), 10.0 * s.lam)
        small = (s.cost - cost_t) <= rtol * s.cost
        exact = cost_t <= atol
        converged = (accept & (small | exact)) | (~accept & (s.cost <= atol)) | (lam > lam_max)

        def lin(_):
            return _linearize(prob, Ua_t, V_t, R_t, Binv_t)

        def keep(_):
            return s.grad, s.H

        grad_n, H_n = jax.lax.cond(accept & ~converged, lin, keep, None)
        pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        return _State(
            Ua=pick(Ua_t, s.Ua),
            Ub=pick(Ub_t, s.Ub),
            V=pick(V_t, s.V),
            R=pick(R_t, s.R),
            cost=pick(cost_t, s.cost),
            grad=grad_n,
            H=H_n,
            lam=lam,
            step=s.step + 1,
            done=converged,
            converged=converged,
        )

    s0 = _State(
        Ua=Ua,
        Ub=Ub,
        V=V,
        R=R,
        cost=cost,
        grad=grad,
        H=H,
        lam=lam0,
        step=jnp.asarray(0),
        done=cost <= atol,
        converged=cost <= atol,
    )
    s = jax.lax.while_loop(cond, body, s0)
    return s.Ua, s.Ub, s.V, s.cost, s.step, s.converged


_solve_jit = jax.jit(_solve)


# --------------------------------------------------------------------------------------------------
# Input handling and the public functions.
# --------------------------------------------------------------------------------------------------


def _prepare(fn: str, W, mask, weights, min_rows: int, min_cols: int):
    """Validate W, mask, weights; return (W, D, Wc, obs) as arrays of W's floating dtype."""
    W = W if isinstance(W, jax.Array) else jnp.asarray(W)
    if W.ndim != 2:
        raise ValueError(f"`{fn}(W=...)` must be a matrix of shape (m, n); got shape {tuple(W.shape)}")
    if W.shape[0] < min_rows or W.shape[1] < min_cols:
        raise ValueError(
            f"`{fn}(W=...)` must have shape (m, n) with m >= {min_rows} and n >= {min_cols}; "
            f"got {tuple(W.shape)}"
        )
    if not jnp.issubdtype(W.dtype, jnp.floating):
        W = W.astype(jnp.result_type(float))
    dtype = W.dtype
    if mask is None:
        obs = jnp.isfinite(W)
    else:
        mask = jnp.asarray(mask)
        if mask.shape != W.shape:
            raise ValueError(
                f"`{fn}(mask=...)` must have the shape of W, {tuple(W.shape)}; got {tuple(mask.shape)}"
            )
        obs = (mask != 0) & jnp.isfinite(W)
    if weights is None:
        D = obs.astype(dtype)
    else:
        weights = jnp.asarray(weights)
        if weights.shape != W.shape:
            raise ValueError(
                f"`{fn}(weights=...)` must have the shape of W, {tuple(W.shape)}; got {tuple(weights.shape)}"
            )
        weights = weights.astype(dtype)
        if is_concrete(weights):
            wv = np.asarray(weights)[np.asarray(obs)]
            if not np.all(np.isfinite(wv)) or np.any(wv < 0):
                raise ValueError(
                    f"`{fn}(weights=...)` must be finite and >= 0 on the observed entries; got "
                    f"{int(np.sum(~(np.isfinite(wv) & (wv >= 0))))} bad values"
                )
        good = jnp.isfinite(weights) & (weights > 0)
        obs = obs & good
        D = jnp.where(obs, weights, 0).astype(dtype)
    Wc = jnp.where(obs, W, 0).astype(dtype)
    return W, D, Wc, obs


def _groups(D):
    """Distinct column patterns of D: (Dg (G, m), group (n,)); identity grouping when D is traced."""
    n = D.shape[1]
    if is_concrete(D):
        Dn = np.asarray(D)
        patterns, inverse = np.unique(Dn.T, axis=0, return_inverse=True)
        # Pad the number of patterns to a power of two (at most n) with unused all-ones patterns, so that
        # problems of one size with different masks share a compiled solver; unused patterns contribute
        # nothing (no column refers to them).
        G = patterns.shape[0]
        G_pad = max(G, min(n, 1 << (G - 1).bit_length()))
        patterns = np.concatenate([patterns, np.ones((G_pad - G, Dn.shape[0]), Dn.dtype)], axis=0)
        return jnp.asarray(patterns, D.dtype), jnp.asarray(inverse.reshape(-1), jnp.int32)
    return D.T, jnp.arange(n, dtype=jnp.int32)


def _check_int(fn: str, name: str, value, low: int, high: int | None = None):
    if (
        isinstance(value, bool)
        or not isinstance(value, int | np.integer)
        or value < low
        or (high is not None and value > high)
    ):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"`{fn}({name}=...)` must be an integer {bound}; got {value!r}")


def _run_starts(fn, prob, obs, W, r, q, key, num_starts, max_steps, rtol, U_init_b):
    """Run ``num_starts`` random starts in a Python loop; return per-start outputs and statuses."""
    m, n = W.shape
    dtype = W.dtype
    if key is None:
        key = jax.random.key(0)
    elif isinstance(key, int | np.integer):
        key = jax.random.key(int(key))
    keys = jax.random.split(key, num_starts)
    nobs = jnp.sum(obs)
    row_counts = jnp.sum(obs, axis=1)
    col_counts = jnp.sum(obs, axis=0)
    insufficient = (jnp.min(row_counts) < r + q) | (jnp.min(col_counts) < r)
    outs = []
    for k in keys:
        Ua0 = jax.random.normal(k, (m, r), dtype)
        U0 = jnp.concatenate([Ua0, U_init_b], axis=1)
        Ua, Ub, V, cost, steps, conv = _solve_jit(prob, U0, max_steps, rtol)
        fit = Ua @ V.T + Ub @ prob.C.T
        res = jnp.where(obs, fit - W, 0)
        rms = jnp.sqrt(jnp.sum(res * res) / jnp.maximum(nobs, 1))
        finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(Ua)) & jnp.all(jnp.isfinite(V))
        finite = finite & jnp.all(jnp.isfinite(Ub))
        status = RESULTS.where(conv, RESULTS.successful, RESULTS.not_converged)
        status = RESULTS.where(finite, status, RESULTS.nonfinite)
        status = RESULTS.where(insufficient, RESULTS.insufficient_data, status)
        outs.append((Ua, Ub, V, cost, rms, steps, status))
    stack = jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
    Ua, Ub, V, cost, rms, steps, status = stack
    best = jnp.argmin(jnp.where(jnp.isfinite(cost), cost, jnp.inf))
    return Ua[best], Ub[best], V[best], cost, rms, steps, status, best


def _balanced(Q, V):
    """Balanced SVD form of ``Q Vᵀ`` with Q orthonormal (m, r): (U, V, singular values)."""
    Y, s, Zt = jnp.linalg.svd(V, full_matrices=False)  # V = Y s Zt
    root = jnp.sqrt(s)
    return (Q @ Zt.T) * root[None, :], Y * root[None, :], s


def low_rank(
    W,
    mask,
    rank: int,
    *,
    weights=None,
    key=None,
    num_starts: int = 1,
    max_steps: int = 1000,
    rtol: float = 1e-10,
) -> LowRankResult:
    """Weighted rank-``rank`` factorization ``W ≈ U Vᵀ`` on the observed entries (damped Wiberg, RW2P).

    Minimises ``½ Σ mask·weight·(U Vᵀ − W)²`` over U and V (no centring, no constraint) by variable
    projection with Levenberg–Marquardt steps on U (see the module docstring), from ``num_starts`` random
    starts run one after another, and returns the best. With complete data and unit weights the optimum
    is the truncated SVD of W (Eckart–Young), which this reaches from any start.

    Args:
        W: ``(m, n)`` matrix; entries where ``mask`` is false may hold anything, NaN included.
        mask: ``(m, n)`` boolean (or 0/1) array, true where W is observed; ``None`` means "where W is
            finite". Non-finite entries of W count as missing whatever the mask says.
        rank: the rank r of the fit, ``1 <= r <= min(m, n)``.
        weights: optional ``(m, n)`` confidence weights, multiplying the squared residuals: use
            ``weight = 1 / sigma**2`` (inverse variance) for a measurement of standard deviation sigma.
            Must be finite and >= 0 on the observed entries; 0 means missing.
        key: a ``jax.random`` key (or an integer seed) for the random starts (default
            ``jax.random.key(0)``).
        num_starts: number of random starts (>= 1). Starts are independent; the one with the lowest cost
            is returned and every start's RMS and status are reported.
        max_steps: cap on Levenberg–Marquardt trial steps per start (a few hundred is typical for 70-80%
            missing; plateaus need many).
        rtol: stop when an accepted step lowers the cost by less than ``rtol`` times the cost. Keep it
            tight (1e-10): looser tolerances stop on plateaus far from the optimum.

    Returns:
        A :class:`LowRankResult`; ``result`` holds each start's status (``successful``,
        ``not_converged``, ``insufficient_data`` when a row or column has fewer than ``rank``
        observations, ``nonfinite``).

    Raises:
        ValueError: for a W that is not a matrix, a mask or weights of another shape, negative or
            non-finite weights (concrete input), a bad ``rank``, ``num_starts`` or ``max_steps``.
    """
    fn = "low_rank"
    W0 = W if isinstance(W, jax.Array) else jnp.asarray(W)
    if W0.ndim != 2:
        raise ValueError(f"`{fn}(W=...)` must be a matrix of shape (m, n); got shape {tuple(W0.shape)}")
    _check_int(fn, "rank", rank, 1, min(W0.shape))
    _check_int(fn, "num_starts", num_starts, 1)
    _check_int(fn, "max_steps", max_steps, 1)
    W, D, Wc, obs = _prepare(fn, W0, mask, weights, 1, 1)
    m, n = W.shape
    Dg, group = _groups(D)
    prob = _Problem(Wc=Wc, D=D, C=jnp.zeros((n, 0), W.dtype), Dg=Dg, group=group)
    Ua, _, V, cost, rms, steps, status, best = _run_starts(
        fn, prob, obs, W, rank, 0, key, num_starts, max_steps, rtol, jnp.zeros((m, 0), W.dtype)
    )
    U, V, s = _balanced(Ua, V)
    return LowRankResult(
        U=U, V=V, singular_values=s, rms=rms, cost=cost, iterations=steps, best=best, result=status
    )


def affine_low_rank(
    W,
    mask,
    weights=None,
    *,
    key=None,
    num_starts: int = 1,
    max_steps: int = 1000,
    rtol: float = 1e-10,
) -> AffineLowRankResult:
    """Affine factorization ``W ≈ M̂ Ŝ + T 1ᵀ`` with missing and weighted entries, T estimated jointly.

    This is :func:`low_rank` with rank 4 whose last column of V is held fixed to ones, ``U = [M̂, T]``,
    ``V = [Ŝᵀ, 1]``: the constraint is built into the variable projection (only Ŝ is eliminated per
    point; M̂ and T are the Levenberg–Marquardt unknowns), not applied by centring afterwards. The gauge
    is then fixed so that Ŝ's rows have zero mean over the points, which with complete, unit-weight data
    makes T the row means of W (eq. 25) and ``M̂ Ŝ`` the rank-3 SVD of W* = W − T1ᵀ (eqs. 26-27,
    Poelman & Kanade 1997); section 7.2 uses this confidence-weighted decomposition for its aerial
    sequence.

    Args:
        W: ``(2F, P)`` measurement matrix (eq. 5 layout; any ``(m, n)`` with m >= 4, n >= 4 works).
        mask: ``(2F, P)`` boolean, true where observed (a point missing in frame f is false in both its u
            and v rows), or ``None`` for "where W is finite".
        weights: optional ``(2F, P)`` confidence weights multiplying the squared residuals,
            ``weight = 1 / sigma**2``.
        key: ``jax.random`` key for the random starts (default ``jax.random.key(0)``).
        num_starts: number of random starts; the best is returned.
        max_steps: cap on trial steps per start.
        rtol: relative-decrease stopping tolerance (see :func:`low_rank`).

    Returns:
        An :class:`AffineLowRankResult`; ``result`` is ``insufficient_data`` for every start when a point
        is observed in fewer than 3 rows (a single frame) or a row has fewer than 4 observed points.

    Raises:
        ValueError: for a W that is not an ``(m, n)`` matrix with m, n >= 4, a mask or weights of another
            shape, bad weights, or a bad ``num_starts`` / ``max_steps``.
    """
    fn = "affine_low_rank"
    _check_int(fn, "num_starts", num_starts, 1)
    _check_int(fn, "max_steps", max_steps, 1)
    W, D, Wc, obs = _prepare(fn, W, mask, weights, 4, 4)
    m, n = W.shape
    dtype = W.dtype
    Dg, group = _groups(D)
    prob = _Problem(Wc=Wc, D=D, C=jnp.ones((n, 1), dtype), Dg=Dg, group=group)
    # Start T at the weighted row means (the gauge part along M̂ is projected out by the solver).
    T0 = jnp.sum(D * Wc, axis=1) / jnp.maximum(jnp.sum(D, axis=1), jnp.finfo(dtype).tiny)
    Ua, Ub, V, cost, rms, steps, status, best = _run_starts(
        fn, prob, obs, W, 3, 1, key, num_starts, max_steps, rtol, T0[:, None]
    )
    # Gauge: centroid of the points at the origin.
    sbar = jnp.mean(V, axis=0)
    Vc = V - sbar[None, :]
    T = Ub[:, 0] + Ua @ sbar
    Mhat, Shat_t, s = _balanced(Ua, Vc)
    return AffineLowRankResult(
        Mhat=Mhat,
        Shat=Shat_t.T,
        T=T,
        singular_values=s,
        rms=rms,
        cost=cost,
        iterations=steps,
        best=best,
        result=status,
    )
