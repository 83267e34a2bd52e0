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

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import is_concrete

__all__ = [
    "analyze",
    "UniquenessReport",
    "Solutions",
    "CASES",
    "D_matrix",
    "D_from_factor",
    "C_matrix",
    "d_matrix",
    "numerical_rank",
    "rank_threshold",
    "register",
    "NOISE_FACTOR",
    "PROBE_FACTOR",
    "DEFAULT_RTOL",
]

CASES = (
    "general",
    "two_distinct_views",
    "rotation_about_optical_axis",
    "planar",
    "collinear",
    "no_motion",
    "undetermined",
    "insufficient_data",
)

NOISE_FACTOR = 2.0
"""Safety factor on the expected largest noise singular value ``noise * (sqrt(m) + sqrt(n))`` of W."""
PROBE_FACTOR = 3.0
"""Safety factor on the noise-probe perturbation of the derived matrices (D, C, Psi, d, ...)."""
DEFAULT_RTOL = 1e-8
"""Relative tolerance used when the data are taken as exact (no ``noise``, no ``rtol`` and too few residual
degrees of freedom in W to estimate the noise)."""
_NUM_PROBES = 8
_FAMILY_SAMPLES = 5
_J = np.diag([1.0, 1.0, -1.0])


# --------------------------------------------------------------------------------------------------------
# Jittable cores
# --------------------------------------------------------------------------------------------------------


def _xp(x):
    """The array module for ``x``: numpy for numpy inputs (host-level analysis), else jax.numpy."""
    return np if isinstance(x, np.ndarray | np.generic) else jnp


def register(W: jax.Array) -> jax.Array:
    """Registered (normalized) measurement matrix: subtract each row's mean (Hu & Ahuja eq. 2.2)."""
    return W - _xp(W).mean(W, axis=-1, keepdims=True)


def _sym_coeffs(a: jax.Array, b: jax.Array) -> jax.Array:
    """Coefficients of ``a^T P b`` in e(P) = [p1..p6] (eq. 3.9), for ``(..., 3)`` vectors."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return _xp(a).stack(
        [a0 * b0, a0 * b1 + a1 * b0, a0 * b2 + a2 * b0, a1 * b1, a1 * b2 + a2 * b1, a2 * b2], -1
    )


def D_from_factor(L: jax.Array) -> jax.Array:
    """The matrix D ``(3F, 6)`` of Hu & Ahuja eq. (3.2) (rows as in the errata) from a factor L ``(2F, 3)``.

    ``L`` is in the package layout (u rows of all frames, then v rows). For each frame f the rows are
    ``[u1^2, 2u1u2, 2u1u3, u2^2, 2u2u3, u3^2]``, ``[v1^2, ...]`` and ``[u1v1, u1v2+u2v1, ...]`` so that
    ``D e(P) = B`` with B = [1, 1, 0, ...] expresses eq. (3.8), ``u^T P u = v^T P v = 1``, ``u^T P v = 0``.
    """
    F = L.shape[0] // 2
    u, v = L[:F], L[F:]
    return _xp(L).stack([_sym_coeffs(u, u), _sym_coeffs(v, v), _sym_coeffs(u, v)], axis=1).reshape(3 * F, 6)


def _factor3(W: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Rank-3 factor of W: ``L = U_3 sqrt(2F / 3)`` (rows of unit norm on average), and V_3, s."""
    U, s, Vt = _xp(W).linalg.svd(W, full_matrices=False)
    F = W.shape[0] // 2
    return U[:, :3] * math.sqrt(2.0 * F / 3.0), Vt[:3], s


def D_matrix(W_registered: jax.Array) -> jax.Array:
    """D ``(3F, 6)`` of eq. (3.2) for a registered measurement matrix ``(2F, P)`` (jittable).

    W is factorized as ``W = L Y`` (eq. 3.1) with ``L = U_3 sqrt(2F/3)`` from its SVD; rank D is invariant to
    that choice (``L -> L G`` maps D to ``D K(G)`` with K invertible). Requires ``min(2F, P) >= 3``.
    """
    L, _, _ = _factor3(W_registered)
    return D_from_factor(L)


def _frames(W: jax.Array) -> jax.Array:
    """Per-frame 2 x P blocks w_f (eq. 2.4), shape ``(F, 2, P)``."""
    F = W.shape[0] // 2
    return _xp(W).stack([W[:F], W[F:]], axis=1)


def _A_matrices(W: jax.Array, ref: int) -> jax.Array:
    """A^f ``(F, 2, 2)`` with ``w_f = A^f w_ref`` in least squares (eq. 4.21)."""
    xp = _xp(W)
    w = _frames(W)
    wr = w[ref]
    G = wr @ wr.T
    return xp.linalg.solve(G[None], xp.einsum("fip,jp->fij", w, wr).transpose(0, 2, 1)).transpose(0, 2, 1)


def C_matrix(A: jax.Array) -> tuple[jax.Array, jax.Array]:
    """C ``(n, 3)`` and Delta ``(n,)`` of eqs. (4.32)-(4.33) from matrices A^f ``(n, 2, 2)`` (jittable).

    Row f is ``[alpha_f, beta_f, gamma_f]`` with ``alpha = 1 - |a2|^2``, ``beta = 2 a1.a2``,
    ``gamma = 1 - |a1|^2`` and ``delta = (a1.a2)^2 - alpha gamma``, a_i the columns of A^f, so that
    ``C [l1^2, l1 l2, l2^2]^T = Delta`` (eq. 4.34).
    """
    xp = _xp(A)
    a1, a2 = A[:, :, 0], A[:, :, 1]
    n11, n22, n12 = xp.sum(a1 * a1, -1), xp.sum(a2 * a2, -1), xp.sum(a1 * a2, -1)
    alpha, beta, gamma = 1.0 - n22, 2.0 * n12, 1.0 - n11
    delta = n12 * n12 - alpha * gamma
    return xp.stack([alpha, beta, gamma], -1), delta


def d_matrix(l: jax.Array) -> jax.Array:
    """The matrix d ``(F, 3)`` of eq. (5.6) from the 2-D factor l ``(F, 2)`` (jittable).

    Rows ``[l1^2, 2 l1 l2, l2^2]``.

    The factor 2 in the middle column makes ``d e(p) = 1`` with e(p) = [p1, p2, p3] of eq. (5.8); the paper
    omits it (which rescales p2 and leaves the rank unchanged).
    """
    return _xp(l).stack([l[:, 0] ** 2, 2.0 * l[:, 0] * l[:, 1], l[:, 1] ** 2], -1)


def _floor_rel(dtype) -> float:
    return float(np.finfo(np.dtype(dtype)).eps) ** (2.0 / 3.0)


