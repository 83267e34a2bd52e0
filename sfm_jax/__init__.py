"""sfm_jax: differentiable structure from motion in JAX.

Flat API: ``import sfm_jax as sj`` then ``sj.factorize``, ``sj.refine``, ``sj.bundle_adjust`` (with
their shared engine options ``sj.LMOptions``), ``sj.reject_outliers, ``sj.project``,
``sj.measurement_matrix``, ``sj.normalize_tracks``; topic modules ``sj.synthetic``, ``sj.metrics``,
``sj.uniqueness``, ``sj.flow``, ``sj.sensitivity``, ``sj.studies``, ``sj.plotting``, ``sj.io``,
``sj.runtime`` (opt-in process settings: compilation cache, BLAS threads), ``sj.solve`` (the
Levenberg-Marquardt engine).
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
from . import io as io
from . import lowrank as lowrank
from . import metric as metric
from . import metrics as metrics
from . import pipeline as pipeline
from . import plotting as plotting  # matplotlib is imported when a figure is first drawn
from . import rotations as rotations
from . import runtime as runtime
from . import sensitivity as sensitivity
from . import solve as solve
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
from .outliers import OutlierRejection as OutlierRejection
from .outliers import reject_outliers as reject_outliers
from .pipeline import RobustReconstruction as RobustReconstruction
from .pipeline import reconstruct_robust as reconstruct_robust
from .reconstruction import Reconstruction as Reconstruction
from .refinement import refine as refine
from .solve import LMOptions as LMOptions
from .solve import SolverStats as SolverStats

try:
    __version__ = _version("sfm-jax")
except _PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
