"""sfm_jax: differentiable structure from motion in JAX.

Flat API: ``import sfm_jax as sj`` then ``sj.factorize``, ``sj.refine``, ``sj.bundle_adjust`` (with
their shared engine options ``sj.LMOptions``), ``sj.reject_outliers``, ``sj.project``,
``sj.measurement_matrix``, ``sj.normalize_tracks``, the data types ``sj.Tracks`` and
``sj.Reconstruction``, the result codes ``sj.RESULTS`` with ``sj.ResultError`` (what ``throw=True``
raises) and ``sj.PixelCoordinatesWarning``; topic modules ``sj.synthetic``, ``sj.evaluation``,
``sj.uniqueness``, ``sj.flow``, ``sj.sensitivity``, ``sj.studies``, ``sj.plotting``, ``sj.io``,
``sj.tracking``, ``sj.lucas_kanade``, ``sj.runtime`` (process settings: compilation cache, BLAS
threads), ``sj.solve`` (the Levenberg-Marquardt engine). ``__all__`` lists every public name.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the names below, imported when first used (PEP 562: ``__getattr__``)
    from . import bundle as bundle
    from . import calibration as calibration
    from . import cli as cli
    from . import data as data
    from . import evaluation as evaluation
    from . import factorization as factorization
    from . import flow as flow
    from . import gauge as gauge
    from . import images_to_cameras as images_to_cameras
    from . import intrinsics as intrinsics
    from . import io as io
    from . import lowrank as lowrank
    from . import lucas_kanade as lucas_kanade
    from . import plotting as plotting
    from . import robust as robust
    from . import rotations as rotations
    from . import runtime as runtime
    from . import sensitivity as sensitivity
    from . import solve as solve
    from . import studies as studies
    from . import synthetic as synthetic
    from . import tracking as tracking
    from . import tracks as tracks
    from . import uniqueness as uniqueness
    from ._checks import PixelCoordinatesWarning as PixelCoordinatesWarning
    from ._results import RESULTS as RESULTS
    from ._results import SOFT_FAILURES as SOFT_FAILURES
    from ._results import ResultError as ResultError
    from ._results import is_hard_failure as is_hard_failure
    from ._results import result_from_code as result_from_code
    from ._results import result_from_name as result_from_name
    from ._results import result_name as result_name
    from ._version import __version__ as __version__
    from .bundle import bundle_adjust as bundle_adjust
    from .camera import denormalize_tracks as denormalize_tracks
    from .camera import measurement_matrix as measurement_matrix
    from .camera import normalize_tracks as normalize_tracks
    from .camera import project as project
    from .camera import tracks_from_measurement_matrix as tracks_from_measurement_matrix
    from .factorization import factorize as factorize
    from .images_to_cameras import ImageReconstruction as ImageReconstruction
    from .images_to_cameras import reconstruct_images as reconstruct_images
    from .reconstruction import Reconstruction as Reconstruction
    from .refinement import refine as refine
    from .robust import OutlierRejection as OutlierRejection
    from .robust import RobustReconstruction as RobustReconstruction
    from .robust import reconstruct_robust as reconstruct_robust
    from .robust import reject_outliers as reject_outliers
    from .solve import LMOptions as LMOptions
    from .solve import SolverStats as SolverStats
    from .tracks import Tracks as Tracks

#: Each public name -> (the module that holds it, the attribute there; None: the module itself).
_LAZY = {
    'bundle': ('.bundle', None),
    'calibration': ('.calibration', None),
    'cli': ('.cli', None),
    'data': ('.data', None),
    'evaluation': ('.evaluation', None),
    'factorization': ('.factorization', None),
    'flow': ('.flow', None),
    'gauge': ('.gauge', None),
    'images_to_cameras': ('.images_to_cameras', None),
    'intrinsics': ('.intrinsics', None),
    'io': ('.io', None),
    'lowrank': ('.lowrank', None),
    'lucas_kanade': ('.lucas_kanade', None),
    'plotting': ('.plotting', None),
    'robust': ('.robust', None),
    'rotations': ('.rotations', None),
    'runtime': ('.runtime', None),
    'sensitivity': ('.sensitivity', None),
    'solve': ('.solve', None),
    'studies': ('.studies', None),
    'synthetic': ('.synthetic', None),
    'tracking': ('.tracking', None),
    'tracks': ('.tracks', None),
    'uniqueness': ('.uniqueness', None),
    'PixelCoordinatesWarning': ('._checks', 'PixelCoordinatesWarning'),
    'RESULTS': ('._results', 'RESULTS'),
    'SOFT_FAILURES': ('._results', 'SOFT_FAILURES'),
    'ResultError': ('._results', 'ResultError'),
    'is_hard_failure': ('._results', 'is_hard_failure'),
    'result_from_code': ('._results', 'result_from_code'),
    'result_from_name': ('._results', 'result_from_name'),
    'result_name': ('._results', 'result_name'),
    '__version__': ('._version', '__version__'),
    'bundle_adjust': ('.bundle', 'bundle_adjust'),
    'denormalize_tracks': ('.camera', 'denormalize_tracks'),
    'measurement_matrix': ('.camera', 'measurement_matrix'),
    'normalize_tracks': ('.camera', 'normalize_tracks'),
    'project': ('.camera', 'project'),
    'tracks_from_measurement_matrix': ('.camera', 'tracks_from_measurement_matrix'),
    'factorize': ('.factorization', 'factorize'),
    'ImageReconstruction': ('.images_to_cameras', 'ImageReconstruction'),
    'reconstruct_images': ('.images_to_cameras', 'reconstruct_images'),
    'Reconstruction': ('.reconstruction', 'Reconstruction'),
    'refine': ('.refinement', 'refine'),
    'OutlierRejection': ('.robust', 'OutlierRejection'),
    'RobustReconstruction': ('.robust', 'RobustReconstruction'),
    'reconstruct_robust': ('.robust', 'reconstruct_robust'),
    'reject_outliers': ('.robust', 'reject_outliers'),
    'LMOptions': ('.solve', 'LMOptions'),
    'SolverStats': ('.solve', 'SolverStats'),
    'Tracks': ('.tracks', 'Tracks'),
}


def __getattr__(name: str):
    """Import a public name's module when the name is first used, and keep the name (PEP 562).

    ``import sfm_jax`` then costs only this file: a command or script imports the topic modules it uses
    (the command line's ``reconstruct`` neither the tracker nor bundle adjustment nor the image pipeline).
    """
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'sfm_jax' has no attribute {name!r}") from None
    value = importlib.import_module(module, __name__)
    if attr is not None:
        value = getattr(value, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "bundle",
    "calibration",
    "cli",
    "data",
    "evaluation",
    "factorization",
    "flow",
    "gauge",
    "images_to_cameras",
    "intrinsics",
    "io",
    "lowrank",
    "lucas_kanade",
    "plotting",
    "robust",
    "rotations",
    "runtime",
    "sensitivity",
    "solve",
    "studies",
    "synthetic",
    "tracking",
    "tracks",
    "uniqueness",
    "PixelCoordinatesWarning",
    "RESULTS",
    "SOFT_FAILURES",
    "ResultError",
    "is_hard_failure",
    "result_from_code",
    "result_from_name",
    "result_name",
    "bundle_adjust",
    "denormalize_tracks",
    "measurement_matrix",
    "normalize_tracks",
    "project",
    "tracks_from_measurement_matrix",
    "factorize",
    "Reconstruction",
    "SolverStats",
    "LMOptions",
    "refine",
    "OutlierRejection",
    "RobustReconstruction",
    "reconstruct_robust",
    "ImageReconstruction",
    "reconstruct_images",
    "reject_outliers",
    "Tracks",
]
