"""Feature detection and tracking: from images to tracks (a differentiable pyramidal KLT tracker in JAX).

* :func:`detect`: Shi-Tomasi corners (minimum eigenvalue of the structure tensor, CVPR 1994);
* :func:`track`: pyramidal Lucas-Kanade frame to frame (Bouguet 2000) with the forward-backward check
  (Kalal et al. 2010), Shi & Tomasi's affine dissimilarity check and redetection; returns a
  :class:`TrackResult` whose ``pixels`` / ``mask`` mean what :class:`sfm_jax.Tracks`' do;
* :func:`turntable_sequence`, :func:`homography_sequence`: rendered test sequences with ground truth (a
  textured box seen from orbiting cameras; a textured plane under homographies), and
  :func:`camera_errors` to score recovered cameras after a similarity alignment;
* :func:`track_points`: the differentiable core (given points, JAX arrays; gradients with respect to the
  image intensities by the implicit function theorem at the LK optimum).

Conventions: 0-based pixel centres, u to the right, v down; intensities in [0, 1] (uint8 is divided by
255); float32 unless the input is a float64 array.
"""

from ._detect import Corners as Corners
from ._detect import detect as detect
from ._detect import min_eigenvalue as min_eigenvalue
from ._result import TrackOptions as TrackOptions
from ._result import TrackResult as TrackResult
from ._result import TrackStatus as TrackStatus
from ._synthetic import SyntheticSequence as SyntheticSequence
from ._synthetic import homography_sequence as homography_sequence
from ._track import track as track
from ._track import track_points as track_points
from ._turntable import TurntableSequence as TurntableSequence
from ._turntable import camera_errors as camera_errors
from ._turntable import turntable_sequence as turntable_sequence

__all__ = [
    "Corners",
    "SyntheticSequence",
    "TrackOptions",
    "TrackResult",
    "TrackStatus",
    "TurntableSequence",
    "camera_errors",
    "detect",
    "homography_sequence",
    "min_eigenvalue",
    "track",
    "track_points",
    "turntable_sequence",
]
