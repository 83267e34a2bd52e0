"""The statistics of one solve by the Levenberg-Marquardt engine: :class:`SolverStats`.

``sj.refine`` puts them on ``Reconstruction.stats``, ``sj.bundle_adjust`` on ``BundleResult.stats``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np

from .._results import RESULTS

__all__ = ["AbstractStats", "SolverStats"]


class AbstractStats(eqx.Module):
    """Base class of the statistics a solver attaches to its result (``Reconstruction.stats``)."""

    def summary(self) -> str:
        """One line for :meth:`Reconstruction.summary`."""
        return type(self).__name__


class SolverStats(AbstractStats):
    """Statistics of one :func:`sfm_jax.refine` or :func:`sfm_jax.bundle_adjust` call.

    Costs are ``0.5 sum_i rho(|e_i|^2)`` over the observations (Ceres' and BAL's convention; eq. (43) of
    Poelman & Kanade 1997 is twice this), ``rho(s) = s`` for the squared loss, in the observations' units
    squared (normalized image units for ``refine``, pixels for the pixel camera models).
    """

    initial_cost: jax.Array
    """Cost at the start."""
    final_cost: jax.Array
    """Cost at the returned solution (differentiable through the optimum)."""
    initial_rms: jax.Array
    """RMS reprojection error per image coordinate (observed entries, no robust loss) at the start."""
    rms: jax.Array
    """RMS reprojection error per image coordinate at the returned solution."""
    num_steps: jax.Array
    """Iterations taken: LM steps (accepted + rejected), or sweeps for ``refine(method="alternating")``."""
    num_accepted: jax.Array
    """Accepted LM steps (or sweeps that lowered the cost)."""
    num_rejected: jax.Array
    """Rejected LM steps (or sweeps that did not lower the cost)."""
    cg_iterations: jax.Array
    """Conjugate-gradient iterations summed over all steps (0 for the direct solver)."""
    num_observations: jax.Array
    """Observations that entered the cost."""
    num_behind_initial: jax.Array
    """Observations whose point is at or behind its camera (``Z <= 0``) at the start."""
    num_behind: jax.Array
    """The same at the end."""
    result: RESULTS
    """The solver's outcome (also on the result's ``result``)."""
    init_result: RESULTS | None = None
    """``refine``: ``init.result``, the code refinement started from (e.g. ``not_positive_definite`` after
    a corrected Q): compare with :attr:`result` to see whether refinement recovered. None otherwise."""
    method: str = eqx.field(static=True, default="joint")
    """``"joint"`` (the Levenberg-Marquardt engine) or ``"alternating"`` (``refine`` only)."""
    linear_solver: str = eqx.field(static=True, default="cholesky")
    """The reduced camera solver: ``"cholesky"`` or ``"pcg"`` (``"none"`` for ``alternating``)."""
    layout: str = eqx.field(static=True, default="dense")
    """How the observations were stored: ``"dense"`` (``(F, P)`` grids, :class:`GridSystem`) or
    ``"sparse"`` (observation lists, :class:`ListSystem`)."""
    time_analyze: float = eqx.field(static=True, default=0.0)
    """``bundle_adjust``: seconds of host-side preparation (``analyze``), 0 when a layout was passed."""
    time_solve: float = eqx.field(static=True, default=0.0)
    """``bundle_adjust``: seconds of the jitted solve (compilation included on a first call)."""
    time_total: float = eqx.field(static=True, default=0.0)
    """``bundle_adjust``: seconds of the whole call."""

    def summary(self, focal: float | None = None) -> str:  # pyright: ignore[reportIncompatibleMethodOverride]
        """One line: RMS error before and after, steps, observations, result (and whether it recovered).

        Args:
            focal: the focal length in pixels of normalized observations; when given, RMS errors are also
                shown in pixels.
        """
        from .._format import batch_prefix, num, result_name

        def rms(x):
            text = f"{num(x)}"
            if focal is not None:
                text += f" ({num(np.asarray(x) * focal)} px)"
            return text

        solver = self.method + ("" if self.method != "joint" else f"/{self.linear_solver}")
        if self.layout != "dense":
            solver += f" ({self.layout} layout)"
        line = batch_prefix(self.rms) + (
            f"{solver}: RMS reprojection error {rms(self.initial_rms)} -> {rms(self.rms)} (observation "
            f"units per coordinate), {num(self.num_steps, '.0f')} steps ({num(self.num_accepted, '.0f')} "
            f"accepted), {num(self.num_observations, '.0f')} observations, result {result_name(self.result)}"
        )
        if self.init_result is not None:
            start = result_name(self.init_result)
            if start != "successful":
                done = result_name(self.result)
                line += f" (started from {start}: {'recovered' if done == 'successful' else 'not recovered'})"
        return line

    def __repr__(self) -> str:
        from .._format import module_repr

        return module_repr(self, self.summary)
