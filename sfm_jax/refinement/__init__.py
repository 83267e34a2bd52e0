"""Perspective refinement of a reconstruction (Poelman & Kanade 1997 section 5): :func:`refine`.

* :mod:`._refine`: the front end (arguments, layout, mirror pair);
* :mod:`._program`: the compiled program of one start, in either layout (codes, gauge, result);
* :mod:`._observations`: the host side of the list layout.

The solver is the Levenberg-Marquardt engine of :mod:`sfm_jax.solve`.
"""

from ._program import COLLAPSE_TOL as COLLAPSE_TOL
from ._program import STATIC_TOL as STATIC_TOL
from ._refine import AUTO_SPARSE_MAX_DENSITY as AUTO_SPARSE_MAX_DENSITY
from ._refine import LAYOUTS as LAYOUTS
from ._refine import METHODS as METHODS
from ._refine import canonical_gauge as canonical_gauge
from ._refine import refine as refine

__all__ = [
    "AUTO_SPARSE_MAX_DENSITY",
    "COLLAPSE_TOL",
    "LAYOUTS",
    "METHODS",
    "STATIC_TOL",
    "canonical_gauge",
    "refine",
]
