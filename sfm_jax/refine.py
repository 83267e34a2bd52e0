"""Deprecated module: ``sj.refine`` is the function :func:`sfm_jax.refinement.refine`.

``sfm_jax.refine`` used to be a module made callable. Its contents moved:

* :func:`~sfm_jax.refinement.refine`, :class:`~sfm_jax.refinement.RefineStats`,
  :func:`~sfm_jax.refinement.canonical_gauge` -> :mod:`sfm_jax.refinement`;
* :func:`~sfm_jax.outliers.reject_outliers`, :class:`~sfm_jax.outliers.OutlierRejection` ->
  :mod:`sfm_jax.outliers`;
* :func:`~sfm_jax.runtime.enable_compilation_cache`, :func:`~sfm_jax.runtime.limit_blas_threads` ->
  :mod:`sfm_jax.runtime` (opt-in: ``refine`` no longer limits the BLAS threads itself).

``from sfm_jax.refine import X`` still works for those names, with a ``DeprecationWarning``. The package
attribute ``sfm_jax.refine`` is the function (``sfm_jax/__init__.py`` imports this module first, so that a
later ``import sfm_jax.refine`` finds it in ``sys.modules`` and does not rebind the attribute); the old
names are also attributes of that function (``sj.refine.RefineStats``, without a warning), so that
``import sfm_jax.refine as m; m.reject_outliers`` keeps working.
"""

from __future__ import annotations

import importlib
import warnings

MOVED = {
    "refine": "refinement",
    "RefineStats": "refinement",
    "canonical_gauge": "refinement",
    "METHODS": "refinement",
    "LINEAR_SOLVERS": "refinement",
    "PRECONDITIONERS": "refinement",
    "AUTO_CHOLESKY_MAX_FRAMES": "refinement",
    "reject_outliers": "robust",
    "OutlierRejection": "robust",
    "enable_compilation_cache": "runtime",
    "limit_blas_threads": "runtime",
}
"""Old name -> the module of ``sfm_jax`` that now holds it."""


def _resolve(name: str):
    return getattr(importlib.import_module(f"sfm_jax.{MOVED[name]}"), name)


def __getattr__(name):
    if name in MOVED:
        warnings.warn(
            f"sfm_jax.refine.{name} moved to sfm_jax.{MOVED[name]}.{name}; the module sfm_jax.refine is "
            "deprecated (sj.refine is the function)",
            DeprecationWarning,
            stacklevel=2,
        )
        return _resolve(name)
    raise AttributeError(f"module 'sfm_jax.refine' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(MOVED))


def _attach_to_function() -> None:
    """Give the function ``sfm_jax.refinement.refine`` the old module's names as attributes."""
    fn = _resolve("refine")
    for name in MOVED:
        if not hasattr(fn, name):
            setattr(fn, name, _resolve(name))


_attach_to_function()
