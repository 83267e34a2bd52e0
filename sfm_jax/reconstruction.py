"""The :class:`Reconstruction` result shared by factorization and refinement."""

from __future__ import annotations

import equinox as eqx
import jax

from ._checks import Model
from ._results import RESULTS
from .solve import AbstractStats, SolverStats

__all__ = ["Reconstruction", "SolverStats"]


class Reconstruction(eqx.Module):
    """Shape and motion recovered from tracks (Poelman & Kanade 1997), in the package conventions.

    The gauge: world origin at the points' centroid, world axes aligned with the first frame's camera
    axes (``rotations[0] = I``). Factorization fixes the scale by ``|m_1| = 1`` (eqs. 32, 58), i.e.
    the first frame's depth z_1 = 1 for the scaled-orthographic and paraperspective models; refinement
    rescales so that the first frame's depth is 1 (section 5.2).

    Every field is an array (batched under ``jax.vmap``) except :attr:`model`, which is static.
    """

    rotations: jax.Array
    """``(F, 3, 3)`` camera rotations; rows are i_f, j_f, k_f in world coordinates."""
    positions: jax.Array
    """``(F, 3)`` focal points t_f in world coordinates, from eqs. (19), (20) / (52), (53).

    For ``model="orthographic"`` the component along k_f is not determined by the data (orthography has no
    depth): it is set to give depth z_f = -t_f . k_f = 1, the value at which orthographic projection
    coincides with scaled orthographic projection in normalized units."""
    points: jax.Array
    """``(P, 3)`` world points s_p (the columns of the shape matrix S), centroid at the origin."""
    depths: jax.Array
    """``(F,)`` depth of the centroid in each frame, z_f = -t_f . k_f (eqs. 19, 29, 42, 55); ones for
    orthographic (not determined)."""
    M: jax.Array
    """``(2F, 3)`` metric motion matrix, rows m_1..m_F then n_1..n_F (eqs. 6, 22); for refined
    reconstructions, the paraperspective linearisation of the refined cameras."""
    T: jax.Array
    """``(2F,)`` translation vector of eq. (6) / (22): x_1..x_F then y_1..y_F (registration, eq. 25)."""
    singular_values: jax.Array
    """``(min(2F, P),)`` singular values of the registered measurement matrix W*, descending."""
    Q: jax.Array
    """``(3, 3)`` the symmetric metric matrix Q = A A^T solved from the metric constraints (after the
    nearest positive semi-definite correction when it was needed), with M = M̂ A; factorization rescales
    it with the gauge z_1 = 1 (Q -> Q / z_1^2), so that M = M̂ A holds for the returned :attr:`M`."""
    result: RESULTS
    """Outcome: ``RESULTS.successful``, or why the reconstruction should not be trusted."""
    model: Model = eqx.field(static=True, default="paraperspective")
    """The projection model: ``"orthographic"``, ``"scaled_orthographic"``, ``"paraperspective"`` or
    ``"perspective"`` (after refinement)."""
    mirror: Reconstruction | None = None
    """The mirror-conjugate solution (Hu & Ahuja 1994 eq. 2.11, A -> AJ) with ``mirror=None``, or None.
    It explains affine data exactly as well; the pair is ordered so that ``self`` explains the tracks
    better under full perspective (the tie is broken at close range; far away the pair is a genuine
    ambiguity)."""
    stats: AbstractStats | None = None
    """Solver statistics: a :class:`sfm_jax.SolverStats` on results of ``refine``, else None."""

    def summary(self) -> str:
        """A few lines: model, sizes, result, depths (first frame's = 1), mirror, refinement statistics."""
        import numpy as np

        from ._format import batch_prefix, num, result_name

        pts = np.asarray(self.points)
        F, P = np.asarray(self.rotations).shape[-3], pts.shape[-2]
        depths = np.asarray(self.depths, dtype=np.float64)
        extent = np.sqrt(np.mean(np.sum(pts**2, axis=-1), axis=-1))
        lines = [
            batch_prefix(extent)
            + f"{self.model}, {F} frames x {P} points, result {result_name(self.result)}",
            f"  depths {num(np.min(depths, axis=-1))} .. {num(np.max(depths, axis=-1))}, points RMS radius "
            f"{num(extent)} (scene units: the first frame's depth is 1"
            + (", orthographic: scale of the data)" if self.model == "orthographic" else ")"),
        ]
        sv = np.asarray(self.singular_values, dtype=np.float64)
        if sv.shape[-1] >= 3:
            ratio = sv[..., 2] / np.where(sv[..., 0] > 0, sv[..., 0], 1.0)
            lines.append(f"  sigma_3 / sigma_1 of W* = {num(ratio)}")
        lines.append("  mirror solution: " + ("none" if self.mirror is None else "on .mirror"))
        if self.stats is not None:
            lines.append(f"  refinement: {self.stats.summary()}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        from ._format import module_repr

        return module_repr(self, self.summary)