def rank_threshold(singular_values, *, noise=None, rtol=None, shape=None, atol=None):
    """The threshold below which singular values count as zero (jittable; options are static Python values).

    Args:
        singular_values: ``(n,)`` singular values of a matrix (any order).
        noise: standard deviation of i.i.d. noise on the matrix's entries; gives
            ``NOISE_FACTOR * noise * (sqrt(m) + sqrt(n))`` for a matrix of ``shape (m, n)`` (required then).
        rtol: relative tolerance: ``rtol * max(singular_values)``.
        shape: ``(m, n)`` of the matrix (for ``noise``).
        atol: an absolute threshold (e.g. from a noise propagation).

    Returns:
        The largest of the thresholds that apply and ``eps**(2/3) * max(singular_values)``; with no
        ``noise``, ``rtol`` or ``atol``, ``DEFAULT_RTOL * max(singular_values)``.
    """
    s = jnp.asarray(singular_values)
    if not jnp.issubdtype(s.dtype, jnp.floating):
        s = s.astype(jnp.result_type(float))
    smax = jnp.max(s) if s.size else jnp.zeros((), s.dtype)
    tau = _floor_rel(s.dtype) * smax
    if noise is not None:
        if shape is None:
            raise ValueError("`rank_threshold(shape=...)` must be given with `noise`; got None")
        m, n = shape
        tau = jnp.maximum(tau, NOISE_FACTOR * noise * (math.sqrt(m) + math.sqrt(n)))
    if rtol is not None:
        tau = jnp.maximum(tau, rtol * smax)
    if atol is not None:
        tau = jnp.maximum(tau, atol)
    if noise is None and rtol is None and atol is None:
        tau = jnp.maximum(tau, DEFAULT_RTOL * smax)
    return tau


def numerical_rank(singular_values, *, noise=None, rtol=None, shape=None, atol=None):
    """Number of singular values above :func:`rank_threshold` (same arguments; jittable; an int array)."""
    tau = rank_threshold(singular_values, noise=noise, rtol=rtol, shape=shape, atol=atol)
    return jnp.sum(jnp.asarray(singular_values) > tau)


# --------------------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------------------


class Solutions(eqx.Module):
    """Solutions of shape and motion that the data allow, K of them, in the package conventions.

    Gauge: world axes = the first frame's camera axes (``rotations[k, 0] = I``), origin at the centroid.
    Each solution reproduces the registered measurements (``residual``); mirror partners are listed next to
    each other where the case has them (``(J R_f J, J s)``, eq. 2.16). For cases with infinitely many
    solutions the list is a representative sample and :attr:`UniquenessReport.num_solutions` is ``inf``.
    """

    rotations: jax.Array
    """``(K, F, 3, 3)`` camera rotations, rows i_f, j_f, k_f."""
    points: jax.Array
    """``(K, P, 3)`` points, centroid at the origin, in the first camera's axes."""
    positions: jax.Array
    """``(K, F, 3)`` focal points t_f; the component along k_f is set so the centroid's depth is 1."""
    residual: jax.Array
    """``(K,)`` root-mean-square difference (normalized units) between the tracks and the orthographic
    projection of each solution; at the noise level for a valid solution."""
    rotations_alt: jax.Array
    """``(K, F, 3, 3)``: for ``"planar"``, the second rotation solution of eq. (4.27) in each view (b^f ->
    -b^f); any per-view choice between ``rotations`` and ``rotations_alt`` reproduces the data equally.
    Equal to ``rotations`` in the other cases."""
    residual_alt: jax.Array
    """``(K,)`` as :attr:`residual`, for ``rotations_alt``."""
    plane: jax.Array | None = None
    """``(K, 2)`` the plane parameters (l1, l2) of eq. (4.2), ``Z = l1 x + l2 y`` in the reference view's
    camera coordinates (:attr:`UniquenessReport.reference_frame`), for ``"planar"``; else None."""
    angles: jax.Array | None = None
    """``(K, F)`` the 2-D rotation angles theta_f of eq. (5.3) (``theta_0 = 0``) for ``"collinear"``; else
    None."""

    @property
    def count(self) -> int:
        """K, the number of solutions listed."""
        return int(self.points.shape[0])


