"""Bundle adjustment at real scale: observation lists, camera models, BAL (issue 15).

* :class:`BundleProblem`: observations ``(N, 2)``, ``camera_index``, ``point_index``, cameras
  (rotations, translations), intrinsics per camera or shared, points; built from ``sj.io.Tracks``
  (:func:`problem_from_tracks`), a reconstruction plus tracks (:func:`problem_from_reconstruction`) or a
  BAL file (``sj.io.load_bal``).
* :func:`bundle_adjust`: Schur-complement Levenberg-Marquardt on optimistix, camera models from
  :mod:`sfm_jax.intrinsics`, each intrinsic free or fixed, shared or per camera, robust losses,
  implicit gradients through the optimum.
* :func:`analyze`: the once-per-problem host preparation.
* :func:`intrinsics_covariance`: first-order uncertainty of the intrinsics.
* :func:`camera_covariance`: first-order uncertainty of the camera centres and orientations, gauge fixed.

``sj.refine(..., layout="sparse")`` runs on this engine (``sfm_jax/_refine/_sparse.py``), and
``sj.calibration.estimate_focal`` (the CLI's shared-focal-length estimate) is a pipeline over it: both sit
above this package, so their old names here (``refine_sparse``, ``estimate_focal``, ``FocalEstimate``) are
deprecated aliases, resolved on use.

See docs/bundle_adjustment.md.
"""

from ._covariance import CameraCovariance as CameraCovariance
from ._covariance import IntrinsicsCovariance as IntrinsicsCovariance
from ._covariance import camera_covariance as camera_covariance
from ._covariance import intrinsics_covariance as intrinsics_covariance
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

__all__ = [
    "IntrinsicsCovariance",
    "intrinsics_covariance",
    "BundleProblem",
    "cost",
    "count_behind",
    "make_problem",
    "problem_from_reconstruction",
    "problem_from_tracks",
    "reprojection_errors",
    "BundleResult",
    "BundleStats",
    "analyze",
    "bundle_adjust",
    "synthetic_sequence",
]

_MOVED = {
    "refine_sparse": ("sfm_jax.refinement", "sj.refine(..., layout='sparse')"),
    "estimate_focal": ("sfm_jax.calibration", "sj.calibration.estimate_focal"),
    "FocalEstimate": ("sfm_jax.calibration", "sj.calibration.FocalEstimate"),
}


def __getattr__(name: str):
    """The deprecated names of code that moved above this layer (imported on use, with a warning)."""
    if name not in _MOVED:
        raise AttributeError(f"module 'sfm_jax.bundle' has no attribute {name!r}")
    import importlib
    import warnings

    module, instead = _MOVED[name]
    warnings.warn(f"`sj.bundle.{name}` is deprecated: use `{instead}`", DeprecationWarning, stacklevel=2)
    return getattr(importlib.import_module(module), name)
