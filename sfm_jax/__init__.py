"""sfm_jax: differentiable structure from motion in JAX.

Flat API: ``import sfm_jax as sj`` then ``sj.factorize``, ``sj.refine`` (``sj.refine(tracks, init)``
calls the function ``sfm_jax.refine.refine``; the callable module also holds ``RefineStats``, ...),
``sj.project``,
``sj.measurement_matrix``, ``sj.normalize_tracks``; topic modules ``sj.synthetic``, ``sj.metrics``,
``sj.uniqueness``, ``sj.flow``, ``sj.sensitivity``, ``sj.studies``, ``sj.plotting``, ``sj.io``.
"""

from importlib.metadata import PackageNotFoundError as _PackageNotFoundError
from importlib.metadata import version as _version

from . import refine as refine  # the module, callable: sj.refine(tracks, init, ...) is refine.refine
from ._results import RESULTS as RESULTS
from .bundle import bundle_adjust as bundle_adjust  # issue 15: sparse bundle adjustment (sj.bundle)
from .camera import denormalize_tracks as denormalize_tracks
from .camera import measurement_matrix as measurement_matrix
from .camera import normalize_tracks as normalize_tracks
from .camera import project as project
from .camera import tracks_from_measurement_matrix as tracks_from_measurement_matrix
from .factorization import factorize as factorize
from .reconstruction import Reconstruction as Reconstruction
from .refine import RefineStats as RefineStats
from .refine import reject_outliers as reject_outliers

try:
    __version__ = _version("sfm-jax")
except _PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

# Topic modules are imported lazily on first attribute access (``sj.flow``, ``sj.plotting``, ...), so that
# `import sfm_jax` does not load matplotlib or modules a user does not touch.
_LAZY_MODULES = {
    "rotations", "factorization", "lowrank", "metric", "uniqueness", "flow", "synthetic", "metrics",
    "sensitivity", "studies", "plotting", "io", "cli", "data",
}
_LAZY_ATTRS: dict[str, str] = {}


def __getattr__(name):
    import importlib

    if name in _LAZY_MODULES:
        value = importlib.import_module(f".{name}", __name__)
    elif name in _LAZY_ATTRS:
        value = getattr(importlib.import_module(f".{_LAZY_ATTRS[name]}", __name__), name)
    else:
        raise AttributeError(f"module 'sfm_jax' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | _LAZY_MODULES | set(_LAZY_ATTRS))
