"""Plotting with matplotlib: the paper's study figures and views of reconstructions.

* Studies (Poelman & Kanade 1997, Figs. 5 and 6): :func:`fig5`, :func:`fig6` (``_studies.py``).
* Reconstructions: top and side views of the points with the camera path, rotation angles per frame
  (like the paper's Fig. 9) (``_reconstruction.py``).
* Uncertainty: cameras with their centres' covariance ellipsoids (``_uncertainty.py``).

Only imports matplotlib when a plotting function is first called.
"""

from ._reconstruction import plot_rotation_angles as plot_rotation_angles
from ._reconstruction import plot_top_views as plot_top_views
from ._reconstruction import plot_views as plot_views
from ._reconstruction import rotation_angles_deg as rotation_angles_deg
from ._studies import fig5 as fig5
from ._studies import fig6 as fig6
from ._uncertainty import plot_camera_uncertainty as plot_camera_uncertainty

__all__ = [
    "plot_camera_uncertainty",
    "plot_rotation_angles",
    "plot_top_views",
    "plot_views",
    "rotation_angles_deg",
    "fig5",
    "fig6",
]
