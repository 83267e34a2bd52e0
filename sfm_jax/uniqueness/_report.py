"""The result of the analysis: the case, the ranks read, and the solutions (:class:`UniquenessReport`)."""

from __future__ import annotations

import math
from typing import Literal, get_args

import equinox as eqx
import jax
import numpy as np

__all__ = ["CASES", "Solutions", "UniquenessReport"]

Case = Literal[
    "general",
    "two_distinct_views",
    "rotation_about_optical_axis",
    "planar",
    "collinear",
    "no_motion",
    "undetermined",
    "insufficient_data",
]
"""The cases of Hu & Ahuja 1994 that :func:`sfm_jax.uniqueness.analyze` tells apart."""
CASES: tuple[Case, ...] = get_args(Case)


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

    case: Case = eqx.field(static=True)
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