class UniquenessReport(eqx.Module):
    """What orthographic tracks determine (Hu & Ahuja 1994).

    The case, the number of solutions, the decisive ranks with the singular values they were read from, and
    the solutions themselves. Produced by :func:`analyze`; host-level (plain Python values next to arrays).
    ``summary()`` formats it.
    """

    case: str = eqx.field(static=True)
    """One of :data:`CASES` (see the module docstring)."""
    num_solutions: float = eqx.field(static=True)
    """Number of solutions: 2 (a mirror pair), 4 (planar, C of rank 2), or ``math.inf`` (not determined,
    including ``"insufficient_data"``). For ``"planar"`` it counts the real plane solutions (l1, l2): 2 when C
    has rank 3; 4 when C has rank 2, or 2 when eq. (4.39) holds within the noise or when one root of eq.
    (4.37) gives rho^2 < 0 (no real plane; see :attr:`notes`); inf when C has rank <= 1. The rotations per
    view are counted by :attr:`num_rotation_solutions`."""
    num_rotation_solutions: int | None = eqx.field(static=True)
    """``"planar"``: rotation solutions per view of eq. (4.27) for each plane solution (2: b^f and -b^f; 1
    when every b^f is zero); ``"rotation_about_optical_axis"``: 1 (eq. 4.47); else None."""
    num_frames: int = eqx.field(static=True)
    """F."""
    num_points: int = eqx.field(static=True)
    """P."""
    noise: float | None = eqx.field(static=True)
    """The noise level (normalized units) the thresholds were derived from: the one given, the one estimated
    from W (see :attr:`noise_estimated`), or None when a relative tolerance was used."""
    noise_estimated: bool = eqx.field(static=True)
    """True when :attr:`noise` was estimated from the residual singular values of W."""
    rtol: float | None = eqx.field(static=True)
    """The relative tolerance used (given, or :data:`DEFAULT_RTOL`), or None."""
    rank_W: int | None = eqx.field(static=True)
    """Numerical rank of the registered measurement matrix W ``(2F, P)`` (eq. 2.5); None if insufficient."""
    singular_values_W: jax.Array | None
    """Singular values of the registered W, descending."""
    threshold_W: float | None = eqx.field(static=True)
    """Threshold rank_W was read with."""
    rank_D: int | None = eqx.field(static=True)
    """Rank of D ``(3F, 6)`` (eq. 3.2) when rank W >= 3, else None."""
    singular_values_D: jax.Array | None
    """Singular values of D, descending (None when rank_D is None)."""
    threshold_D: float | None = eqx.field(static=True)
    """Threshold rank_D was read with."""
    rank_w: tuple[int, ...] | None = eqx.field(static=True)
    """Per-frame rank of w_f ``(2, P)`` (eq. 2.4) when rank W <= 2 (1: the view's points are collinear)."""
    reference_frame: int | None = eqx.field(static=True)
    """The frame used as the first view in sections 4 and 5 (largest second resp. first singular value of
    w_f), or None."""
    rank_C: int | None = eqx.field(static=True)
    """Rank of C ``(F - 1, 3)`` (eq. 4.33) in the planar case, else None."""
    singular_values_C: jax.Array | None
    """Singular values of C, descending."""
    threshold_C: float | None = eqx.field(static=True)
    """Threshold rank_C was read with."""
    discriminant: float | None = eqx.field(static=True)
    """``b^2 - 4ac`` of eqs. (4.37)-(4.39) when rank C = 2 (for the two equations spanning the system, with
    the sign of the pair chosen so that ``a + c >= 0``), else None."""
    root_separation: float | None = eqx.field(static=True)
    """Angle (radians, in [0, pi/2]) between the two directions phi solving eq. (4.37) when rank C = 2: zero
    for a double root (eq. 4.39 holds) or complex roots. Eq. (4.39) is taken to hold, and two plane solutions
    instead of four are returned, when it is below :attr:`threshold_root_separation`."""
    threshold_root_separation: float | None = eqx.field(static=True)
    """Threshold for the root-separation test (noise propagated through the roots by the probes)."""
    orthonormality: float | None = eqx.field(static=True)
    """``max_f |A^f A^fT - I|`` (spectral norm of the stacked deviations; eq. 4.47's test) when rank W = 2."""
    threshold_orthonormality: float | None = eqx.field(static=True)
    """Threshold for the orthonormality test."""
    motion: float | None = eqx.field(static=True)
    """Spectral norm of the stacked differences between each view and the reference view (w_f - w_ref, or
    the rows of Psi minus the reference row): zero for no motion."""
    threshold_motion: float | None = eqx.field(static=True)
    """Threshold for the no-motion test."""
    rank_Psi: int | None = eqx.field(static=True)
    """Rank of the reduced 2-D measurement matrix Psi ``(F, P)`` (eq. 5.3) in the collinear case."""
    singular_values_Psi: jax.Array | None
    """Singular values of Psi, descending."""
    threshold_Psi: float | None = eqx.field(static=True)
    """Threshold rank_Psi was read with."""
    rank_d: int | None = eqx.field(static=True)
    """Rank of d ``(F, 3)`` (eq. 5.6) when rank Psi = 2."""
    singular_values_d: jax.Array | None
    """Singular values of d, descending."""
    threshold_d: float | None = eqx.field(static=True)
    """Threshold rank_d was read with."""
    solutions: Solutions | None
    """Every solution the case allows (a representative sample when there are infinitely many); None for
    ``"insufficient_data"``."""
    notes: tuple[str, ...] = eqx.field(static=True, default=())
    """Plain-language remarks (e.g. rank W above 3: the data are not rigid orthographic within the noise)."""

    @property
    def determined(self) -> bool:
        """True when shape and motion are determined up to finitely many solutions."""
        return 0 < self.num_solutions < math.inf

    def summary(self) -> str:
        """A readable multi-line report (what ``sfm-jax analyze TRACKS`` prints)."""

        def sv(x, k=8):
            if x is None:
                return ""
            vals = np.asarray(x)[:k]
            more = " ..." if np.asarray(x).size > k else ""
            return "[" + ", ".join(f"{v:.3g}" for v in vals) + more + "]"

        def fmt(v):
            return "n/a" if v is None else f"{v:.3g}"

        verdict = {
            "general": "shape and motion determined up to the mirror pair (Theorem 3.1)",
            "two_distinct_views": "only two distinct views: shape and motion NOT determined (rank D < 6)",
            "rotation_about_optical_axis": (
                "rotation about the optical axis only: rotations unique (eq. 4.47), shape NOT determined"
            ),
            "planar": "coplanar points (Theorem 4.1)",
            "collinear": "collinear image points: the 2-D problem of section 5 (Theorem 5.1)",
            "no_motion": "no motion: the views are identical; shape NOT determined (Theorem 5.2)",
            "undetermined": "shape and motion NOT determined (Theorem 5.2)",
            "insufficient_data": "fewer than 3 trajectories or 2 frames: nothing is determined",
        }[self.case]
        n = self.num_solutions
        nsol = "infinitely many" if n == math.inf else str(int(n))
        lines = [
            "Hu & Ahuja (1994) uniqueness analysis (orthographic)",
            f"  data: {self.num_frames} frames x {self.num_points} points",
            f"  case: {self.case}: {verdict}",
            f"  solutions: {nsol}" + (" plane solutions (l1, l2)" if self.case == "planar" else ""),
        ]
        if self.num_rotation_solutions is not None:
            lines.append(f"  rotation solutions per view: {self.num_rotation_solutions} (eq. 4.27 / 4.47)")
        if self.noise is not None:
            how = "estimated from W" if self.noise_estimated else "given"
            lines.append(f"  noise level: {self.noise:.3g} (normalized units, {how})")
        elif self.rtol is not None:
            lines.append(f"  relative tolerance: {self.rtol:.3g}")
        if self.rank_W is not None:
            lines.append(
                f"  rank W = {self.rank_W} (threshold {fmt(self.threshold_W)}): singular values "
                f"{sv(self.singular_values_W)}"
            )
        if self.rank_D is not None:
            lines.append(
                f"  rank D = {self.rank_D} of 6 (threshold {fmt(self.threshold_D)}): "
                f"{sv(self.singular_values_D)}"
            )
        if self.rank_w is not None:
            n1 = sum(1 for r in self.rank_w if r <= 1)
            lines.append(
                f"  views with collinear image points: {n1} of {len(self.rank_w)}; reference view "
                f"{self.reference_frame}"
            )
        if self.motion is not None:
            lines.append(
                f"  motion |view - reference| = {self.motion:.3g} (threshold {fmt(self.threshold_motion)})"
            )
        if self.orthonormality is not None:
            lines.append(
                f"  |A^f A^fT - I| = {self.orthonormality:.3g} (threshold "
                f"{fmt(self.threshold_orthonormality)})"
            )
        if self.rank_C is not None:
            lines.append(
                f"  rank C = {self.rank_C} of 3 (threshold {fmt(self.threshold_C)}): "
                f"{sv(self.singular_values_C)}"
            )
        if self.discriminant is not None:
            lines.append(
                f"  eq. 4.39: b^2 - 4ac = {self.discriminant:.3g}; roots of eq. 4.37 "
                f"{self.root_separation:.3g} rad apart (threshold {fmt(self.threshold_root_separation)})"
            )
        if self.rank_Psi is not None:
            lines.append(
                f"  rank Psi = {self.rank_Psi} (threshold {fmt(self.threshold_Psi)}): "
                f"{sv(self.singular_values_Psi)}"
            )
        if self.rank_d is not None:
            lines.append(
                f"  rank d = {self.rank_d} of 3 (threshold {fmt(self.threshold_d)}): "
                f"{sv(self.singular_values_d)}"
            )
        if self.solutions is not None:
            res = np.asarray(self.solutions.residual)
            lines.append(
                f"  solutions listed: {self.solutions.count}"
                + ("" if n < math.inf else " (a representative sample)")
                + (f"; residual rms {res.max():.3g}" if res.size else "")
            )
            if self.solutions.plane is not None:
                for k, (l1, l2) in enumerate(np.asarray(self.solutions.plane)):
                    lines.append(f"    plane {k}: Z = {l1:+.4g} x {l2:+.4g} y (view {self.reference_frame})")
        for note in self.notes:
            lines.append(f"  note: {note}")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------
# Host-level helpers (numpy on concrete values; the jittable cores above are used where they apply)
# --------------------------------------------------------------------------------------------------------


