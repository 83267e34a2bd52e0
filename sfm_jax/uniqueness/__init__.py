"""Uniqueness and degeneracy of orthographic shape and motion from image data alone (Hu & Ahuja 1994).

X. Hu and N. Ahuja, "Mirror Uncertainty and Uniqueness Conditions for Determining Shape and Motion from
Orthographic Projection", IJCV 1994. Their conditions are stated in terms of the measurements only, and
their proofs are constructive: :func:`analyze` decides which case a set of tracks falls in and returns every
solution the case allows.

The cases (``UniquenessReport.case``):

* ``"general"``: rank W = 3 and rank D = 6 (Theorem 3.1). Shape and motion are determined up to the mirror
  pair ``(R_f, S) <-> (J R_f J, J S)``, ``J = diag(1, 1, -1)`` (eq. 2.11, 2.16).
* ``"two_distinct_views"``: rank W = 3 but rank D < 6: only two distinct views; a one-parameter family of
  metric matrices P = A A^T fits, shape and motion are not determined.
* ``"rotation_about_optical_axis"``: rank W = 2 and every A^f of eq. (4.21) orthonormal: rotations unique by
  eq. (4.47), depths not determined.
* ``"planar"``: rank W = 2 and the points coplanar: plane solutions (l1, l2) of eq. (4.34) from the matrix C
  (4.33): two when C has rank 3 (the optimal phi search of eqs. 4.40-4.45), four, or two when eq. (4.39)
  holds, when C has rank 2 (closed form eqs. 4.35-4.39), infinitely many when C has rank <= 1; and for each
  plane solution up to two rotations per view (eq. 4.27, the sign of b^f).
* ``"collinear"``: every view's image points collinear (section 5): the 2-D problem with Psi (5.3) and d
  (5.6); Theorem 5.1's mirror pair when rank Psi = 2 and rank d = 3 (three distinct angles), not determined
  otherwise.
* ``"no_motion"``: Psi of rank 1 with identical rows (Theorem 5.2), and likewise non-collinear views that are
  all identical (the zero rotation of Theorem 4.1): the motion is zero, the shape is not determined.
* ``"undetermined"``: the other rank-1 cases (Theorem 5.2), and W = 0 within the noise.
* ``"insufficient_data"``: fewer than 3 trajectories or 2 frames (Fact 2.1).

Numerical rank (the paper's "third question", section 3). Every rank and every "is zero" test compares a
quantity with a threshold:

* ``noise`` given (standard deviation of the image coordinates, normalized units): for W, singular values
  above ``NOISE_FACTOR * noise * (sqrt(2F) + sqrt(P - 1))`` count (the largest singular value of a
  registered Gaussian noise matrix is about ``noise * (sqrt(2F) + sqrt(P - 1))``). For the derived matrices
  (D, C, Psi, d) the noise is propagated by a few fixed random probes: W is perturbed by registered noise
  of the given level, and the k-th singular value counts only if it exceeds ``PROBE_FACTOR`` times the
  root-mean-square spectral norm of the change of the matrix projected on its singular subspaces from k on
  (first-order perturbation of a zero singular value: what noise alone would put there). The zero tests
  (A^f orthonormal, identical views, the double root of eq. 4.39) use ``PROBE_FACTOR`` times the RMS norm
  of the probe change of the tested quantity.
* ``noise=None`` and ``rtol=None`` (the default): the noise level is *estimated* from the residual singular
  values of W beyond the third, ``sqrt(sum_{k>3} s_k^2 / ((2F - 3)(P - 4)))`` (orthographic data have rank
  <= 3), then used as above. When there are too few residual degrees of freedom (2F <= 3 or P <= 4) the data
  are taken as exact and the relative tolerance ``DEFAULT_RTOL`` is used.
* ``rtol`` given: singular values below ``rtol`` times the largest singular value of the same matrix are
  zero (and the zero tests use ``rtol`` relative to the quantity's natural scale).

Every threshold is at least ``eps**(2/3)`` (of the dtype) times the matrix's largest singular value, so
that rounding in noiseless data never counts as rank.

Gauge of the returned solutions: world axes are the first frame's camera axes (``rotations[:, 0] = I``),
world origin at the points' centroid, rotations with rows i_f, j_f, k_f (package convention, ``X_c = R_f (s -
t_f)``). Positions put the centroid at depth 1 (orthography does not determine depth, Fact 2.2).

Layout: ``_matrices`` (registered W, D, A^f, C, d), ``_rank`` (the threshold rule and the noise probes),
``_report`` (the result types), ``_analyze`` (:func:`analyze`), one file per case: ``_general`` (rank W =
3, section 3), ``_planar`` (rank W = 2 with views not collinear, section 4), ``_collinear`` (section 5);
``_solutions`` (what the cases share).

Names: :func:`registered_matrix` gives W* (``sfm_jax.factorization.register`` returns ``(T, W*)``);
:func:`D_from_measurements` and :func:`D_from_factor` build D with the rows of
:func:`sfm_jax.factorization.metric.quadratic_rows`, like ``sfm_jax.factorization.metric.D_matrix`` (which
takes the factor, rows block by block).

Implementation notes (where this differs from, or makes precise, the paper's text):

* D (eq. 3.2) has the rows given in the errata; d (eq. 5.6) carries a factor 2 in its middle column so that
  ``d e(p) = 1`` holds for e(p) = [p1, p2, p3] (rank unchanged).
* Sections 4 and 5 use as "first view" the view whose w_f is best conditioned (``reference_frame``); the
  solutions are then re-expressed in the first frame's gauge. The plane (l1, l2) is in the reference view.
* C of rank 2 with more than two rows: the "two independent equations" of eq. (4.37) are the projections of
  ``[C | Delta]`` on its two leading left singular vectors (least squares); rho^2 then comes from eq. (4.43)
  over all rows. Only real plane solutions are counted: a root of eq. (4.37) with rho^2 < 0 has no real
  plane, so a rank-2 C can give two solutions without eq. (4.39) holding (a note says so). Eq. (4.39) is
  decided by the angle between the two roots against its propagated noise (``root_separation``); a double
  root is located by the optimal phi search.
* For each plane solution, the rotation of every view has the two solutions of eq. (4.27), b^f and -b^f
  (``Solutions.rotations`` / ``rotations_alt``); any choice per view reproduces the data, so the full motion
  has up to 2^(F-1) solutions per plane.
* For the cases with infinitely many solutions the listed solutions are representatives: the family of
  metric matrices (rank D = 5, rank d = 2) is sampled along its null direction inside the positive
  definite interval; undetermined depths are set to zero.
"""

from ._analyze import analyze as analyze
from ._matrices import C_matrix as C_matrix
from ._matrices import D_from_factor as D_from_factor
from ._matrices import D_from_measurements as D_from_measurements
from ._matrices import d_matrix as d_matrix
from ._matrices import registered_matrix as registered_matrix
from ._rank import DEFAULT_RTOL as DEFAULT_RTOL
from ._rank import NOISE_FACTOR as NOISE_FACTOR
from ._rank import PROBE_FACTOR as PROBE_FACTOR
from ._rank import numerical_rank as numerical_rank
from ._rank import rank_threshold as rank_threshold
from ._report import CASES as CASES
from ._report import Solutions as Solutions
from ._report import UniquenessReport as UniquenessReport

__all__ = [
    "analyze",
    "C_matrix",
    "D_from_factor",
    "D_from_measurements",
    "d_matrix",
    "registered_matrix",
    "DEFAULT_RTOL",
    "NOISE_FACTOR",
    "PROBE_FACTOR",
    "numerical_rank",
    "rank_threshold",
    "CASES",
    "Solutions",
    "UniquenessReport",
]
