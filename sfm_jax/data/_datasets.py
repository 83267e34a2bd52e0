"""The shipped data sets: paths, loaders and their assumed intrinsics (see :mod:`sfm_jax.data`)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from ..tracks import Tracks

HOTEL_IMAGE_SIZE = (512, 480)
"""Width and height of the hotel images in pixels."""
HOTEL_PRINCIPAL_POINT = (256.0, 240.0)
"""Assumed principal point of the hotel sequence: the image centre."""
HOTEL_FOCAL_ASSUMED = 10000.0
"""Assumed focal length of the hotel sequence in pixels (not known; see the data README).

Chosen from the data: after section 7.1's rejection of the badly tracked features, the RMS error of the
perspective refinement falls as the assumed focal length grows and is flat from about 10,000 px on
(0.468 px at 1500 px, 0.444 at 3000, 0.436 at 5000, 0.433 at 10,000, 0.432 at 20,000 and beyond, against
0.433 px for paraperspective): no perspective distortion is measurable, so a long focal length (a field of
view of about 3 degrees) is assumed. Shorter ones fit worse than paraperspective."""


def _data_file(name: str) -> Path:
    return Path(str(files("sfm_jax.data").joinpath(name)))


def example_path() -> Path:
    """Path of the synthetic example tracks ``example_tracks.csv`` (its sidecar gives the intrinsics)."""
    return _data_file("example_tracks.csv")


def load_example():
    """The synthetic example as :class:`sfm_jax.Tracks` (pixels, with the true intrinsics)."""
    from ..io import load_tracks

    return load_tracks(example_path())


def example_truth() -> dict:
    """The true scene of the example, as numpy arrays.

    Keys: ``rotations`` (F, 3, 3), ``positions`` (F, 3), ``points`` (P, 3), and ``outliers``, the indices of
    the two faulty tracks.
    """
    import numpy as np

    with np.load(_data_file("example_truth.npz")) as npz:
        return {k: npz[k] for k in npz.files}


def hotel_path() -> Path:
    """Path of the CMU hotel tracks ``hotel_tracks.csv`` (``frame,point,u,v`` in pixels, no sidecar)."""
    return _data_file("hotel_tracks.csv")


def load_hotel(
    focal: float = HOTEL_FOCAL_ASSUMED, principal_point: tuple[float, float] = HOTEL_PRINCIPAL_POINT
) -> Tracks:
    """The CMU hotel tracks as :class:`sfm_jax.Tracks` with an assumed focal length.

    Args:
        focal: focal length in pixels (default :data:`HOTEL_FOCAL_ASSUMED`, an assumption: the sequence is
            not calibrated).
        principal_point: ``(cx, cy)`` in pixels (default: the image centre).
    """
    from ..io import load_tracks

    return load_tracks(hotel_path(), focal=focal, principal_point=principal_point)


DINO_RANK4_RMS = 1.084673
"""Best known rank-4 RMS (pixels, over the 5,302 observed entries, no centring) of the dinosaur matrix
(Hong & Fitzgibbon, ICCV 2015)."""
DINO_PRINCIPAL_POINT = (360.0, 288.0)
"""Assumed principal point of the dinosaur images (the centre of 720 x 576 frames)."""
DINO_FOCAL_NOMINAL = 2000.0
"""A **nominal** focal length in pixels for the dinosaur tracks: the sequence ships without intrinsics.
It only sets the units of the normalised tracks (a weak-perspective reading: the affine and
paraperspective fits do not depend on it beyond the paraperspective centroid terms); it is not a
calibration, and a perspective refinement with it is not metric."""


def dino_path() -> Path:
    """Path of ``dino.txt``: the 72 x 319 measurement matrix (rows x_1, y_1, x_2, ...; 0 = missing)."""
    return _data_file("dino.txt")


def dino_matrix():
    """The dinosaur measurement matrix as numpy ``(W (72, 319), mask (72, 319))``, rows x_1, y_1, ..."""
    import numpy as np

    W = np.loadtxt(dino_path())
    return W, W != 0


def load_dino(
    focal: float = DINO_FOCAL_NOMINAL, principal_point: tuple[float, float] = DINO_PRINCIPAL_POINT
) -> Tracks:
    """The dinosaur tracks as :class:`sfm_jax.Tracks` (frame f: rows 2f, 2f + 1 of the matrix).

    Args:
        focal: focal length in pixels (default the nominal :data:`DINO_FOCAL_NOMINAL`: unknown).
        principal_point: ``(cx, cy)`` in pixels (default the image centre).
    """
    import numpy as np


    W, mask = dino_matrix()
    F, P = W.shape[0] // 2, W.shape[1]
    vis = mask[0::2] & mask[1::2]
    pixels = np.stack([W[0::2], W[1::2]], axis=-1)
    pixels = np.where(vis[..., None], pixels, np.nan)
    return Tracks(
        pixels=pixels,
        mask=vis,
        weights=None,
        frame_ids=np.arange(F),
        point_ids=np.arange(P),
        focal=float(focal),
        principal_point=(float(principal_point[0]), float(principal_point[1])),
        source=str(dino_path()),
    )
