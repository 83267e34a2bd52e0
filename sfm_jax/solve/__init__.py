"""The Levenberg-Marquardt engine of ``sj.refine`` and ``sj.bundle_adjust`` (Ceres' rules on optimistix).

One driver, :class:`LevenbergMarquardt` (an ``optimistix.AbstractLeastSquaresSolver``), over a small
protocol, :class:`AbstractSystem`: linearise, solve the damped system by the Schur complement of the
points, apply the step, evaluate the half cost ``0.5 sum rho`` (Ceres' and BAL's convention). Two
backends:

* :class:`GridSystem`: observations on ``(F, P)`` grids (the perspective problem of Poelman & Kanade 1997
  eq. 43, unit focal length), factored per-observation Jacobians, ``O(F P)`` per pass; ``sj.refine``'s
  dense layout (fastest when most entries are observed).
* :class:`ListSystem`: observation lists in an index :class:`Layout` (:func:`observation_layout`, built
  once on the host), any camera model, ``O(N)`` per pass; ``sj.bundle_adjust`` and ``sj.refine``'s sparse
  layout.

Both solve the reduced camera system by Cholesky or by :func:`conjugate_gradients` (Nash and Sofer's
stopping test). :class:`LMOptions` holds the engine's tuning, :class:`SolverStats` the statistics of a
solve; :mod:`robust losses <._losses>` rescale residuals, and :class:`ImplicitAdjoint` differentiates
through the optimum.
"""

from ._adjoint import DENSE_ADJOINT_MAX as DENSE_ADJOINT_MAX
from ._adjoint import ImplicitAdjoint as ImplicitAdjoint
from ._adjoint import default_adjoint as default_adjoint
from ._cg import conjugate_gradients as conjugate_gradients
from ._grid_problem import Problem as GridProblem
from ._grid_system import GridSystem as GridSystem
from ._levenberg_marquardt import AbstractSystem as AbstractSystem
from ._levenberg_marquardt import LevenbergMarquardt as LevenbergMarquardt
from ._levenberg_marquardt import LMState as LMState
from ._levenberg_marquardt import Solution as Solution
from ._levenberg_marquardt import least_squares as least_squares
from ._list_linearize import Spec as Spec
from ._list_system import ListArgs as ListArgs
from ._list_system import ListSystem as ListSystem
from ._losses import LOSSES as LOSSES
from ._losses import Loss as Loss
from ._observation_layout import Layout as Layout
from ._observation_layout import num_pairs as num_pairs
from ._observation_layout import observation_layout as observation_layout
from ._options import AUTO_CHOLESKY_MAX_UNKNOWNS as AUTO_CHOLESKY_MAX_UNKNOWNS
from ._options import AUTO_FLOAT32_MIN_OBSERVATIONS as AUTO_FLOAT32_MIN_OBSERVATIONS
from ._options import AUTO_MAX_PAIR_BYTES as AUTO_MAX_PAIR_BYTES
from ._options import AUTO_PCG_PAIRS_PER_OBSERVATION as AUTO_PCG_PAIRS_PER_OBSERVATION
from ._options import Behind as Behind
from ._options import LinearSolver as LinearSolver
from ._options import LMOptions as LMOptions
from ._options import Precision as Precision
from ._options import Preconditioner as Preconditioner
from ._options import auto_linear_solver as auto_linear_solver
from ._stats import AbstractStats as AbstractStats
from ._stats import SolverStats as SolverStats

__all__ = [
    "AbstractStats",
    "AbstractSystem",
    "AUTO_CHOLESKY_MAX_UNKNOWNS",
    "AUTO_MAX_PAIR_BYTES",
    "AUTO_PCG_PAIRS_PER_OBSERVATION",
    "AUTO_FLOAT32_MIN_OBSERVATIONS",
    "DENSE_ADJOINT_MAX",
    "GridProblem",
    "GridSystem",
    "ImplicitAdjoint",
    "Layout",
    "LevenbergMarquardt",
    "LinearSolver",
    "ListArgs",
    "ListSystem",
    "LMOptions",
    "LMState",
    "LOSSES",
    "Loss",
    "Precision",
    "Behind",
    "Preconditioner",
    "Solution",
    "SolverStats",
    "Spec",
    "auto_linear_solver",
    "conjugate_gradients",
    "default_adjoint",
    "least_squares",
    "num_pairs",
    "observation_layout",
]