def _probe_diffs(fn, W, sigma):
    """Changes ``fn(W + sigma E_k) - fn(W)`` for fixed registered Gaussian probes E_k (first-order noise)."""
    rng = np.random.default_rng(0)  # fixed probes: the analysis is deterministic
    E = rng.standard_normal((_NUM_PROBES,) + tuple(W.shape)).astype(W.dtype)
    E = E - E.mean(axis=-1, keepdims=True)
    base = np.asarray(fn(W))
    return base, np.stack([np.asarray(fn(W + sigma * e)) - base for e in E])


def _probe(fn, W, sigma):
    """RMS norm (spectral for matrices) of the probe changes of ``fn(W)``."""
    if sigma is None or sigma <= 0:
        return 0.0
    _, diff = _probe_diffs(fn, W, sigma)
    if diff.ndim <= 2:
        norms = np.abs(diff.reshape(diff.shape[0], -1)).max(axis=1)
    else:
        norms = _spectral_norms(diff.reshape(diff.shape[0], diff.shape[1], -1))
    return float(np.sqrt(np.mean(norms**2)))


def _spectral_norms(x: np.ndarray) -> np.ndarray:
    """Largest singular value of each matrix in a batch ``(k, m, n)``."""
    if x.shape[1] == 0 or x.shape[2] == 0:
        return np.zeros(x.shape[0])
    G = x @ np.swapaxes(x, 1, 2) if x.shape[1] <= x.shape[2] else np.swapaxes(x, 1, 2) @ x
    return np.sqrt(np.clip(np.linalg.eigvalsh(G)[:, -1], 0.0, None))  # largest eigenvalue of the Gram matrix


class _Tol:
    """Threshold policy of one analysis (see the module docstring)."""

    def __init__(self, sigma, rtol, dtype):
        self.sigma = sigma
        self.rtol = rtol
        self.floor = _floor_rel(dtype)
        self.dtype = dtype

    def rank(self, s, fn=None, W=None, shape=None):
        """(rank, threshold) of the singular values ``s`` of W (analytic noise) or of ``fn(W)`` (probes).

        With probes, the k-th singular value is compared with the noise it would have if it were zero: the
        RMS spectral norm of the probe changes projected on the singular subspaces from k on,
        ``U[:, k:]^T dX V[:, k:]`` (first-order perturbation of zero singular values). The rank is the
        number of leading singular values above their thresholds; the threshold returned is the one of the
        first singular value counted as zero (or of the last one when none is).
        """
        s = np.asarray(s)
        smax = float(s.max()) if s.size else 0.0
        base_tau = self.floor * smax
        if self.rtol is not None:
            base_tau = max(base_tau, self.rtol * smax)
        if self.sigma is None or self.sigma <= 0:
            return int(np.sum(s > base_tau)), base_tau
        if fn is None:
            m, n = shape
            tau = max(base_tau, NOISE_FACTOR * self.sigma * (math.sqrt(m) + math.sqrt(n)))
            return int(np.sum(s > tau)), tau
        X, diff = _probe_diffs(fn, W, self.sigma)
        U, s, Vt = np.linalg.svd(X, full_matrices=False)

        def tau_k(k):
            # (I - U_k U_k^T) dX (I - V_k V_k^T): the probe change seen by the singular values from k on.
            left = diff - U[:, :k][None] @ (U[:, :k].T[None] @ diff)
            proj = left - (left @ Vt[:k].T[None]) @ Vt[:k][None]
            nk = _spectral_norms(proj)
            return max(base_tau, PROBE_FACTOR * float(np.sqrt(np.mean(nk**2))))

        rank, tau = 0, tau_k(0)
        while rank < s.size and s[rank] > tau:  # thresholds only up to the first zero singular value
            rank += 1
            tau = tau_k(min(rank, s.size - 1))
        return rank, tau

    def zero(self, value, scale, fn=None, W=None):
        """(is_zero, threshold) for a nonnegative statistic whose natural scale is ``scale``."""
        tau = self.floor * scale
        if self.sigma is not None and fn is not None:
            tau = max(tau, PROBE_FACTOR * _probe(fn, W, self.sigma))
        if self.rtol is not None:
            tau = max(tau, self.rtol * scale)
        return bool(abs(value) <= tau), tau


def _svals(X) -> np.ndarray:
    return np.linalg.svd(np.asarray(X), compute_uv=False)


def _gauge_first(R, X, R_alt=None):
    """Re-express a solution with world axes = the first camera's axes: R_f R_0^T, s R_0^T."""
    R0 = R[0]
    out = (R @ R0.T, X @ R0.T)
    if R_alt is not None:
        out = out + (R_alt @ R0.T,)
    return out


def _rotations_from_M(M: np.ndarray) -> np.ndarray:
    """Rotations (F, 3, 3) from a motion matrix (2F, 3): the nearest orthonormal pair of each frame's rows."""
    F = M.shape[0] // 2
    U, _, Vt = np.linalg.svd(np.stack([M[:F], M[F:]], axis=2), full_matrices=False)  # (F, 3, 2) polar factor
    ij = U @ Vt
    i, j = ij[:, :, 0], ij[:, :, 1]
    return np.stack([i, j, np.cross(i, j)], axis=1)


def _fit_points(R: np.ndarray, W: np.ndarray, basis: np.ndarray | None = None) -> np.ndarray:
    """Least-squares points (P, 3) for rotations (F, 3, 3) and registered W, optionally in span(basis)."""
    M = np.concatenate([R[:, 0, :], R[:, 1, :]], axis=0)
    if basis is None:
        S = np.linalg.lstsq(M, W, rcond=None)[0]
        return S.T
    xi = np.linalg.lstsq(M @ basis, W, rcond=None)[0]
    return (basis @ xi).T


def _kabsch(Cm: np.ndarray, Dm: np.ndarray) -> np.ndarray:
    """Rotation R minimizing |R Dm - Cm| (both 3 x k): eq. (4.27) in least squares."""
    U, _, Vt = np.linalg.svd(Cm @ Dm.T)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def _psd_factor(P: np.ndarray) -> np.ndarray:
    """A with A A^T = the nearest positive semi-definite matrix to symmetric P (appendix, eq. A.3)."""
    lam, V = np.linalg.eigh((P + P.T) / 2.0)
    return V * np.sqrt(np.clip(lam, 0.0, None))[None, :]


def _P_from_e(e: np.ndarray) -> np.ndarray:
    """Symmetric P (..., 3, 3) of eq. (3.9) from e(P) (..., 6)."""
    idx = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
    return e[..., idx]


def _p_from_e(e: np.ndarray) -> np.ndarray:
    """Symmetric p (..., 2, 2) of eq. (5.8) from e(p) (..., 3)."""
    return e[..., np.array([[0, 1], [1, 2]])]


def _family(e_p: np.ndarray, n: np.ndarray, to_mat) -> list[np.ndarray]:
    """Samples of the positive-definite part of the family e_p + t n (a convex interval of t)."""
    scale = float(np.linalg.norm(e_p)) + 1.0
    ts = np.linspace(-20.0 * scale, 20.0 * scale, 4001)
    ok = np.linalg.eigvalsh(to_mat((e_p[:, None] + ts[None, :] * n[:, None]).T)).min(axis=-1) > 0
    if not ok.any():
        return [e_p]
    lo, hi = ts[ok].min(), ts[ok].max()
    return [e_p + (lo + q * (hi - lo)) * n for q in np.linspace(0.1, 0.9, _FAMILY_SAMPLES)]


