"""sfm_jax: differentiable structure from motion in JAX.

Flat API: ``import sfm_jax as sj`` then ``sj.factorize``, ``sj.refine`` (the function; its module is
``sfm_jax.refine``), ``sj.project``,
``sj.measurement_matrix``, ``sj.normalize_tracks``; topic modules ``sj.synthetic``, ``sj.metrics``,
``sj.uniqueness``, ``sj.flow``, ``sj.sensitivity``, ``sj.studies``, ``sj.plotting``, ``sj.io``.
"""

from importlib.metadata import PackageNotFoundError as _PackageNotFoundError
from importlib.metadata import version as _version

from ._results import RESULTS as RESULTS
from .camera import denormalize_tracks as denormalize_tracks
from .camera import measurement_matrix as measurement_matrix
from .camera import normalize_tracks as normalize_tracks
from .camera import project as project
from .camera import tracks_from_measurement_matrix as tracks_from_measurement_matrix
from .reconstruction import Reconstruction as Reconstruction

try:
    __version__ = _version("sfm-jax")
except _PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

# Topic modules and entry points that live in higher layers are imported lazily, so that
# `import sfm_jax` stays cheap (matplotlib and the refiner load only when used).
_LAZY_MODULES = {
    "rotations", "factorization", "lowrank", "metric", "uniqueness", "flow", "synthetic", "metrics",
    "sensitivity", "studies", "plotting", "io", "cli", "data",
}
_LAZY_ATTRS = {
    "factorize": "factorization",
    "refine": "refine",
    "reject_outliers": "refine",
    "RefineStats": "refine",
}


def __getattr__(name):
    import importlib

    if name in _LAZY_MODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _LAZY_ATTRS:
        module = importlib.import_module(f".{_LAZY_ATTRS[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'sfm_jax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _LAZY_MODULES | set(_LAZY_ATTRS))
