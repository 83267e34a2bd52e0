"""The tuning knobs of the Levenberg-Marquardt engine, shared by ``refine`` and ``bundle_adjust``."""

from __future__ import annotations

from typing import Literal, get_args

import equinox as eqx

__all__ = [
    "LMOptions",
    "LinearSolver",
    "Preconditioner",
    "Precision",
    "Behind",
    "AUTO_CHOLESKY_MAX_UNKNOWNS",
    "AUTO_MAX_PAIR_BYTES",
    "AUTO_PCG_PAIRS_PER_OBSERVATION",
    "AUTO_FLOAT32_MIN_OBSERVATIONS",
    "auto_linear_solver",
]

LinearSolver = Literal["auto", "cholesky", "pcg"]
Preconditioner = Literal["auto", "schur_jacobi", "jacobi"]
Precision = Literal["auto", "float64", "float32"]
#: What the cost does with an observation behind its camera: ``"drop"`` it or ``"keep"`` its residual.
Behind = Literal["drop", "keep"]

#: ``linear_solver="auto"`` forms the reduced camera system and factors it when it has at most this many
#: unknowns and its camera-pair blocks fit in :data:`AUTO_MAX_PAIR_BYTES`; PCG with implicit products
#: beyond (benchmarks/bundle.py, benchmarks/refine.py).
AUTO_CHOLESKY_MAX_UNKNOWNS = 2000
AUTO_MAX_PAIR_BYTES = 1 << 30

#: On observation lists (``bundle_adjust``), ``linear_solver="auto"`` also takes PCG when the camera-pair
#: products of the formed system outnumber the observations by more than this factor: forming the system
#: costs in proportion to the pairs, a PCG step in proportion to the observations times its iterations
#: (10 to 20 per step on the BAL benchmarks), so long tracks (the shrink-1800 subsample: 4.4 pairs per
#: observation) favour PCG and short ones (problem-49: 2.9, templeRing: 3.5) the direct solve.
AUTO_PCG_PAIRS_PER_OBSERVATION = 4.0

#: On observation lists, the ``"auto"`` precisions are float32 under PCG only from this many observations:
#: the float32 products save memory traffic, which a smaller problem, held in the CPU's caches, does not
#: pay; below it the solve stays in the problem's dtype (and is not phased).
AUTO_FLOAT32_MIN_OBSERVATIONS = 20_000


def auto_linear_solver(
    num_unknowns: int, num_pairs: int, block: int, num_observations: int | None = None
) -> Literal["cholesky", "pcg"]:
    """The rule of ``linear_solver="auto"``: Cholesky for a small reduced system, PCG beyond.

    Args:
        num_unknowns: unknowns of the reduced system (cameras' and shared blocks').
        num_pairs: camera-pair products that forming it takes (same-point observation pairs; ``P F^2 / 2``
            on a grid).
        block: the camera block size (6 + free per-camera intrinsics).
        num_observations: on observation lists, their number ``N``: PCG also where ``num_pairs`` exceeds
            :data:`AUTO_PCG_PAIRS_PER_OBSERVATION` times ``N``. None (grids, ``refine``): the size rule
            only.
    """
    small = num_unknowns <= AUTO_CHOLESKY_MAX_UNKNOWNS
    if num_observations is not None and num_pairs > AUTO_PCG_PAIRS_PER_OBSERVATION * num_observations:
        return "pcg"
    return "cholesky" if small and num_pairs * block * block * 8 <= AUTO_MAX_PAIR_BYTES else "pcg"


