"""Orthographic, scaled-orthographic and paraperspective factorization (Poelman & Kanade 1997).

:func:`factorize` recovers shape and motion from tracks ``(F, P, 2)`` in normalized image coordinates
with every step of the paper:

1. registration, eq. (25): T holds the row means of W (x_f, y_f), W* = W - T 1^T (eq. 26);
2. the rank-3 SVD of W* (eq. 27), ``M̂ = U_3 Σ_3^{1/2}``, ``Ŝ = Σ_3^{1/2} V_3^T``, all singular values
   recorded;
3. the model's metric constraints, linear in the six entries of Q = A A^T (eqs. 10-11; 56-58; 29, 31, 32),
   solved by least squares; a Q that is not positive definite is replaced by the nearest positive
   semi-definite one and reported (:mod:`sfm_jax.factorization.metric`);
4. A from Q's eigendecomposition, M = M̂ A, S = A^{-1} Ŝ (eq. 9);
5. motion recovery (eq. 4; eq. 59; eqs. 35-39, the closest orthonormal pair and a Gauss-Newton fit of
   i_f, j_f, z_f to eq. 33);
6. the world aligned with the first camera (i_1 = x, j_1 = y), depths (eqs. 29, 55) and translations
   (eqs. 19-20), then the scale fixed by z_1 = 1.

**The mirror pair.** A is determined only up to ``A -> A U`` with U orthogonal: rotations are the gauge,
reflections give the mirror-conjugate solution (Hu & Ahuja 1994, eq. 2.11, A -> A J, J = diag(1, 1,
-1)), which explains affine data exactly as well under all three models. It is computed by redoing
motion recovery with A J (for paraperspective it is not simply the reflected rotations). Both are
scored by how well they explain the tracks under full perspective projection (with their recovered
positions); the better one is returned and the other is in ``.mirror``. At close range the perspective
effects break the tie; far away (or for orthographic data) the pair is a genuine ambiguity and the order
is arbitrary.

**Gradients.** ``jax.grad`` through :func:`factorize` is finite also when singular values of W* repeat
(symmetric scenes) and when W* has exact rank 3 (noiseless data): the rank-3 truncated SVD has a custom
JVP with safe denominators, and the eigendecomposition of Q another (see :mod:`sfm_jax.factorization.metric`).

The code is in private files, re-exported here: ``_svd`` (registration and the rank-3 factors, eqs. 25-27),
``_metric_step`` (metric constraints, motion recovery, the mirror pair, the result codes), ``_missing``
(the low-rank fit and the polish of missing data), ``_api`` (:func:`factorize`).
"""

from ..lowrank import low_rank as low_rank
from . import metric as metric
from ._api import _factorize_full as _factorize_full
from ._api import factorize as factorize
from ._metric_step import RANK_RTOL as RANK_RTOL
from ._metric_step import SPREAD_RTOL as SPREAD_RTOL
from ._metric_step import UNIQUE_RTOL as UNIQUE_RTOL
from ._metric_step import _from_affine_factors as _from_affine_factors
from ._metric_step import _perspective_rms as _perspective_rms
from ._metric_step import _recover as _recover
from ._missing import POLISH_ROUNDS as POLISH_ROUNDS
from ._missing import _factorize_missing as _factorize_missing
from ._missing import _polish as _polish
from ._missing import _refit_cameras as _refit_cameras
from ._missing import _refit_points as _refit_points
from ._svd import _rank3 as _rank3
from ._svd import affine_factors as affine_factors
from ._svd import register as register

__all__ = [
    "factorize",
    "register",
    "affine_factors",
    "low_rank",
    "RANK_RTOL",
    "UNIQUE_RTOL",
    "SPREAD_RTOL",
    "POLISH_ROUNDS",
]