# --------------------------------------------------------------------------------------------------------
# analyze
# --------------------------------------------------------------------------------------------------------


def analyze(tracks, *, noise=None, rtol=None) -> UniquenessReport:
    """Decide what orthographic tracks determine, and return every solution they allow (Hu & Ahuja 1994).

    Host-level function: it reads ranks from concrete singular values and branches in Python, so it cannot be
    traced (``jit``/``vmap``); the jittable pieces are :func:`D_matrix`, :func:`C_matrix`, :func:`d_matrix`
    and :func:`numerical_rank`.

    Args:
        tracks: ``(F, P, 2)`` image coordinates in normalized units, orthographic (any F >= 1, P >= 1;
            fewer than 2 frames or 3 points is the ``"insufficient_data"`` case). Registration (subtracting
            each frame's centroid, eq. 2.2) is done here.
        noise: standard deviation of the image noise in normalized units (for 1 px noise with focal length
            ``l`` pixels, ``1 / l``). Thresholds are derived from it (see the module docstring).
        rtol: relative tolerance for every rank and zero test instead (or in addition: the larger threshold
            wins). With neither, the noise level is estimated from the singular values of W beyond the
            third, falling back to :data:`DEFAULT_RTOL` when W has too few residual degrees of freedom.

    Returns:
        A :class:`UniquenessReport` (``report.summary()`` formats it).

    Raises:
        ValueError: if ``tracks`` is not a finite real ``(F, P, 2)`` array, if all its points coincide in
            every frame, or if ``noise`` / ``rtol`` is negative or not finite.
    """
    if not is_concrete(tracks):
        raise ValueError(
            "`analyze(tracks=...)` must be a concrete array (analyze is host-level: do not jit "
            "or vmap it); got a traced value"
        )
    arr = np.asarray(tracks)
    if arr.ndim != 3 or arr.shape[-1] != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(
            f"`analyze(tracks=...)` must have shape (F, P, 2) with F >= 1 and P >= 1; got {tuple(arr.shape)}"
        )
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"`analyze(tracks=...)` must be a real array; got dtype {arr.dtype}")
    dtype = jnp.asarray(tracks).dtype if np.issubdtype(arr.dtype, np.floating) else jnp.result_type(float)
    arr = arr.astype(np.dtype(dtype))
    if not np.all(np.isfinite(arr)):
        bad = int(np.sum(~np.isfinite(arr)))
        raise ValueError(f"`analyze(tracks=...)` must be finite; got {bad} non-finite values")
    for name, val in (("noise", noise), ("rtol", rtol)):
        if val is not None:
            try:
                fval = float(val)
            except (TypeError, ValueError):
                raise ValueError(
                    f"`analyze({name}=...)` must be a nonnegative float or None; got {val!r}"
                ) from None
            if not (math.isfinite(fval) and fval >= 0):
                raise ValueError(
                    f"`analyze({name}=...)` must be a nonnegative finite float or None; got {val!r}"
                )
    noise = None if noise is None else float(noise)
    rtol = None if rtol is None else float(rtol)
    F, P = arr.shape[0], arr.shape[1]
    base = dict(num_frames=F, num_points=P)
    empty = dict(
        rank_W=None,
        singular_values_W=None,
        threshold_W=None,
        rank_D=None,
        singular_values_D=None,
        threshold_D=None,
        rank_w=None,
        reference_frame=None,
        rank_C=None,
        singular_values_C=None,
        threshold_C=None,
        discriminant=None,
        root_separation=None,
        threshold_root_separation=None,
        orthonormality=None,
        threshold_orthonormality=None,
        motion=None,
        threshold_motion=None,
        rank_Psi=None,
        singular_values_Psi=None,
        threshold_Psi=None,
        rank_d=None,
        singular_values_d=None,
        threshold_d=None,
        num_rotation_solutions=None,
        solutions=None,
        notes=(),
    )
    if F < 2 or P < 3:
        return UniquenessReport(
            case="insufficient_data",
            num_solutions=math.inf,
            noise=noise,
            noise_estimated=False,
            rtol=rtol,
            **base,
            **{**empty, "notes": ("at least 3 trajectories over at least 2 frames are needed (Fact 2.1)",)},
        )
    if np.max(np.ptp(arr, axis=1)) == 0.0:
        raise ValueError(
            f"`analyze(tracks=...)` must contain distinct points; got all {P} points identical in every frame"
        )
    return _analyze(arr, dtype, noise, rtol, base, empty)


def _analyze(arr, dtype, noise, rtol, base, empty):
    F, P = arr.shape[0], arr.shape[1]
    W = register(np.concatenate([arr[..., 0], arr[..., 1]], axis=0))  # eq. (2.5), registered (2.2)
    Wj = W
    sW = _svals(W)
    notes: list[str] = []
    noise_estimated = False
    sigma = noise
    if noise is None and rtol is None:
        dof = (2 * F - 3) * (P - 4)
        if dof > 0:
            sigma = float(math.sqrt(float(np.sum(sW[3:] ** 2)) / dof))
            noise_estimated = True
        else:
            rtol = DEFAULT_RTOL
    tol = _Tol(sigma, rtol, dtype)
    rank_W, tau_W = tol.rank(sW, shape=(2 * F, P - 1))
    info = dict(empty)
    info.update(rank_W=rank_W, singular_values_W=jnp.asarray(sW), threshold_W=tau_W)
    common = dict(noise=sigma, noise_estimated=noise_estimated, rtol=rtol, **base)
    ctx = _Ctx(tracks=np.asarray(arr), W=W, Wj=Wj, tol=tol, F=F, P=P, dtype=dtype)
    if rank_W > 3:
        notes.append(
            f"rank W = {rank_W} > 3: the data are not rigid orthographic within the noise level "
            "(perspective distortion, non-rigid motion or underestimated noise); treated as rank 3"
        )
    if rank_W >= 3:
        case, nsol, nrot, sols, extra = _rank3(ctx)
    elif rank_W == 0:
        case, nsol, nrot, sols, extra = "undetermined", math.inf, None, None, {}
        notes.append("W is zero within the noise: the points cannot be told apart from a single point")
    else:
        case, nsol, nrot, sols, extra = _rank_le2(ctx, rank_W)
    notes.extend(extra.pop("notes", []))
    info.update(extra)
    info.update(num_rotation_solutions=nrot, solutions=sols, notes=tuple(notes))
    return UniquenessReport(case=case, num_solutions=nsol, **common, **info)


