"""Tests for the shipped data sets (sfm_jax.data): the CMU hotel tracks and the synthetic example."""

import json
from pathlib import Path

import numpy as np

import sfm_jax as sj
from sfm_jax.data import make_example


def test_hotel_loads():
    h = sj.data.load_hotel()
    assert (h.num_frames, h.num_points) == (51, 491)
    assert h.mask.all() and h.missing_fraction == 0.0 and h.weights is None
    assert h.focal == sj.data.HOTEL_FOCAL_ASSUMED == 10000.0 and h.principal_point == (256.0, 240.0)
    np.testing.assert_array_equal(h.pixels[0, 0], [133.0, 280.0])  # first row of the file
    w, hgt = sj.data.HOTEL_IMAGE_SIZE
    assert np.all((h.pixels[..., 0] >= 0) & (h.pixels[..., 0] <= w))
    assert np.all((h.pixels[..., 1] >= 0) & (h.pixels[..., 1] <= hgt))
    assert not sj.io.sidecar_path(sj.data.hotel_path()).exists()  # intrinsics are assumed, not shipped
    assert sj.data.load_hotel(focal=900.0).focal == 900.0


def test_hotel_singular_values_match_readme():
    """The data README's facts: singular values of the row-centred W, rank-3 residual 2.31 px."""
    h = sj.data.load_hotel()
    W = np.concatenate([h.pixels[..., 0], h.pixels[..., 1]], axis=0)
    W = W - W.mean(axis=1, keepdims=True)
    s = np.linalg.svd(W, compute_uv=False)
    np.testing.assert_allclose(s[:6], [15578, 15010, 782.4, 412.4, 237.2, 129.2], rtol=1e-3)
    rms3 = np.sqrt(np.sum(s[3:] ** 2) / W.size)
    np.testing.assert_allclose(rms3, 2.31, atol=0.01)


def test_data_readme_credits_source():
    text = (Path(sj.data.__file__).parent / "README.md").read_text()
    for needed in (
        "CMU VASC",
        "akanazawa/Structure-from-Motion",
        "c345910325804e0a73bac6234f0b611f85e63ece",
        "UIUC CS543",
        "assum",
    ):
        assert needed in text


def test_example_is_reproducible(tmp_path):
    paths = make_example.make_example(tmp_path)
    shipped = sj.data.example_path()
    assert paths["tracks"].read_bytes() == shipped.read_bytes()
    assert paths["sidecar"].read_bytes() == shipped.with_suffix(".json").read_bytes()
    with np.load(paths["truth"]) as new:
        truth = sj.data.example_truth()
        assert set(new.files) == set(truth)
        for k in truth:
            np.testing.assert_array_equal(new[k], truth[k])


def test_example_main(tmp_path, capsys):
    assert make_example.main(["--out", str(tmp_path)]) == 0
    assert "example_tracks.csv" in capsys.readouterr().out


def test_example_content():
    t = sj.data.load_example()
    truth = sj.data.example_truth()
    meta = json.loads(sj.data.example_path().with_suffix(".json").read_text())
    assert t.focal == meta["focal"] == make_example.FOCAL
    assert (t.num_frames, t.num_points) == (make_example.NUM_FRAMES, make_example.NUM_POINTS)
    assert 0.2 < t.missing_fraction < 0.4
    assert t.mask.sum(axis=0).min() >= 8  # every point in a band of at least 8 frames
    # each point's visibility is one contiguous band of frames
    for p in range(t.num_points):
        idx = np.nonzero(t.mask[:, p])[0]
        assert idx[-1] - idx[0] + 1 == idx.size
    # the tracks are the perspective projections of the true scene plus 0.5 px noise (the outliers jump)
    Xc = np.einsum("fij,fpj->fpi", truth["rotations"], truth["points"][None] - truth["positions"][:, None])
    pred = Xc[..., :2] / Xc[..., 2:3]  # perspective projection, unit focal length
    res = (np.asarray(pred) - np.asarray(t.normalized())) * t.focal
    inl = np.ones(t.num_points, dtype=bool)
    inl[truth["outliers"]] = False
    m = t.mask & inl[None, :]
    rms = np.sqrt(np.mean(res[m] ** 2))
    assert 0.4 < rms < 0.6
    drift = np.sqrt(np.nanmean(np.where(t.mask[..., None], res, np.nan)[:, ~inl] ** 2))
    assert drift > 3.0
    # rotations are proper, the world origin is the centroid
    R = truth["rotations"]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(truth["points"].mean(axis=0), 0.0, atol=1e-12)
