"""Pyramidal Lucas-Kanade kernels (Bouguet 2000), shared by :mod:`sfm_jax.tracking` and :mod:`sfm_jax.flow`.

Pure JAX functions of ``(H, W)`` intensity images in [0, 1]; pixel ``(u, v)`` is the centre of
``image[v, u]`` (0-based, u to the right, v down). ``_pyramid`` holds the image pyramids, the Scharr
derivatives and window sampling; ``_kernels`` holds a frame's pyramid as one atlas (:class:`Levels`), the
Gauss-Newton iterations of the displacement between two frames vmapped over features (:func:`lk_batch`),
its implicit derivative (:func:`implicit_displacement`) and Shi & Tomasi's affine dissimilarity (CVPR
1994).
"""

from ._kernels import Levels as Levels
from ._kernels import Templates as Templates
from ._kernels import affine_align as affine_align
from ._kernels import affine_dissimilarity as affine_dissimilarity
from ._kernels import affine_template as affine_template
from ._kernels import empty_templates as empty_templates
from ._kernels import gradient_stack as gradient_stack
from ._kernels import implicit_displacement as implicit_displacement
from ._kernels import level_images as level_images
from ._kernels import level_templates as level_templates
from ._kernels import lk_batch as lk_batch
from ._kernels import lk_batch_levels as lk_batch_levels
from ._kernels import margin_for as margin_for
from ._kernels import stable_partition as stable_partition
from ._kernels import write_levels as write_levels
from ._pyramid import pad as pad
from ._pyramid import pyr_down as pyr_down
from ._pyramid import pyramid as pyramid
from ._pyramid import sample_points as sample_points
from ._pyramid import scharr as scharr
from ._pyramid import separable_filter as separable_filter
from ._pyramid import window_patch as window_patch

__all__ = [
    "Levels",
    "Templates",
    "level_templates",
    "empty_templates",
    "level_images",
    "write_levels",
    "gradient_stack",
    "margin_for",
    "stable_partition",
    "lk_batch",
    "lk_batch_levels",
    "implicit_displacement",
    "affine_template",
    "affine_dissimilarity",
    "affine_align",
    "separable_filter",
    "pyr_down",
    "pyramid",
    "scharr",
    "pad",
    "window_patch",
    "sample_points",
]