class _Ctx:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def _solutions(ctx, Rs, Xs, R_alts=None, plane=None, angles=None) -> Solutions:
    """Stack solutions (each R (F,3,3), X (P,3)) with positions and residuals."""
    tracks = ctx.tracks
    means = tracks.mean(axis=1)  # (F, 2)

    def positions(R):
        return -(means[:, 0:1] * R[:, 0] + means[:, 1:2] * R[:, 1] + R[:, 2])

    def resid(X, R):
        pred = np.einsum("fpk,fik->fpi", X[None] - positions(R)[:, None], R[:, :2])  # eq. (1), orthographic
        return float(np.sqrt(np.mean((pred - tracks) ** 2)))

    if R_alts is None:
        R_alts = Rs
    dt = ctx.dtype
    return Solutions(
        rotations=jnp.asarray(np.stack(Rs), dt),
        points=jnp.asarray(np.stack(Xs), dt),
        positions=jnp.asarray(np.stack([positions(R) for R in Rs]), dt),
        residual=jnp.asarray([resid(X, R) for X, R in zip(Xs, Rs, strict=True)], dt),
        rotations_alt=jnp.asarray(np.stack(R_alts), dt),
        residual_alt=jnp.asarray([resid(X, R) for X, R in zip(Xs, R_alts, strict=True)], dt),
        plane=None if plane is None else jnp.asarray(np.stack(plane), dt),
        angles=None if angles is None else jnp.asarray(np.stack(angles), dt),
    )


def _with_mirrors(Rs, Xs, R_alts=None):
    """Interleave each solution with its mirror conjugate (J R J, J s), eq. (2.16)."""
    oR, oX, oA = [], [], []
    for k, (R, X) in enumerate(zip(Rs, Xs, strict=True)):
        A = R if R_alts is None else R_alts[k]
        oR += [R, _J @ R @ _J]
        oX += [X, X @ _J]
        oA += [A, _J @ A @ _J]
    return oR, oX, oA


# ---- section 3: rank W = 3 ------------------------------------------------------------------------------


def _rank3(ctx):
    F = ctx.F
    Lj, V3, sW = _factor3(ctx.Wj)
    s3 = sW[:3]

    def fn_D(W):
        return D_from_factor((W @ V3.T) / s3[None, :] * math.sqrt(2.0 * F / 3.0))

    D = np.asarray(D_from_factor(Lj))
    sD = _svals(D)
    rank_D, tau_D = ctx.tol.rank(sD, fn=fn_D, W=ctx.Wj)
    extra = dict(rank_D=rank_D, singular_values_D=jnp.asarray(sD), threshold_D=tau_D)
    B = np.tile(np.array([1.0, 1.0, 0.0]), F)
    L = np.asarray(Lj)
    _, _, Vt = np.linalg.svd(D)
    k = max(rank_D, 1)
    e_p = Vt[:k].T @ (np.linalg.pinv(D @ Vt[:k].T) @ B)  # least squares within the numerical row space

    def solve(e):
        A = _psd_factor(_P_from_e(e))
        R = _rotations_from_M(L @ A)
        X = _fit_points(R, ctx.W)
        return _gauge_first(R, X)

    if rank_D >= 6:
        R, X = solve(e_p)
        Rs, Xs, _ = _with_mirrors([R], [X])
        return "general", 2, None, _solutions(ctx, Rs, Xs), extra
    es = _family(e_p, Vt[k], _P_from_e) if k < 6 else [e_p]
    Rs, Xs = zip(*[solve(e) for e in es], strict=True)
    extra["notes"] = [
        f"rank D = {rank_D} < 6: a {6 - rank_D}-parameter family of metric matrices fits (only "
        "two distinct views); the listed solutions sample it"
    ]
    return "two_distinct_views", math.inf, None, _solutions(ctx, list(Rs), list(Xs)), extra


# ---- sections 4 and 5: rank W <= 2 ----------------------------------------------------------------------


def _rank_le2(ctx, rank_W):
    F, P, W = ctx.F, ctx.P, ctx.W
    w = W.reshape(2, F, P).transpose(1, 0, 2)  # (F, 2, P)
    sv = np.stack([_svals(wf) for wf in w])  # (F, 2)
    rank_w = []
    for f in range(F):
        r, _ = ctx.tol.rank(sv[f], shape=(2, P - 1))
        rank_w.append(r)
    extra = dict(rank_w=tuple(rank_w))
    if rank_W == 2 and max(rank_w) == 2:
        ref = int(np.argmax(sv[:, 1]))
        extra["reference_frame"] = ref
        return _section4(ctx, w, ref, extra)
    ref = int(np.argmax(sv[:, 0]))
    extra["reference_frame"] = ref
    return _section5(ctx, w, ref, extra)


def _motion_test(ctx, stat_fn, scale):
    value = float(_spectral_norms(np.asarray(stat_fn(ctx.Wj))[None])[0])
    return value, *ctx.tol.zero(value, scale, fn=stat_fn, W=ctx.Wj)


def _section4(ctx, w, ref, extra):
    F, P, W = ctx.F, ctx.P, ctx.W

    def fn_motion(Wx):
        wx = _frames(Wx)
        return (wx - wx[ref][None]).reshape(2 * F, P)

    value, still, tau = _motion_test(ctx, fn_motion, float(np.linalg.norm(w[ref], ord=2)))
    extra.update(motion=value, threshold_motion=tau)

    def fn_orth(Wx):
        A = _A_matrices(Wx, ref)
        return (A @ A.transpose(0, 2, 1) - np.eye(2)[None]).reshape(2 * F, 2)

    A = np.asarray(_A_matrices(ctx.Wj, ref))
    dev = float(_spectral_norms(np.asarray(fn_orth(ctx.Wj))[None])[0])
    orth, tau_o = ctx.tol.zero(dev, 1.0, fn=fn_orth, W=ctx.Wj)
    extra.update(orthonormality=dev, threshold_orthonormality=tau_o)
    if still or orth:
        # Eq. (4.47): R_f = [[A^f, 0], [0, |A^f|]] with A^f the nearest orthonormal matrix; depths free.
        Rs = []
        for f in range(F):
            U, _, Vt = np.linalg.svd(A[f])
            Ao = U @ Vt
            R = np.zeros((3, 3))
            R[:2, :2] = Ao
            R[2, 2] = np.linalg.det(Ao)
            Rs.append(R)
        R = np.stack(Rs)
        X = _fit_points(R, W, basis=np.eye(3)[:, :2])
        R, X = _gauge_first(R, X)
        extra["notes"] = [
            "depths are not determined: adding any depths to the points' third coordinate gives "
            "another solution (the listed one has zero depths)"
        ]
        case = "no_motion" if still else "rotation_about_optical_axis"
        return case, math.inf, 1, _solutions(ctx, [R], [X]), extra
    return _planar(ctx, A, ref, extra)


def _plane_rotations(A, l, ref):
    """Rotations (F,3,3) of eq. (4.27) for plane (l1, l2): b^f with b1 >= 0, and the alternative -b^f."""
    l1, l2 = l
    d = np.array([[1.0, 0.0], [0.0, 1.0], [l1, l2]])
    Rs, Ralt, nb = [], [], 0
    for f in range(A.shape[0]):
        if f == ref:
            Rs.append(np.eye(3))
            Ralt.append(np.eye(3))
            continue
        a1, a2 = A[f][:, 0], A[f][:, 1]
        b1 = math.sqrt(max(1.0 + l1 * l1 - a1 @ a1, 0.0))
        b2 = math.sqrt(max(1.0 + l2 * l2 - a2 @ a2, 0.0))
        b2 *= 1.0 if (l1 * l2 - a1 @ a2) >= 0 else -1.0  # eq. (4.30): sign(b1 b2) = sign(l1 l2 - a1.a2)
        nb = max(nb, abs(b1), abs(b2))
        for sgn, out in ((1.0, Rs), (-1.0, Ralt)):
            c = np.concatenate([A[f], sgn * np.array([[b1, b2]])], axis=0)  # eq. (4.24)
            out.append(_kabsch(c, d))
    return np.stack(Rs), np.stack(Ralt), nb


