"""Cameras from real images: the calibrated Middlebury templeRing sequence (tests/data/temple_ring).

Issue 13 asks that `track` on a real calibrated turntable or walk-around sequence be good enough for
``factorize(..., mask=)``, ``refine`` and section 7.1 rejection (``sj.reconstruct_robust``) to recover the
cameras within a few percent of the scene size. templeRing is 46 views on a ring around a 0.20 m object,
7.7 degrees apart, with strong perspective (the cameras are 0.5 m away) and short tracks (median 6 frames),
so the missing-data engine does the factorization. The ground truth is the data set's calibration; camera
errors are after the best similarity alignment of the focal points (`sj.tracking.camera_errors`), relative to
the object's bounding-box diagonal.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load_temple_ring, normalize_per_view, sampson_distances

import sfm_jax as sj
from sfm_jax import tracking


def test_tracks_on_real_images_obey_the_calibrated_epipolar_geometry():
    """Three real views, default settings: tracked points lie on the epipolar lines of the true cameras.

    An independent check of the tracker on real images: nothing in `track` knows the cameras. Measured:
    median Sampson distance 0.085 and 0.088 px, 90th percentiles 0.43 and 0.71 px; 206 and 185 of the 300
    features survive each step (the forward-backward and dissimilarity checks drop the rest).
    """
    images, cams = load_temple_ring(slice(2, 5))
    res = tracking.track(images, max_features=300)
    pix, mask = np.asarray(res.pixels, dtype=np.float64), np.asarray(res.mask)
    assert mask[0].sum() >= 250
    for f in range(2):
        s = mask[f] & mask[f + 1]
        assert s.sum() >= 0.5 * mask[f].sum()  # 7.7 degrees per frame: features turn away or fail the checks
        d = sampson_distances(
            pix[f, s], pix[f + 1, s], cams["R"][f], cams["t"][f], cams["R"][f + 1], cams["t"][f + 1],
            cams["K"][f], cams["K"][f + 1],
        )
        assert np.median(d) < 0.15, np.median(d)
        assert np.percentile(d, 90) < 1.0, np.percentile(d, 90)


@pytest.mark.slow
def test_cameras_from_the_real_temple_ring_within_a_few_percent():
    """46 real views -> track (defaults) -> reconstruct_robust (Huber refinement) -> cameras within 4%.

    Measured: 2.75% RMS (8.0% max) of the 0.20 m bounding-box diagonal for the focal points and 0.75 degrees
    RMS for the rotations (the refinement's RMS 0.32 px); the re-factorization alone is at 13%. The camera
    error moves by about a percent with small changes of the tracks (the affine check at 1 to 4 steps gave
    2.75 to 5.1%, benchmarks/tracking_temple.py). With squared
    loss the refinement ends at 4.1%: a few tracks that slide along the silhouette survive section 7.1's
    rejection, and the Huber loss discounts them. OpenCV's tracker with a forward-backward check, through the
    same pipeline, gives 6.6% (benchmarks/tracking_temple.py).
    """
    images, cams = load_temple_ring()
    res = tracking.track(images)
    tr = res.to_tracks(min_length=3)
    pix, mask = np.asarray(tr.pixels), np.asarray(tr.mask)
    # short tracks (median 6 frames), none in every view: missing data throughout
    assert pix.shape[1] > 2000 and np.median(mask.sum(0)) <= 10 and not mask.all(0).any()
    xy = normalize_per_view(pix, mask, cams["K"])
    rob = sj.reconstruct_robust(jnp.asarray(xy), mask=jnp.asarray(mask), loss="huber")
    rec = rob.reconstruction
    assert sj.result_name(rec.result) == "successful"
    e = tracking.camera_errors(rec.rotations, rec.positions, cams["R"], cams["positions"], cams["scene_size"])
    assert e["position"] < 0.04, e
    assert e["rotation_deg"] < 1.5, e
