"""Weighted low-rank factorization with missing entries: damped Wiberg / variable projection in JAX.

This is the engine under ``factorize(..., mask=...)`` (Poelman & Kanade 1997, section 7.2 and its
reference [7]): when entries of the measurement matrix W are missing, or weighted by confidence, its SVD
is replaced by the minimisation, over the observed entries only, of::

    f(U, V) = 1/2 sum_ij d_ij ((U Vᵀ)_ij - W_ij)²,    d_ij = mask_ij * weight_ij.

**Weights** multiply the squared residuals: a weight is an *inverse variance*, ``weight = 1 / sigma**2``
(not its square root); weight 0 is the same as a missing entry. Only ratios matter to the fit.

**Method of** :func:`low_rank` (damped variable projection with the Ruhe–Wedin-2 / "approximate Wiberg"
Gauss–Newton matrix, the projection constraint and a Grassmann QR retraction: DRW2P of Hong & Fitzgibbon,
"Secrets of matrix factorization", ICCV 2015; Okatani & Deguchi, IJCV 2007; ``_rowvp.py``). The iterate is
the factor of the shorter side, U ``(m, r)`` for an ``m <= n`` matrix (the image rows of a measurement
matrix), kept orthonormal; every row v_j of V is eliminated by an ``r x r`` weighted least-squares solve
shared by the columns with the same pattern of weights. The RW2 matrix in ``vec(U)``,
``K = blockdiag_i(Σ_j d_ij v_j v_jᵀ) − Σ_j P_j ⊗ v_j v_jᵀ`` with ``P_j = D_j U (Uᵀ D_j U)⁻¹ Uᵀ D_j``, plus the
projection constraint ``U Uᵀ ⊗ I`` (curvature for the gauge directions ``U X``), is formed once per
iteration (``m r`` unknowns: 288 for the dinosaur); each trial is one Cholesky solve of ``K + lam I``
with the exact gradient ``(D ∘ R) V``. Damping: ``lam`` starts at ``damping`` (1e-4) times the mean
diagonal of K, x10 after a rejected trial, /10 after an accepted one, floor 1e-14 of that scale.
**Ridge continuation**: the first accepted steps minimise the cost plus ``½ mu |V|²`` with
``mu = 0.1 * 0.7**k`` (relative to the mean observed weight) at the k-th step, and ``mu = 0`` from k = 33
(earlier if the ridged problem is solved or stalls); only then can a start converge. A start stops, and
its status says why, when (after the continuation) an accepted step lowers the cost by less than ``rtol``
(1e-10) relative, a rejected trial at moderate damping changes it by less than that (rounding at the
optimum) or the fit is exact (``successful``); after ``max_steps`` accepted steps (``not_converged``); or
after ``max_trials`` (50) rejected trials in a row (``stagnated``: damping at its cap, never reported as
successful). The starts draw U from a standard normal and run one after another inside one compiled
program (``lax.map``; ``vmap_starts=True`` batches them, running each batch to its slowest start), which
also picks the best: the one with the lowest cost is returned and ``agree`` counts the starts within 1e-6
of it. One call is one execution: starts dispatched as separate programs ran concurrently on XLA:CPU's
intra-op thread pool. ``affine_low_rank(..., init=(M̂, T))`` begins the first start at a previous fit, with
no ridge continuation (a warm start: the robust loop's re-fits after removing observations); the program
has room for :data:`NUM_STARTS` starts and skips those not asked for, so that up to five starts, warm or
cold, share one compiled program. The OpenBLAS threads of the Cholesky solves are limited to one for the
call and restored after (:func:`sfm_jax.runtime.scoped_blas_threads`): threaded, a loaded machine's
OpenBLAS made the whole solve several times slower.

:func:`affine_low_rank` runs the same engine with the ones column of V held fixed (``prob.C``): the
iterate is ``[M̂, T]`` (``m x 4``), M̂ orthonormal, the points eliminated as for :func:`low_rank`, T
iterated with M̂ (``T → T + M̂ B`` is a second gauge direction, given curvature by the same projection
constraint).

**Design rules**, each checked with the same random starts on the Oxford dinosaur (72 x 319, 23%
observed) against an independent NumPy implementation (``benchmarks/experiments/lowrank_reference.py``);
the figures are in ``docs/missing_data.md`` and ``benchmarks/results/lowrank.md``:

1. **Iterate the image rows' factor U** (Hong & Fitzgibbon's orientation), not the points' factor: more
   starts reach the optimum.
2. **The ridge continuation**: a start first follows a ridged problem with a smoother landscape and is
   released to the true cost after 33 steps. Its price is at least that many accepted steps, also on easy
   problems.
3. **No ridge on the per-point solves** unless a pattern has fewer than r observed rows. For a point seen
   in two frames the ``r x r`` Gram matrix is square and nearly singular; a ridge there makes V inexact,
   the envelope-theorem gradient wrong, trials are rejected and the damping climbs until a tiny step
   "converges" away from the optimum.
4. **Damping divided by 10 after an accepted step** (by 3, fewer starts reach the optimum).
5. **A stop on the relative decrease is not a false convergence here**: a start that fails ends at a
   stationary point or at the damping cap, and ``agree`` exposes it.

Two entry points:

* :func:`low_rank` fits ``W ≈ U Vᵀ`` (no centring, no constraint).
* :func:`affine_low_rank` fits ``W ≈ M̂ Ŝ + T 1ᵀ``, i.e. :func:`low_rank` with rank 4 whose last column
  of V is held fixed to ones (the translation, eq. 25's registration, estimated jointly with the
  rank-3 part rather than from the means of incomplete rows).
"""

from ._api import AGREE_RTOL as AGREE_RTOL
from ._api import NUM_STARTS as NUM_STARTS
from ._api import affine_low_rank as affine_low_rank
from ._api import low_rank as low_rank
from ._types import AffineLowRankResult as AffineLowRankResult
from ._types import LowRankResult as LowRankResult

__all__ = ["LowRankResult", "AffineLowRankResult", "low_rank", "affine_low_rank", "AGREE_RTOL", "NUM_STARTS"]