class LMOptions(eqx.Module):
    """Tuning of the Levenberg-Marquardt engine (``refine(options=...)``, ``bundle_adjust(options=...)``).

    The defaults are the fastest settings that reach the float64 optimum on the benchmarks
    (benchmarks/bundle.py, benchmarks/refine.py; tests/test_bundle.py checks Ceres' optimum).
    """

    rtol: float = 1e-6
    """Relative cost decrease of an accepted step that ends the solve (Ceres' ``function_tolerance``)."""
    atol: float = 1e-10
    """Largest gradient component that ends the solve (``gradient_tolerance``)."""
    xtol: float = 1e-8
    """Relative step size that ends the solve (``parameter_tolerance``)."""
    linear_solver: LinearSolver = "auto"
    """The reduced camera system's solver: ``"cholesky"`` (formed and factored), ``"pcg"`` (conjugate
    gradients with implicit products) or ``"auto"`` (:func:`auto_linear_solver`: Cholesky for a small
    reduced system, PCG for a large one, and on observation lists also for long tracks, whose camera-pair
    products outnumber the observations by more than :data:`AUTO_PCG_PAIRS_PER_OBSERVATION`)."""
    preconditioner: Preconditioner = "auto"
    """PCG's block-Jacobi preconditioner: ``"schur_jacobi"`` (the diagonal camera blocks of the reduced
    system, Ceres' SCHUR_JACOBI: one more pass over the observations per step, fewer iterations),
    ``"jacobi"`` (the damped camera blocks, Ceres' JACOBI for ITERATIVE_SCHUR, free to build) or
    ``"auto"``: ``"jacobi"`` on ``(F, P)`` grids, where the extra pass costs more than the iterations it
    saves (``refine`` 500 x 2000, benchmarks/experiments/engine_ab.py), and ``"schur_jacobi"`` on
    observation lists (:meth:`preconditioner_for`)."""
    cg_rtol: float = 0.1
    """PCG's forcing term (Ceres' ``eta``): CG stops when the relative decrease of the quadratic model in
    one iteration, times the iteration count, is below it (Nash and Sofer's test)."""
    cg_max_iter: int = 100
    """PCG's iteration limit per LM step."""
    schur_precision: Precision = "auto"
    """Observation lists only: the dtype of the per-observation products of the Schur complement (PCG's
    ``W V^-1 W^T x``, or the Cholesky path's off-diagonal camera-pair blocks). The camera blocks, the
    diagonal blocks, the CG recurrences, the factorisation, the step, the costs and the gain ratio stay in
    the problem's dtype: the LM step only needs to be a good descent direction. ``"auto"``: float32 under
    PCG (on observation lists from :data:`AUTO_FLOAT32_MIN_OBSERVATIONS` observations), float64 under
    Cholesky (:meth:`precisions`)."""
    jacobian_precision: Precision = "auto"
    """The dtype in which the per-observation Jacobian blocks are evaluated (the linearisation is bound by
    memory traffic). The residuals, the costs, the gain ratio and every sum of the blocks' products stay in
    the problem's dtype; only ever lowers the precision. ``"auto"``: float64 under Cholesky; float32 under
    PCG (on observation lists from :data:`AUTO_FLOAT32_MIN_OBSERVATIONS` observations, and only until
    the termination test first passes: the solve then goes on with blocks in the problem's dtype until
    the test passes again, and so ends at that dtype's optimum, :meth:`phased`). An explicit
    ``"float32"`` holds throughout."""

    def preconditioner_for(self, layout: Literal["grid", "list"]) -> Literal["schur_jacobi", "jacobi"]:
        """The preconditioner on a grid or a list system (``"auto"`` resolved)."""
        if self.preconditioner != "auto":
            return self.preconditioner
        return "jacobi" if layout == "grid" else "schur_jacobi"

    def precisions(
        self,
        linear_solver: str,
        dtype,
        layout: Literal["grid", "list"] = "grid",
        num_observations: int | None = None,
    ) -> tuple[str | None, str | None]:
        """``(schur, jacobian)`` dtypes for a problem in ``dtype`` solved by ``linear_solver``.

        None where it is the problem's own dtype (a precision only ever lowers it). ``"auto"``: float32
        under PCG (on observation lists the float32 Jacobian blocks then end in a float64 phase,
        :meth:`phased`; on lists of fewer than :data:`AUTO_FLOAT32_MIN_OBSERVATIONS` observations,
        ``num_observations``, the problem's dtype), float64 under Cholesky, whose float32 camera-pair
        products or Jacobian blocks stop the solve above the float64 optimum (benchmarks/bundle.py,
        benchmarks/refine.py).
        """
        import numpy as np

        small = (
            layout == "list"
            and num_observations is not None
            and num_observations < AUTO_FLOAT32_MIN_OBSERVATIONS
        )
        out = []
        for p in (self.schur_precision, self.jacobian_precision):
            if p == "auto":
                p = "float32" if linear_solver == "pcg" and not small else "float64"
            out.append(str(p) if np.dtype(p).itemsize < np.dtype(dtype).itemsize else None)
        return out[0], out[1]

    def phased(
        self,
        linear_solver: str,
        dtype,
        layout: Literal["grid", "list"] = "grid",
        num_observations: int | None = None,
    ) -> bool:
        """Whether the Jacobian blocks are in :meth:`precisions`' dtype only until the tests first pass.

        A phased solve evaluates them in that lower precision until the termination test passes, and then
        in ``dtype`` until it passes again.

        True for ``jacobian_precision="auto"`` on observation lists when that precision is lower than
        ``dtype``: the float32 steps do most of the descent at float32's cost, and the float64 steps end
        at the float64 optimum, which float32 Jacobian blocks alone stop short of (the rounding of the
        gradient ``J^T r`` is then larger than the gradient; benchmarks/bundle.py).
        """
        jacobian = self.precisions(linear_solver, dtype, layout, num_observations)[1]
        return self.jacobian_precision == "auto" and layout == "list" and jacobian is not None

    def check(self, fn: str) -> None:
        """Raise ``ValueError`` naming ``fn(options=...)`` for an option outside its ``Literal``."""
        from .._checks import check_option

        for name, kind in (
            ("linear_solver", LinearSolver),
            ("preconditioner", Preconditioner),
            ("schur_precision", Precision),
            ("jacobian_precision", Precision),
        ):
            check_option(fn, f"options.{name}", getattr(self, name), get_args(kind))
