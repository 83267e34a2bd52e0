"""Bundle adjustment at real scale: observation lists, camera models, BAL (issue 15).

* :class:`BundleProblem`: observations ``(N, 2)``, ``camera_index``, ``point_index``, cameras
  (rotations, translations), intrinsics per camera or shared, points; built from ``sj.io.Tracks``
  (:func:`problem_from_tracks`), a reconstruction plus tracks (:func:`problem_from_reconstruction`) or a
  BAL file (``sj.io.load_bal``).
* :func:`bundle_adjust`: Schur-complement Levenberg-Marquardt on optimistix, camera models from
  :mod:`sfm_jax.camera_models`, each intrinsic free or fixed, shared or per camera, robust losses,
  implicit gradients through the optimum.
* :func:`analyze`: the once-per-problem host preparation.
* :func:`refine_sparse`: ``sj.refine``'s problem (normalized tracks, mask, init) on this engine.
* :func:`intrinsics_covariance` / :func:`estimate_focal`: first-order uncertainty of the intrinsics and
  the CLI's shared-focal-length estimate.

See docs/bundle_adjustment.md.
"""

from ._calibrate import FocalEstimate as FocalEstimate
from ._calibrate import estimate_focal as estimate_focal
from ._covariance import IntrinsicsCovariance as IntrinsicsCovariance
from ._covariance import intrinsics_covariance as intrinsics_covariance
from ._dense import refine_sparse as refine_sparse
from ._problem import BundleProblem as BundleProblem
from ._problem import cost as cost
from ._problem import count_behind as count_behind
from ._problem import make_problem as make_problem
from ._problem import problem_from_reconstruction as problem_from_reconstruction
from ._problem import problem_from_tracks as problem_from_tracks
from ._problem import reprojection_errors as reprojection_errors
from ._solve import BundleResult as BundleResult
from ._solve import BundleStats as BundleStats
from ._solve import analyze as analyze
from ._solve import bundle_adjust as bundle_adjust
from ._synthetic import synthetic_sequence as synthetic_sequence
