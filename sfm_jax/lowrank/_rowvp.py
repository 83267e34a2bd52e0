"""Damped RW2 variable projection iterating the row factor U (Hong & Fitzgibbon's DRW2P): one start, jitted.

The model is ``W ≈ U Vᵀ + T Cᵀ``: C ``(n, q)`` holds fixed columns of the right factor (none for
``low_rank``; the ones column of the translation, q = 1, for ``affine_low_rank``) and T ``(m, q)`` their
coefficients, iterated with U. The iterate is ``Ũ = [U, T]`` ``(m, r + q)``, U kept orthonormal by a QR
retraction (``T → T + U B`` with ``V → V − C Bᵀ`` leaves the fit alone: a second gauge);
every row ``v_j`` of V (one per column of W) is eliminated by an ``r x r`` weighted least-squares solve,
shared by the columns with the same pattern of weights. With ``ṽ_j = [v_j, c_j]`` the Gauss–Newton matrix
in ``vec(Ũ)`` (row-major, index ``i (r + q) + k``) is the RW2 one,

    K = blockdiag_i(Σ_j d_ij ṽ_j ṽ_jᵀ) − Σ_j P_j ⊗ ṽ_j ṽ_jᵀ,    P_j = D_j U (Uᵀ D_j U)⁻¹ Uᵀ D_j,

plus the projection constraint ``s · U Uᵀ ⊗ I_{r+q}`` (s: the mean diagonal of K at the start), which gives
the gauge directions ``U X`` and ``T + U B`` (which leave the cost alone) curvature without touching the
others. It is formed once per iteration (an ``m (r + q)`` square matrix); each trial is one Cholesky solve
of ``K + lam I``. The cross term is summed only over the row pairs that share an observed column (found
once on the host, ``_prepare._pairs``), as two matrix products; while the ridge continuation runs those
products are float32 (for float64 problems), after it float64, so that the last steps and the stop use
the float64 matrix.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._numeric import spd_inverse


class _Problem(eqx.Module):
    """Data of one factorization problem, shared by every start."""

    Wc: jax.Array | np.ndarray  # (m, n) data, zero where unobserved
    D: jax.Array | np.ndarray  # (m, n) effective weights mask*weight (0 = missing)
    C: jax.Array | np.ndarray  # (n, q) fixed columns of V (q = 0 for low_rank; the ones column for affine)
    Dg: jax.Array | np.ndarray  # (G, m) the distinct weight patterns of the columns
    group: jax.Array | np.ndarray  # (n,) int, pattern index of each column
    pairs: jax.Array | np.ndarray  # (2, Np) int, row pairs i <= j observed together (_prepare._pairs)
    inv: jax.Array | np.ndarray  # (m * m,) int, the pair (or its transpose, or none) of each block of K


# Why a start stopped (the `stop` of the solver state): 0 still running, then these.
_RUNNING, _CONVERGED, _STAGNATED = 0, 1, 2


def _ridge(B):
    """A relative ridge (100 eps of the mean diagonal) that keeps batched r x r Gram matrices definite."""
    r = B.shape[-1]
    dtype = B.dtype
    scale = jnp.trace(B, axis1=-2, axis2=-1) / r
    ridge = 100 * jnp.finfo(dtype).eps * scale + jnp.finfo(dtype).tiny
    return B + ridge[..., None, None] * jnp.eye(r, dtype=dtype)[(None,) * (B.ndim - 2)]


DOWN = 10.0
"""Damping divisor after an accepted step (x10 after a rejected one)."""
MU0 = 0.1
"""Initial ridge of the continuation, relative to the mean weight of the observed entries."""
MU_DECAY = 0.7
"""Factor of the ridge per accepted step (0.1 * 0.7**k falls below 1e-6, and is then 0, at k = 33)."""


def _split(prob: _Problem, Ut):
    """``Ũ = [U, T]`` ``(m, r + q)`` into U ``(m, r)`` and T ``(m, q)`` (q: the fixed columns ``prob.C``)."""
    r = Ut.shape[1] - prob.C.shape[1]
    return Ut[:, :r], Ut[:, r:]


def _retract(prob: _Problem, Ut):
    """Rows for rows of W without any observation set to zero, then U its QR factor (T is left alone).

    T is not projected off U's span: during the continuation the ridge on V makes ``T → T + U B``
    change the cost, so that projection would undo a first-order part of every step.
    """
    Ut = jnp.where(jnp.any(prob.D != 0, axis=1)[:, None], Ut, 0)
    U, T = _split(prob, Ut)
    Q, _ = jnp.linalg.qr(U)
    return jnp.concatenate([Q, T], axis=1)


def _gram(prob: _Problem, U):
    """The column-pattern Gram matrices ``C_g = Uᵀ D_g U`` (G, r, r)."""
    return jnp.einsum("gi,ik,il->gkl", prob.Dg, U, U)


def _eliminate(prob: _Problem, Ut, mu):
    """Closed-form V (n, r) for the iterate Ũ: per column pattern g one r x r solve with ``C_g + mu I``.

    ``mu >= 0`` is the continuation's ridge on V (the cost is then ``½ Σ D (U Vᵀ + T Cᵀ − W)² + ½ mu |V|²``).
    Returns V, the residual R = U Vᵀ + T Cᵀ − W (m, n), that cost and the inverses of ``C_g + mu I``
    (G, r, r).
    """
    U, T = _split(prob, Ut)
    r = U.shape[1]
    Wt = prob.Wc - T @ prob.C.T  # the data less the fixed columns' part
    C = _gram(prob, U) + mu * jnp.eye(r, dtype=U.dtype)[None]
    # No ridge where a pattern has r or more observed rows: even 100 eps of ridge on a nearly singular
    # C_g (a point seen in two frames) makes V inexact, the envelope-theorem gradient wrong, and starts
    # stop falsely at large damping. Patterns seen in fewer rows (unseen columns, or insufficient data,
    # which is reported) get the ridge so that they stay finite.
    deficient = jnp.sum(prob.Dg != 0, axis=1) < r
    # in array operations, not a batched LAPACK call (see sfm_jax._numeric.spd_solve: those could stall)
    Cinv = spd_inverse(jnp.where(deficient[:, None, None], _ridge(C), C))  # (G, r, r)
    rhs = (prob.D * Wt).T @ U  # (n, r)
    V = jnp.einsum("jkl,jl->jk", Cinv[prob.group], rhs)
    R = U @ V.T - Wt
    cost = 0.5 * jnp.sum(prob.D * R * R) + 0.5 * mu * jnp.sum(V * V)
    return V, R, cost, Cinv


def _pair_weights(prob: _Problem, dtype):
    """``w[p, g] = d_gi d_gj`` for each row pair ``p = (i, j)`` and column pattern g ``(Np, G)``."""
    Dt = prob.Dg.T.astype(dtype)
    return Dt[prob.pairs[0]] * Dt[prob.pairs[1]]


def _cross(prob: _Problem, U, Cinv, V2, w):
    """The cross term ``Σ_g P_g ⊗ V2_g`` of the RW2 matrix as ``(m, r, m, r)``, in the dtype of ``w``.

    ``P_g[i, j] = d_gi d_gj u_iᵀ C_g⁻¹ u_j``, so each row pair's block is
    ``Σ_g w[p, g] <u_i u_jᵀ, C_g⁻¹> V2_g``: two matrix products over the row pairs that share an
    observed column (``prob.pairs``, found once on the host), the other blocks zero, the lower triangle
    the transposes. On templeRing's SIFT tracks (94 rows, 2,000 patterns) that is 2,957 pairs instead of
    the 2,000 dense ``94 x 94`` P_g.
    """
    m, r = U.shape[0], V2.shape[-1]
    G = V2.shape[0]
    dtype = w.dtype
    iu, ju = prob.pairs[0], prob.pairs[1]
    O = (U[iu][:, :, None] * U[ju][:, None, :]).reshape(iu.shape[0], -1).astype(dtype)  # (Np, (r-q)²)
    # a pattern with no observed row (a column never observed) has a huge ridged inverse and no pair
    # weight: zero it, so that neither its product with O nor its float32 cast overflows (inf * 0)
    seen = jnp.any(prob.Dg != 0, axis=1)[:, None]
    Cg = jnp.where(seen, Cinv.reshape(G, -1), 0).astype(dtype)
    Cg = jnp.where(jnp.isfinite(Cg), Cg, 0)
    S = w * (O @ Cg.T)  # (Np, G)
    Kp = (S @ V2.reshape(G, r * r).astype(dtype)).reshape(-1, r, r).astype(U.dtype)
    blocks = jnp.concatenate([Kp, jnp.swapaxes(Kp, 1, 2), jnp.zeros((1, r, r), U.dtype)])
    return blocks[prob.inv].reshape(m, m, r, r).transpose(0, 2, 1, 3)


def _linearize(prob: _Problem, Ut, V, R, L, pscale, w, w_low=None, low: jax.Array | bool = False):
    """The gradient ``(D ∘ R) Ṽ`` (m, r + q) and the RW2 matrix K with the projection constraint.

    K ``(m (r + q), m (r + q))`` is assembled as a dense ``[i, a, j, b]`` array: the row blocks and the
    projection constraint broadcast, the cross term over the row pairs that share a column
    (:func:`_cross`) with the pair weights ``w`` of :func:`_pair_weights`, or with ``w_low`` (float32
    products) where ``low`` is true. The gradient is always in the dtype of the iterate.
    """
    U = _split(prob, Ut)[0]
    V = jnp.concatenate([V, prob.C], axis=1)  # Ṽ = [V, C]
    m, r = Ut.shape
    n = V.shape[0]
    G = prob.Dg.shape[0]
    dtype = U.dtype
    grad = (prob.D * R) @ V
    eye = jnp.eye(r, dtype=dtype)
    VV = V[:, :, None] * V[:, None, :]  # (n, r, r)
    A = (prob.D @ VV.reshape(n, r * r)).reshape(m, r, r)  # row blocks Σ_j d_ij v_j v_jᵀ
    V2 = jax.ops.segment_sum(VV, prob.group, num_segments=G)  # (G, r, r)
    if w_low is None:
        K = -_cross(prob, U, L, V2, w)
    else:
        K = -jax.lax.cond(low, lambda: _cross(prob, U, L, V2, w_low), lambda: _cross(prob, U, L, V2, w))
    K = K + jnp.eye(m, dtype=dtype)[:, None, :, None] * A[:, :, None, :]
    K = K + pscale * (U @ U.T)[:, None, :, None] * eye[None, :, None, :]
    return grad, K.reshape(m * r, m * r)


class _State(eqx.Module):
    U: jax.Array
    V: jax.Array
    R: jax.Array
    L: jax.Array
    cost: jax.Array
    grad: jax.Array
    K: jax.Array
    lam: jax.Array
    mu: jax.Array
    stage: jax.Array
    iters: jax.Array
    trials: jax.Array
    fails: jax.Array
    stop: jax.Array
    hscale: jax.Array
    fresh: jax.Array


LARGE_COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA:CPU compile options of the engine's programs above the quick-compile size
(:func:`sfm_jax.runtime.jit_quick_when_small`): XLA's classic loop emitters instead of its MLIR fusion
emitters, at LLVM's default optimisation. On templeRing's SIFT tracks (47 x 7,484) the whole
``factorize(..., mask=)`` program compiled in 11 s of CPU instead of 24 s and ran as fast (7.8 s against
8.1 s for the five starts and the polish; ``benchmarks/sift_tracks.py``)."""