def _phi_search(Cm, delta):
    """Optimal phi of eqs. (4.40)-(4.45): maximize (sum delta h)^2 / sum h^2 subject to rho^2 > 0.

    A grid over [0, pi) brackets the maximum, then bisection on the sign of the derivative of eq. (4.45)
    locates it to rounding accuracy. Returns ``(phi, rho^2)`` with rho^2 from eq. (4.43).
    """
    al, be, ga = Cm[:, 0:1], Cm[:, 1:2], Cm[:, 2:3]
    dl = delta[:, None]

    def parts(phi):
        s, c = np.sin(phi)[None], np.cos(phi)[None]
        h = al * s * s + be * s * c + ga * c * c  # eq. (4.40)
        dh = (al - ga) * 2.0 * s * c + be * (c * c - s * s)
        num, den = (dl * h).sum(0), np.maximum((h * h).sum(0), 1e-300)
        dnum, dden = (dl * dh).sum(0), 2.0 * (h * dh).sum(0)
        val = np.where(num > 0, num * num / den, -np.inf)  # eq. (4.45), rho^2 > 0 only
        grad = (2.0 * num * dnum * den - num * num * dden) / (den * den)
        return val, grad, num / den

    n = 3600
    grid = np.arange(n) * (np.pi / n)
    val, _, _ = parts(grid)
    i = int(np.argmax(val))
    lo, hi = grid[i] - np.pi / n, grid[i] + np.pi / n
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if parts(np.array([mid]))[1][0] > 0:
            lo = mid
        else:
            hi = mid
    phi = 0.5 * (lo + hi)
    return phi, float(parts(np.array([phi]))[2][0])


def _quadratic_form(a, b, c):
    """Q = [[a, b/2], [b/2, c]] of eq. (4.37) in (sin phi, cos phi), with the sign making trace Q >= 0."""
    Q = np.array([[a, b / 2.0], [b / 2.0, c]])
    return Q if a + c >= 0 else -Q


def _root_separation(a, b, c):
    """Angle between the two zero directions of eq. (4.37) in [0, pi/2]; 0 for double or complex roots."""
    mu = np.linalg.eigvalsh(_quadratic_form(a, b, c))  # mu[1] >= |mu[0]|
    return 2.0 * math.atan2(math.sqrt(max(-mu[0], 0.0)), math.sqrt(max(mu[1], 0.0)))


def _zero_directions(a, b, c):
    """The two unit (sin phi, cos phi) with a s^2 + b s c + c c^2 = 0 (eq. 4.37, not divided by cos^2)."""
    mu, V = np.linalg.eigh(_quadratic_form(a, b, c))
    if mu[0] > 0:
        return []
    x1 = math.sqrt(mu[1]) * V[:, 0] + math.sqrt(-mu[0]) * V[:, 1]
    x2 = math.sqrt(mu[1]) * V[:, 0] - math.sqrt(-mu[0]) * V[:, 1]
    return [x1 / np.linalg.norm(x1), x2 / np.linalg.norm(x2)]


def _disc_from_C(Cm, delta):
    """(a, b, c) of eqs. (4.37)-(4.38) for the two equations spanning the rank-2 system (jittable)."""
    xp = _xp(Cm)
    U, _, _ = xp.linalg.svd(Cm, full_matrices=False)
    E = U[:, :2].T @ xp.concatenate([Cm, delta[:, None]], axis=1)  # two combined equations of form (4.31)
    (ai, bi, gi, di), (aj, bj, gj, dj) = E[0], E[1]
    a, b, c = ai * dj - aj * di, bi * dj - bj * di, gi * dj - gj * di  # eq. (4.38), errata for c
    return a, b, c


def _planar(ctx, A, ref, extra):
    F = ctx.F
    others = np.array([f for f in range(F) if f != ref])

    def fn_C(Wx):
        Ax = _A_matrices(Wx, ref)[others]
        Cx, dx = C_matrix(Ax)
        return Cx

    Cj, dj = C_matrix(A[others])
    Cm, delta = np.asarray(Cj), np.asarray(dj)
    sC = _svals(Cm)
    rank_C, tau_C = ctx.tol.rank(sC, fn=fn_C, W=ctx.Wj)
    extra.update(rank_C=rank_C, singular_values_C=jnp.asarray(sC), threshold_C=tau_C)
    notes = []
    planes = []
    if rank_C >= 3:
        phi, rho2 = _phi_search(Cm, delta)
        if rho2 > 0:
            planes.append(math.sqrt(rho2) * np.array([math.sin(phi), math.cos(phi)]))
        nsol = 2
    elif rank_C == 2:

        def fn_sep(Wx):
            Ax = _A_matrices(Wx, ref)[others]
            return np.array(_root_separation(*_disc_from_C(*C_matrix(Ax))))

        a, b, c = (float(x) for x in _disc_from_C(Cj, dj))
        if a + c < 0:
            a, b, c = -a, -b, -c
        sep = _root_separation(a, b, c)
        double, tau_s = ctx.tol.zero(sep, 1.0, fn=fn_sep, W=ctx.Wj)
        extra.update(discriminant=b * b - 4.0 * a * c, root_separation=sep, threshold_root_separation=tau_s)
        if double:
            # Eq. (4.39) holds within the noise: one direction, located by the optimal phi search (4.40-4.45).
            phi, rho2 = _phi_search(Cm, delta)
            dirs = [np.array([math.sin(phi), math.cos(phi)])]
        else:
            dirs = _zero_directions(a, b, c)
        for x in dirs:
            s, co = x
            h = Cm[:, 0] * s * s + Cm[:, 1] * s * co + Cm[:, 2] * co * co  # eq. (4.40)
            rho2 = float((delta * h).sum() / max((h * h).sum(), 1e-300))  # eq. (4.43)
            if rho2 > 0:
                planes.append(math.sqrt(rho2) * np.array([s, co]))
        if not planes:
            notes.append("eq. (4.37) has no real root with rho^2 > 0; using the optimal phi search")
            phi, rho2 = _phi_search(Cm, delta)
            planes.append(math.sqrt(max(rho2, 0.0)) * np.array([math.sin(phi), math.cos(phi)]))
        nsol = 2 * len(planes)
        if nsol == 2 and not double:
            notes.append("one root of eq. (4.37) gives rho^2 < 0 (no real plane): two real plane solutions")
        if double:
            notes.append("eq. (4.39) holds within the noise (double root of eq. 4.37): two plane solutions")
    else:
        # rank C <= 1: a conic of planes (eq. 4.31 once); sample it.
        if rank_C == 1:
            U, _, _ = np.linalg.svd(Cm, full_matrices=False)
            row = U[:, 0] @ np.concatenate([Cm, delta[:, None]], axis=1)
        else:
            row = np.array([0.0, 0.0, 0.0, 0.0])
        for phi in np.linspace(0.0, np.pi, 8, endpoint=False):
            s, co = math.sin(phi), math.cos(phi)
            h = row[0] * s * s + row[1] * s * co + row[2] * co * co
            rho2 = row[3] / h if abs(h) > 1e-12 else (1.0 if abs(row[3]) < 1e-12 else -1.0)
            if rho2 > 0 and math.isfinite(rho2):
                l = math.sqrt(rho2) * np.array([s, co])
                ok = all(1 + l[i] ** 2 - A[f][:, i] @ A[f][:, i] >= 0.0 for f in range(F) for i in (0, 1))
                if ok:
                    planes.append(l)
            if len(planes) >= 4:
                break
        nsol = math.inf
        notes.append(f"rank C = {rank_C}: infinitely many planes fit; the listed solutions sample them")
    Rs, Xs, Ralts, pl = [], [], [], []
    nb = 0.0
    for l in planes:
        R, Ralt, nbl = _plane_rotations(A, l, ref)
        nb = max(nb, nbl)
        basis = np.array([[1.0, 0.0], [0.0, 1.0], [l[0], l[1]]])
        X = _fit_points(R, ctx.W, basis=basis)
        R, X, Ralt = _gauge_first(R, X, Ralt)
        mR, mX, mA = _with_mirrors([R], [X], [Ralt])
        Rs += mR
        Xs += mX
        Ralts += mA
        pl += [l, -l]
    nrot = 2 if nb > 0 else 1
    extra["notes"] = notes
    sols = _solutions(ctx, Rs, Xs, Ralts, plane=pl) if Rs else None
    return "planar", nsol, nrot, sols, extra


