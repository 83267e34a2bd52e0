"""Bundle adjustment at real scale: observation lists, camera models, BAL.

* :class:`BundleProblem`: observations ``(N, 2)``, ``camera_index``, ``point_index``, cameras
  (rotations, translations), intrinsics per camera or shared, points; built from ``sj.io.Tracks``
  (:func:`problem_from_tracks`), a reconstruction plus tracks (:func:`problem_from_reconstruction`) or a
  BAL file (``sj.io.load_bal``).
* :func:`bundle_adjust`: the Levenberg-Marquardt engine of :mod:`sfm_jax.solve` over the observation
  lists, camera models from :mod:`sfm_jax.intrinsics`, each intrinsic free or fixed, shared or per
  camera, robust losses, implicit gradients through the optimum.
* :func:`analyze`: the once-per-problem host preparation.
* :func:`intrinsics_covariance`: first-order uncertainty of the intrinsics.
* :func:`camera_covariance`: first-order uncertainty of the camera centres and orientations, gauge fixed.

See docs/bundle_adjustment.md.
"""

from ._adjust import BundleResult as BundleResult
from ._adjust import bundle_adjust as bundle_adjust
from ._covariance import CameraCovariance as CameraCovariance
from ._covariance import IntrinsicsCovariance as IntrinsicsCovariance
from ._covariance import camera_covariance as camera_covariance
from ._covariance import intrinsics_covariance as intrinsics_covariance
from ._layout import analyze as analyze
from ._problem import BundleProblem as BundleProblem
from ._problem import cost as cost
from ._problem import count_behind as count_behind
from ._problem import make_problem as make_problem
from ._problem import problem_from_reconstruction as problem_from_reconstruction
from ._problem import problem_from_tracks as problem_from_tracks
from ._problem import reprojection_errors as reprojection_errors
from ._synthetic import synthetic_sequence as synthetic_sequence

__all__ = [
    "BundleProblem",
    "CameraCovariance",
    "BundleResult",
    "IntrinsicsCovariance",
    "analyze",
    "bundle_adjust",
    "camera_covariance",
    "cost",
    "count_behind",
    "intrinsics_covariance",
    "make_problem",
    "problem_from_reconstruction",
    "problem_from_tracks",
    "reprojection_errors",
    "synthetic_sequence",
]