LOW_PRECISION_MIN = 1_000_000
"""Row pairs times column patterns from which a float64 problem's continuation forms the cross term with
float32 products (templeRing's SIFT tracks: 2,957 x 2,000; the dinosaur, 1,600 x 112, stays float64)."""

_LAST_STAGE = 10_000
"""A continuation stage past the last ridge (mu = 0)."""


def _solve(
    prob: _Problem, U0, max_steps, rtol, lam0, max_trials, down, mu0, mu_decay, proj=1.0, lam_floor=1e-14
):
    """One start of damped RW2 variable projection in Ũ = [U, T] from ``U0`` ``(m, r + q)``.

    Damping ``lam`` starts at ``lam0`` times the mean diagonal of the RW2 matrix at the start, is
    multiplied by 10 after a rejected trial and divided by ``down`` after an accepted one (floor 1e-14
    of that scale). Continuation: the first iterations minimise the cost plus ``½ mu |V|²`` with
    ``mu = mu0 * mu_decay**k`` at the k-th accepted step (relative to the mean diagonal of the ``C_g`` at
    the start), and ``mu = 0`` once that falls below 1e-6 of the scale; only then can a start converge.
    Returns (Ũ, V, cost, iterations, trials, stop, lam / scale), the cost without the ridge.
    """
    dtype = U0.dtype
    eps = jnp.finfo(dtype).eps
    m, r = U0.shape
    rtol = jnp.maximum(jnp.asarray(rtol, dtype), 10 * eps)
    atol = (10 * eps ** (2 / 3) * jnp.sqrt(jnp.sum(prob.D * prob.Wc * prob.Wc))) ** 2
    # the ridge's scale: the mean weight of the observed entries (for unit weights, mu is absolute)
    cscale = jnp.sum(prob.D) / jnp.maximum(jnp.sum(prob.D != 0), 1)

    def mu_at(k):
        mu = mu0 * jnp.asarray(mu_decay, dtype) ** k.astype(dtype)
        return jnp.where(mu >= 1e-6, mu, 0) * cscale

    zero = jnp.asarray(0, jnp.int32)
    mu = mu_at(zero)
    # float32 products for the cross term while the continuation runs (mu > 0), float64 after, where the
    # products are large enough to matter (LOW_PRECISION_MIN): the float32 matrix alone left most starts
    # short of the optimum at max_steps (templeRing's SIFT tracks)
    w = _pair_weights(prob, dtype)
    big = prob.pairs.shape[1] * prob.Dg.shape[0] >= LOW_PRECISION_MIN
    w_low = _pair_weights(prob, jnp.float32) if dtype == jnp.float64 and big else None
    eye = jnp.eye(m * r, dtype=dtype)

    def searching(s: _State):
        return (s.stop == _RUNNING) & (s.iters < max_steps)

    def cond(s: _State):
        # a search that stopped on a ridge (mu > 0) gets one more pass, which only re-eliminates V at
        # mu = 0 (the relinearisation's elimination: the returned V and cost are the state's)
        return searching(s) | (s.mu != 0)

    def body(s: _State):
        # the first pass (fresh) only sets the start up: U0 retracted, V, the cost, the linearisation and
        # its scale (so that the elimination and the linearisation are traced once, in the loop)
        fresh = s.fresh
        last = ~searching(s)  # the pass to mu = 0: no trial is taken, nothing but V, R, cost, L changes
        Lk = jnp.linalg.cholesky(s.K + s.lam * eye)  # a failed factorisation (NaN) is a rejected trial
        dU = -jax.scipy.linalg.cho_solve((Lk, True), s.grad.reshape(-1)).reshape(m, r)
        U_t = _retract(prob, jnp.where(fresh, s.U, s.U + dU))
        V_t, R_t, cost_t, L_t = _eliminate(prob, U_t, s.mu)
        ok = jnp.isfinite(cost_t) & jnp.all(jnp.isfinite(U_t))
        accept = (ok & (cost_t < s.cost) & ~last) | fresh
        fails = jnp.where(accept, 0, s.fails + 1).astype(jnp.int32)
        # a rejected trial that changes the cost only by rounding: the (ridged) optimum is reached
        flat = ~accept & ok & (jnp.abs(cost_t - s.cost) <= rtol * s.cost)
        # the continuation advances on an accepted step and, while mu > 0, when the ridged problem is
        # solved (flat) or stalls (max_trials rejections: then straight to mu = 0)
        cont = s.mu > 0
        stage = s.stage + (accept | (cont & flat)).astype(jnp.int32)
        stage = jnp.where(cont & (fails >= max_trials), _LAST_STAGE, stage)
        stage = jnp.where(fresh, s.stage, stage)
        mu_n = jnp.where(last, jnp.zeros_like(s.mu), mu_at(stage))
        U_n = jnp.where(accept, U_t, s.U)
        update = accept | (mu_n != s.mu)

        def relin(_):
            # V and the cost at the new iterate for the next mu (a new ridge), then the linearisation
            V_n, R_n, cost_n, L_n = jax.lax.cond(
                mu_n != s.mu, lambda _: _eliminate(prob, U_n, mu_n), lambda _: (V_t, R_t, cost_t, L_t), None
            )
            pscale = jnp.where(fresh, jnp.zeros_like(s.hscale), proj * s.hscale)
            g_n, K_n = _linearize(prob, U_n, V_n, R_n, L_n, pscale, w, w_low, mu_n > 0)

            def project(K):
                # the scale of the damping and of the projection constraint: K's mean diagonal at the start
                scale = jnp.maximum(jnp.trace(K) / (m * r), jnp.finfo(dtype).tiny)
                Uo = _split(prob, U_n)[0]
                return K + proj * scale * jnp.kron(Uo @ Uo.T, jnp.eye(r, dtype=dtype)), scale

            K_n, hscale_n = jax.lax.cond(fresh, project, lambda K: (K, s.hscale), K_n)
            return V_n, R_n, cost_n, L_n, g_n, K_n, hscale_n

        V_n, R_n, cost_n, L_n, grad_n, K_n, hscale = jax.lax.cond(
            update, relin, lambda _: (s.V, s.R, s.cost, s.L, s.grad, s.K, s.hscale), None
        )
        lam_min = lam_floor * hscale
        lam = jnp.where(accept, jnp.maximum(s.lam / down, lam_min), 10.0 * s.lam)
        lam = jnp.where(fresh, jnp.asarray(lam0, dtype) * hscale, lam)
        fails = jnp.where(update, 0, fails).astype(jnp.int32)
        small = (s.cost - cost_t) <= rtol * s.cost
        # converged: once the continuation is over, an accepted step with a relative decrease below
        # rtol, or a flat rejected trial at moderate damping (at the optimum Gauss-Newton trials change
        # the cost by rounding only; at a large damping that is a stall: `stagnated`); or an exact fit
        exact = (accept & (cost_t <= atol)) | (~accept & (s.cost <= atol))
        final = ~cont
        converged = (final & ((accept & small) | (flat & (s.lam <= hscale)))) | exact
        stagnated = final & (fails >= max_trials)
        stop = jnp.where(converged, _CONVERGED, jnp.where(stagnated, _STAGNATED, _RUNNING))
        stop = jnp.where(last, s.stop, stop)
        stop = jnp.where(fresh, jnp.where(cost_n <= atol, _CONVERGED, _RUNNING), stop)
        lam = jnp.where(last, s.lam, lam)
        return _State(
            U=U_n,
            V=V_n,
            R=R_n,
            L=L_n,
            cost=cost_n,
            grad=grad_n,
            K=K_n,
            lam=lam,
            mu=mu_n,
            stage=stage,
            iters=s.iters + (accept & ~fresh).astype(s.iters.dtype),
            trials=s.trials + (~last & ~fresh).astype(s.trials.dtype),
            fails=fails,
            stop=stop.astype(jnp.int32),
            hscale=hscale,
            fresh=jnp.zeros_like(fresh),
        )

    # the first pass replaces everything but U0, mu and the counters (placeholders of the right shapes)
    n, G, q = prob.Wc.shape[1], prob.Dg.shape[0], prob.C.shape[1]
    one = jnp.asarray(1, dtype)
    s0 = _State(
        U=U0,
        V=jnp.zeros((n, r - q), dtype),
        R=jnp.zeros((m, n), dtype),
        L=jnp.zeros((G, r - q, r - q), dtype),
        cost=jnp.asarray(jnp.inf, dtype),
        grad=jnp.zeros((m, r), dtype),
        K=eye,
        lam=one,
        mu=mu,
        stage=zero,
        iters=zero,
        trials=zero,
        fails=zero,
        stop=jnp.asarray(_RUNNING, jnp.int32),
        hscale=one,
        fresh=jnp.asarray(True),
    )
    s = jax.lax.while_loop(cond, body, s0)  # ends at mu = 0: s.V, s.cost are V and the cost at s.U
    return s.U, s.V, s.cost, s.iters, s.trials, s.stop, s.lam / s.hscale