def _line_frames(w, ref, e_fixed=None):
    """Per-frame line directions e_f (F, 2) (top left singular vectors) and Psi (F, P) (eq. 5.3)."""
    U, _, _ = np.linalg.svd(w, full_matrices=False)
    e = U[:, :, 0]  # (F, 2)
    if e_fixed is None:
        x = np.einsum("fi,fip->fp", e, w)
        sign = np.where(x @ x[ref] < 0, -1.0, 1.0)
    else:
        sign = np.where(np.sum(e * e_fixed, -1) < 0, -1.0, 1.0)
    e = e * sign[:, None]
    return e, np.einsum("fi,fip->fp", e, w)


def _collinear_rotations(e, theta):
    """R_f = blockdiag(G_f, 1) R_y(theta_f) with G_f = [e_f, e_f_perp] (rows of R_y: i, j, k)."""
    Rs = []
    for ef, th in zip(e, theta, strict=True):
        G = np.array([[ef[0], -ef[1], 0.0], [ef[1], ef[0], 0.0], [0.0, 0.0, 1.0]])
        c, s = math.cos(th), math.sin(th)
        Ry = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
        Rs.append(G @ Ry)
    return np.stack(Rs)


def _section5(ctx, w, ref, extra):
    F = ctx.F
    ej, Psij = _line_frames(w, ref)
    e, Psi = np.asarray(ej), np.asarray(Psij)

    def fn_Psi(Wx):
        return _line_frames(_frames(Wx), ref, ej)[1]

    sP = _svals(Psi)
    rank_Psi, tau_P = ctx.tol.rank(sP, fn=fn_Psi, W=ctx.Wj)
    extra.update(rank_Psi=rank_Psi, singular_values_Psi=jnp.asarray(sP), threshold_Psi=tau_P)
    xz = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])  # the X-Z plane of the aligned frame

    def finish(theta, basis):
        R = _collinear_rotations(e, theta)
        X = _fit_points(R, ctx.W, basis=basis)
        return _gauge_first(R, X)

    if rank_Psi >= 2:
        U2, s2, Vt2 = np.linalg.svd(Psi, full_matrices=False)
        V2 = Vt2[:2]
        sc = s2[:2]

        def fn_d(Wx):
            return d_matrix((fn_Psi(Wx) @ V2.T) / sc[None, :] * math.sqrt(F / 2.0))

        l = d_matrix(U2[:, :2] * math.sqrt(F / 2.0))
        lf = U2[:, :2] * math.sqrt(F / 2.0)
        sd = _svals(l)
        rank_d, tau_d = ctx.tol.rank(sd, fn=fn_d, W=ctx.Wj)
        extra.update(rank_d=rank_d, singular_values_d=jnp.asarray(sd), threshold_d=tau_d)
        _, _, Vd = np.linalg.svd(l)
        k = max(rank_d, 1)
        ones = np.ones(F)
        e_p = Vd[:k].T @ (np.linalg.pinv(l @ Vd[:k].T) @ ones)

        def solve(ev):
            a = _psd_factor(_p_from_e(ev))
            m = lf @ a  # rows (cos theta, -sin theta) up to the gauge u of eq. (5.13)
            ang = np.arctan2(-m[:, 1], m[:, 0])
            theta = np.angle(np.exp(1j * (ang - ang[0])))
            return theta, finish(theta, xz)

        if rank_d >= 3:
            theta, (R, X) = solve(e_p)
            Rs, Xs, _ = _with_mirrors([R], [X])
            return "collinear", 2, None, _solutions(ctx, Rs, Xs, angles=[theta, -theta]), extra
        es = _family(e_p, Vd[k], _p_from_e) if k < 3 else [e_p]
        outs = [solve(ev) for ev in es]
        extra["notes"] = [
            f"rank d = {rank_d} < 3: only two distinct angles; the motion and shape are not "
            "determined (the listed solutions sample the family)"
        ]
        return (
            "collinear",
            math.inf,
            None,
            _solutions(ctx, [o[1][0] for o in outs], [o[1][1] for o in outs], angles=[o[0] for o in outs]),
            extra,
        )

    def fn_rows(Wx):
        Px = fn_Psi(Wx)
        return Px - Px[ref][None]

    value, same, tau = _motion_test(ctx, fn_rows, float(np.linalg.norm(Psi[ref])))
    extra.update(motion=value, threshold_motion=tau)
    if rank_Psi == 0:
        return "undetermined", math.inf, None, None, extra
    if same:
        theta = np.zeros(F)
        R, X = finish(theta, xz[:, :1])
        extra["notes"] = [
            "the rows of Psi are identical: zero motion if the points are not collinear in space; "
            "the depths are not determined (listed with zero depths)"
        ]
        return "no_motion", math.inf, None, _solutions(ctx, [R], [X], angles=[theta]), extra
    # Columns of Psi proportional (points on a line in the X-Z plane): Psi = c alpha^T.
    U1, s1, Vt1 = np.linalg.svd(Psi, full_matrices=False)
    c = U1[:, 0] * s1[0]
    cref = int(np.argmax(np.abs(c)))
    sgn = 1.0 if c[cref] > 0 else -1.0
    theta = np.arccos(np.clip(c * sgn / abs(c[cref]), -1.0, 1.0))
    theta = theta - theta[0]
    R, X = finish(theta, None)
    extra["notes"] = [
        "Psi has rank 1 with rows that differ: the points lie on a line and the motion is not "
        "determined (one representative listed)"
    ]
    return "undetermined", math.inf, None, _solutions(ctx, [R], [X], angles=[theta]), extra
