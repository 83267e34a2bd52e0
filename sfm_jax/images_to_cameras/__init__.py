"""From images to cameras in one call: :func:`reconstruct_images` (docs/images_to_cameras.md).

Tracking, robust reconstruction, loop closure by guided re-observation (``_reobserve``), multi-view
keypoint refinement (``_keypoints``, Lindenberger et al. ICCV 2021) and a final robust bundle adjustment;
the sequence check and the order by image similarity are in ``_order``.
"""

from ._pipeline import ImageReconstruction as ImageReconstruction
from ._pipeline import StageStats as StageStats
from ._pipeline import reconstruct_images as reconstruct_images

__all__ = ["ImageReconstruction", "StageStats", "reconstruct_images"]
