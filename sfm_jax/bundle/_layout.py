"""``analyze``: the index layout of a bundle problem's observation lists, prepared once on the host."""

from __future__ import annotations

from ..solve import Layout, observation_layout
from ._problem import BundleProblem

__all__ = ["analyze"]


def analyze(problem: BundleProblem, *, pairs: bool = True) -> Layout:
    """Prepare the index arrays of a problem once, on the host (like jaxls's ``analyze``).

    Sorts the observations by point, and (``pairs=True``, for the direct solver) lists every pair of
    observations of the same point, oriented by camera, with its target block of the reduced camera
    system (:func:`sfm_jax.solve.observation_layout`). Reuse the layout across calls with the same
    observation lists (``bundle_adjust(layout=...)``).
    """
    return observation_layout(
        problem.camera_index, problem.point_index, problem.num_cameras, problem.num_points, pairs=pairs
    )
