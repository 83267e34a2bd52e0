"""sfm_jax: differentiable structure from motion in JAX.

Flat API: ``import sfm_jax as sj`` then ``sj.factorize``, ``sj.refine`` (the function
:func:`sfm_jax.refinement.refine`), ``sj.reject_outliers``, ``sj.project``,
``sj.measurement_matrix``, ``sj.normalize_tracks``; topic modules ``sj.synthetic``, ``sj.metrics``,
``sj.uniqueness``, ``sj.flow``, ``sj.sensitivity``, ``sj.studies``, ``sj.plotting``, ``sj.io``,
``sj.runtime`` (opt-in process settings: compilation cache, BLAS threads).
"""

from importlib.metadata import PackageNotFoundError as _PackageNotFoundError
from importlib.metadata import version as _version

from . import bundle as bundle
from . import calibration as calibration
from . import camera_models as camera_models
from . import cli as cli
from . import data as data
from . import factorization as factorization
from . import flow as flow
from . import gauge as gauge
from . import images_to_cameras as images_to_cameras
from . import io as io
from . import lowrank as lowrank
from . import metric as metric
from . import metrics as metrics
from . import pipeline as pipeline
from . import plotting as plotting  # matplotlib is imported when a figure is first drawn

# The deprecated module sfm_jax.refine is imported first (binding the package attribute to it); the
# attribute is rebound to the function below, and a later `import sfm_jax.refine` finds the module in
# sys.modules and leaves the attribute alone.
from . import refine as _refine_module  # noqa: F401, I001
from . import rotations as rotations
from . import runtime as runtime
from . import sensitivity as sensitivity
from . import studies as studies
from . import synthetic as synthetic
from . import tracking as tracking
from . import uniqueness as uniqueness
from ._results import RESULTS as RESULTS
from ._results import result_from_code as result_from_code
from ._results import result_from_name as result_from_name
from ._results import result_name as result_name
from .bundle import bundle_adjust as bundle_adjust
from .camera import denormalize_tracks as denormalize_tracks
from .camera import measurement_matrix as measurement_matrix
from .camera import normalize_tracks as normalize_tracks
from .camera import project as project
from .camera import tracks_from_measurement_matrix as tracks_from_measurement_matrix
from .factorization import factorize as factorize
from .images_to_cameras import ImageReconstruction as ImageReconstruction
from .images_to_cameras import reconstruct_images as reconstruct_images
from .outliers import OutlierRejection as OutlierRejection
from .outliers import reject_outliers as reject_outliers
from .pipeline import RobustReconstruction as RobustReconstruction
from .pipeline import reconstruct_robust as reconstruct_robust
from .reconstruction import Reconstruction as Reconstruction
from .reconstruction import SolverStats as SolverStats
from .refinement import RefineStats as RefineStats
from .refinement import refine as refine

try:
    __version__ = _version("sfm-jax")
except _PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
