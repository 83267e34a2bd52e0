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
intra-op thread pool.

:func:`affine_low_rank` runs the same engine with the ones column of V held fixed (``prob.C``): the
iterate is ``[M̂, T]`` (``m x 4``), M̂ orthonormal, the points eliminated as for :func:`low_rank`, T
iterated with M̂ (``T → T + M̂ B`` is a second gauge direction, given curvature by the same projection
constraint). It replaced an engine that iterated the points' factor (damping 1, x10 / /3, no
continuation): on templeRing's COLMAP SIFT tracks (47 frames x 7,484 points, 13% observed) that engine
was ``not_converged`` after 500 steps at cost 0.1207, this one converges in 45 steps to cost 0.0273 from
the same data (``benchmarks/lowrank.py``).

**What mattered** (the Oxford dinosaur, 72 x 319, 23% observed, best rank-4 RMS 1.084673; the same
random starts for each variant; ``benchmarks/lowrank_reference.py``, an independent NumPy
implementation written from the issue's description, and ``benchmarks/lowrank.py``):

* previous default (iterate V, the points' factor; damping 1, x10 / /3): 87 of 100;
* NumPy reference of the issue's prototype (iterate U, lam 1e-4 absolute, x10 / /10, projection
  constraint, QR retraction, stop on |dRMS| < 1e-10 RMS, 300 steps): 92 of 100;
* the same with /3 after an accepted step: 87 of 100; with lam0 1e-2 relative and 500 steps: 96 of 100;
* the prototype plus the ridge continuation (mu = 0.1 * 0.8^k): 100 of 100; the same with the
  projection constraint weighted by the mean diagonal of K: 100 of 100;
* this module with a 100 eps ridge on every column solve (the fix below undone): 35 of 40;
* this module without the continuation: 34 of 40; with /3 after an accepted step: 34 of 40;
* this module with decay 0.8 (``mu = 0`` from k = 52): 100 of 100 (0.343 s per start);
* this module (default, decay 0.7, from k = 33): **99 of 100** (0.262 s per start; the other start is
  ``stagnated`` at RMS 2.28).

1. **Which factor is iterated**: the image rows' factor U (the issue's orientation, as in Hong &
   Fitzgibbon's code), not the points' factor: 92 against 87 of 100 with otherwise the same prototype.
2. **The ridge continuation** took the reference from 92 to 100 of 100 (the starts that had failed, at
   RMS 1.13 to 2.07, all reached the optimum) and this module from 34 of 40 to 100 of 100: a start first
   follows a ridged problem whose landscape is smoother, and is released to the true cost after 33
   steps (52 at decay 0.8: 100 of 100 but 30% slower). Its price: at least that many accepted steps,
   also on easy problems (the 80%-missing band at decay 0.8: 0.072 s of CPU per start against 0.019 s
   for the previous engine).
3. **No ridge on the per-column solves.** The previous code added 100 eps of the trace to every ``r x r``
   Gram matrix "to keep it definite". On a point seen in two frames that Gram matrix is square and nearly
   singular, the ridge makes V inexact, the envelope-theorem gradient is then wrong, trials are rejected
   and the damping climbs until a tiny step "converges" at RMS 1.22 to 1.46 with a gradient of norm 3,400
   (the reference, started there, reaches the optimum in 11 steps). With the ridge only where a pattern
   has fewer than r observed rows: 100 of 100 at decay 0.8 (the same code, 35 of 40 with the ridge).
4. /10 after an accepted step, as in the prototype: /3 gave 87 (reference) and 34 of 40.
5. A stop on the relative decrease is no false convergence here: every failed start of every variant above
   ended at a stationary point or at the damping cap, and ``agree`` exposes them.

Older ablations of the previous engine (a script since removed with that engine: x3 / /3 89, x2 / /2 76,
Nielsen's rule 71, Marquardt scaling 14 of 40, sketch starts 70-86 of 100) are in
``docs/missing_data.md``.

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
