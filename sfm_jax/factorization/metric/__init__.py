"""The metric step of affine factorization, one projection model per file (Poelman & Kanade 1997).

Given the affine factors of the registered measurement matrix, ``W* = M̂ Ŝ`` (eq. 27), the true motion
is ``M = M̂ A`` and the shape ``S = A^{-1} Ŝ`` for the 3 x 3 matrix A that makes the rows of M satisfy the
model's *metric constraints*, which are linear in the six entries of ``Q = A A^T``:

* ``"orthographic"`` (:mod:`._orthographic`): eqs. (10)-(11), ``|m_f| = |n_f| = 1``, ``m_f . n_f = 0``;
* ``"scaled_orthographic"`` (:mod:`._scaled_orthographic`): eqs. (56)-(58);
* ``"paraperspective"`` (:mod:`._paraperspective`): eqs. (29), (31), (32).

:func:`constraints` builds the linear system, :func:`solve` its least-squares solution Q with the
positive-definiteness check and A from Q's eigendecomposition, :func:`recover_motion` the camera axes
(eqs. 4; 59; 35-39 plus the non-linear fit of eq. 33) and depths (eqs. 29, 55). :func:`D_matrix` is Hu &
Ahuja's uniqueness matrix. All functions are unbatched and jittable; use ``jax.vmap`` for batches.
"""

from ._common import D_matrix as D_matrix
from ._common import MetricSolution as MetricSolution
from ._common import psd_factor as psd_factor
from ._common import quadratic_rows as quadratic_rows
from ._common import solve_least_squares as solve_least_squares
from ._common import sym_from_vec as sym_from_vec
from ._common import vec_from_sym as vec_from_sym
from ._models import MODELS as MODELS
from ._models import PSD_RTOL as PSD_RTOL
from ._models import constraints as constraints
from ._models import depths as depths
from ._models import recover_motion as recover_motion
from ._models import solve as solve

__all__ = [
    "D_matrix",
    "MetricSolution",
    "psd_factor",
    "quadratic_rows",
    "solve_least_squares",
    "sym_from_vec",
    "vec_from_sym",
    "MODELS",
    "PSD_RTOL",
    "constraints",
    "depths",
    "recover_motion",
    "solve",
]
