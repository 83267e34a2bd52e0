"""Files: feature tracks in, reconstructions and point clouds out.

Tracks
    :func:`load_tracks` / :func:`save_tracks` read and write three layouts, chosen by the file's suffix
    (or ``format=``):

    * ``"csv"`` (``.csv``): one observation per line, a header ``frame,point,u,v`` with an optional fifth
      column ``weight`` (a confidence, >= 0); ``frame`` and ``point`` are integer labels (any integers,
      sorted to give the frame and point order); ``u``, ``v`` in pixels (u to the right, v down). Blank
      lines and lines starting with ``#`` are skipped. A missing observation is simply absent.
    * ``"npz"`` (``.npz``): ``pixels`` ``(F, P, 2)`` with NaN where missing, optional ``weights``
      ``(F, P)``, ``frame_ids``, ``point_ids`` and the intrinsics ``focal``, ``principal_point``,
      ``aspect``.
    * ``"matrix"`` (``.txt``, ``.dat``, ``.w``, ``.mat.txt``): the plain-text measurement-matrix layout of
      the factorization literature, W ``(2F, P)`` (Poelman & Kanade 1997 eq. 5): the u rows of all frames,
      then the v rows; numbers separated by whitespace or commas; a missing entry is ``nan`` (or the value
      given as ``missing=``, e.g. ``-1``); ``#`` starts a comment line.

    Coordinates are pixels. The intrinsics (focal length ``l`` in pixels, principal point ``(o_x, o_y)``,
    aspect ratio ``a``; eq. 15) come from the arguments, else from a JSON sidecar next to the file
    (``tracks.json`` or ``tracks.csv.json``: ``{"focal": 1500.0, "principal_point": [256, 240],
    "aspect": 1.0}``), else from the NPZ itself. :meth:`Tracks.normalized` converts to the normalized
    tracks every solver takes (:func:`sfm_jax.camera.normalize_tracks`).

    Malformed files (ragged rows, bad numbers, a point seen in only one frame, a duplicated
    ``(frame, point)`` pair, u without v) raise ``ValueError`` naming the file, the line and the problem;
    a failed load returns nothing (everything is parsed and checked before the result is built).

Reconstructions
    :func:`save_reconstruction` / :func:`load_reconstruction` store a
    :class:`sfm_jax.reconstruction.Reconstruction` (with its mirror and refinement statistics) as NPZ or
    JSON; the round trip is exact (float64 values, ``result`` codes by name). :func:`save_ply` writes the
    points and the camera centres as an ASCII PLY point cloud (points grey, camera centres red, joined in
    frame order by edges); :func:`load_ply` reads it back.

COLMAP sparse models and view synthesis (docs/colmap.md)
    :func:`load_colmap` / :func:`save_colmap` read and write COLMAP's ``cameras``, ``images`` and
    ``points3D`` (text or binary) as a :class:`ColmapModel`: a ``BundleProblem`` whose ``camera_model`` is
    the COLMAP model, plus ids, names, image sizes, colours and the 2D points without a 3D point; COLMAP's
    pixel convention (first pixel centre at (0.5, 0.5)) is converted to the package's 0-based centres.
    :func:`save_transforms_json` writes nerfstudio's / instant-ngp's ``transforms.json`` (OpenGL
    camera-to-world matrices).
"""

from ..tracks import Tracks as Tracks  # the data type of the files below (sfm_jax.tracks)
from ..tracks import tracks_from_normalized as tracks_from_normalized
from ._bal import load_bal as load_bal  # BAL files
from ._bal import save_bal as save_bal
from ._colmap import ColmapModel as ColmapModel  # COLMAP sparse models
from ._colmap import load_colmap as load_colmap
from ._colmap import save_colmap as save_colmap
from ._images import load_images as load_images  # image sequences
from ._intrinsics import load_intrinsics as load_intrinsics
from ._intrinsics import save_intrinsics as save_intrinsics
from ._intrinsics import sidecar_path as sidecar_path
from ._ply import CAMERA_COLOR as CAMERA_COLOR
from ._ply import POINT_COLOR as POINT_COLOR
from ._ply import load_ply as load_ply
from ._ply import save_ply as save_ply
from ._reconstruction import load_reconstruction as load_reconstruction
from ._reconstruction import save_reconstruction as save_reconstruction
from ._track_formats import TRACK_FORMATS as TRACK_FORMATS
from ._tracks import load_tracks as load_tracks
from ._tracks import save_tracks as save_tracks
from ._transforms import save_transforms_json as save_transforms_json  # view synthesis

__all__ = [
    "Tracks",
    "load_tracks",
    "save_tracks",
    "tracks_from_normalized",
    "load_intrinsics",
    "save_intrinsics",
    "sidecar_path",
    "save_reconstruction",
    "load_reconstruction",
    "save_ply",
    "load_ply",
    "TRACK_FORMATS",
    "load_images",
    "load_bal",
    "save_bal",
    "ColmapModel",
    "load_colmap",
    "save_colmap",
    "save_transforms_json",
]
