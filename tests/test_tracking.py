"""sfm_jax.tracking: Shi-Tomasi detection and the pyramidal KLT tracker.

Ground truth: a textured plane under known homographies (sfm_jax.tracking.homography_sequence); the CMU
hotel images against the course's reference KLT tracks; finite differences for the implicit gradient.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sfm_jax as sj
from sfm_jax import tracking

HOTEL = Path(sj.data.__file__).parent / "hotel"


# --------------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sequence():
    return tracking.homography_sequence(20, (256, 192), noise=0.005, blur=0.7, seed=1)


@pytest.fixture(scope="module")
def occluded_sequence():
    return tracking.homography_sequence(20, (256, 192), noise=0.005, blur=0.7, seed=2, occluder=True)


def _corners(image, n=150):
    c = tracking.detect(image.astype(np.float32), max_features=n, quality=0.01, min_distance=8.0, border=12)
    return np.asarray(c.points)[: int(c.count)]


def _hotel_frames(n):
    return sj.io.load_images([HOTEL / f"hotel.seq{i}.png" for i in range(n)])


def _hotel_keypoints():
    return np.loadtxt(HOTEL / "initial_keypoints.csv", delimiter=",", skiprows=1) - 1.0  # MATLAB 1-based


def _hotel_reference(n):
    """Reference tracks (0-based) of the keypoints, and which never jump more than 5 px between frames."""
    ref = sj.data.load_hotel()
    r = ref.pixels[:n] - 1.0
    kp = _hotel_keypoints()
    idx = np.argmin(np.linalg.norm(r[0][:, None] - kp[None], axis=-1), axis=1)
    jump = np.max(np.linalg.norm(np.diff(ref.pixels, axis=0), axis=-1), axis=0)
    return r, idx, jump <= 5.0


# one setting for the cheap synthetic tests, so that they share compilations
SYN = dict(window=11, levels=2, fb_threshold=1.0, max_dissimilarity=None)

# settings documented in docs/tracking.md: a small window agrees best with the reference (as for OpenCV)
HOTEL_SETTINGS = dict(window=5, levels=2, fb_threshold=1.0, max_dissimilarity=None)


# --------------------------------------------------------------------------------------------------
# detect
# --------------------------------------------------------------------------------------------------


def test_detect_finds_square_corners_with_min_distance():
    img = np.zeros((64, 80), np.float32)
    img[20:40, 30:55] = 1.0
    c = tracking.detect(img, max_features=10, quality=0.1, min_distance=5.0, block_size=3)
    pts = np.asarray(c.points)[: int(c.count)]
    assert int(c.count) == 4
    truth = np.array([[29.5, 19.5], [54.5, 19.5], [29.5, 39.5], [54.5, 39.5]])
    d = np.linalg.norm(pts[:, None] - truth[None], axis=-1).min(axis=0)
    assert np.all(d <= 1.5)
    assert np.all(np.isnan(np.asarray(c.points)[int(c.count) :]))


def test_detect_quality_min_distance_and_mask(sequence):
    img = sequence.images[0].astype(np.float32)
    c = tracking.detect(img, max_features=200, quality=0.01, min_distance=10.0)
    pts = np.asarray(c.points)[: int(c.count)]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 1e9
    assert d.min() >= 10.0
    s = np.asarray(c.score)[: int(c.count)]
    assert np.all(np.diff(s) <= 0) and s[-1] >= 0.01 * s[0]
    mask = np.zeros(img.shape, bool)
    mask[:, : img.shape[1] // 2] = True
    cm = tracking.detect(img, max_features=200, quality=0.01, min_distance=10.0, mask=mask)
    assert np.all(np.asarray(cm.points)[: int(cm.count), 0] < img.shape[1] // 2)


def test_detect_constant_image_has_no_corners():
    c = tracking.detect(np.full((40, 50), 0.5), max_features=20, quality=0.01, min_distance=3.0)
    assert int(c.count) == 0
    assert np.all(np.isnan(np.asarray(c.points)))


def _greedy_corners(score, max_features, quality, min_distance, candidates, exclude):
    """Independent NumPy statement of the selection rule: 3 x 3 maxima above the threshold, strongest first
    (ties by raster index), kept when ``min_distance`` from the excluded points and from those kept before."""
    h, w = score.shape
    m = np.pad(score, 1, constant_values=-np.inf)
    neigh = np.max([m[i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=0)
    thr = quality * score.max()
    local = np.where((score >= neigh) & (score >= thr) & (score > 0), score, 0.0).reshape(-1)
    order = np.argsort(-local, kind="stable")[:candidates]
    md2 = np.float32(min_distance) ** 2
    kept: list[np.ndarray] = []
    for i in order:
        if local[i] <= 0 or len(kept) == max_features:
            break
        c = np.array([i % w, i // w], np.float32)
        others = np.concatenate([exclude, np.array(kept, np.float32).reshape(-1, 2)])
        if np.all(np.sum((others - c) ** 2, axis=1) >= md2):
            kept.append(c)
    return np.array(kept, np.float32).reshape(-1, 2)


@pytest.mark.parametrize("candidates", [300, 4096])  # 4096: the path that first tries half the candidates
def test_select_corners_follows_the_greedy_rule_with_exclusion(candidates):
    from sfm_jax.tracking._detect import select_corners

    rng = np.random.default_rng(3)
    score = rng.random((96, 120)).astype(np.float32) ** 4
    exclude = rng.uniform(0, 110, (40, 2)).astype(np.float32)
    exclude[30:] = np.nan  # empty slots
    got = select_corners(
        jnp.asarray(score), 150, 0.01, 6.5, candidates=candidates, exclude=jnp.asarray(exclude)
    )
    want = _greedy_corners(score, 150, 0.01, 6.5, candidates, exclude[:30])
    assert int(got.count) == len(want) > 20
    np.testing.assert_array_equal(np.asarray(got.points)[: len(want)], want)
    # a limit stops the selection after that many corners: the first ones of the full selection
    part = select_corners(
        jnp.asarray(score), 150, 0.01, 6.5, candidates=candidates, exclude=jnp.asarray(exclude), limit=9
    )
    assert int(part.count) == 9
    np.testing.assert_array_equal(np.asarray(part.points)[:9], want[:9])
    assert np.all(np.isnan(np.asarray(part.points)[9:]))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_features=0), "max_features"),
        (dict(quality=0.0), "quality"),
        (dict(block_size=4), "block_size"),
        (dict(mask=np.ones((3, 3), bool)), "mask"),
    ],
)
def test_detect_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tracking.detect(np.zeros((32, 32)), **kwargs)


# --------------------------------------------------------------------------------------------------
# accuracy against ground truth
# --------------------------------------------------------------------------------------------------


def _kept_and_error(seq, res, pts, window):
    truth = seq.truth(pts)
    w, h = res.image_size
    half = window // 2 + 1
    inside = np.all(
        (truth[..., 0] >= half)
        & (truth[..., 0] <= w - 1 - half)
        & (truth[..., 1] >= half)
        & (truth[..., 1] <= h - 1 - half),
        axis=0,
    )
    err = np.linalg.norm(res.pixels - truth, axis=-1)
    return inside, err


def test_synthetic_accuracy_median_below_a_tenth_of_a_pixel(sequence):
    pts = _corners(sequence.images[0])
    res = tracking.track(sequence.images.astype(np.float32), pts, **SYN)
    assert res.pixels.shape == (20, len(pts), 2)
    inside, err = _kept_and_error(sequence, res, pts, 11)
    kept = res.mask[-1][inside].mean()
    med = np.nanmedian(err[1:][:, inside])
    assert med <= 0.1, med
    assert kept >= 0.9, kept
    assert not np.any(np.isnan(res.pixels[res.mask]))
    assert np.all(np.isnan(res.pixels[~res.mask]))
    np.testing.assert_array_equal(res.pixels[0], pts.astype(np.float32))  # given points first, in order


def _frames_0_and_3(sequence, *, window):
    """Frames 0 and 3 as 2-level atlases, 120 corners of frame 0, and LK's options at ``window``."""
    from sfm_jax.lucas_kanade import _kernels as _lk

    m = _lk.margin_for(window, window)
    a, b = (_lk.level_images(jnp.asarray(sequence.images[i], jnp.float32), 2, m) for i in (0, 3))
    pts = jnp.asarray(_corners(sequence.images[0], 120), jnp.float32)
    kw = dict(window=window, iterations=30, epsilon=0.01, margin=m)
    return a, b, pts, kw


def test_cascade_gives_each_feature_the_steps_it_takes_alone(sequence):
    """The compacted cascade (default first pass, 5 at small windows, and 1) = one batch run to the end."""
    from sfm_jax.lucas_kanade import _kernels as _lk

    a, b, pts, kw = _frames_0_and_3(sequence, window=7)
    plain = _lk.lk_batch(a, b, pts, tail=len(pts), **kw)  # no compaction: the batch runs to its slowest
    for first_pass in (None, 1):
        q, eig, used = _lk.lk_batch(a, b, pts, first_pass=first_pass, tail=8, **kw)
        np.testing.assert_array_equal(used, plain[2])  # the same number of steps, feature by feature
        np.testing.assert_allclose(q, plain[0], atol=1e-4)  # up to float rounding (other batch sizes)
        np.testing.assert_array_equal(eig, plain[1])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=64), st.integers(0, 64))
def test_stable_partition_is_the_stable_sort_of_the_flags(flags, size):
    """stable_partition = argsort(~flags, stable) (and top_k's order of the flags), dest its inverse."""
    from sfm_jax.lucas_kanade import stable_partition

    f = np.array(flags)
    size = min(max(size, 1), len(f))
    order, dest = stable_partition(jnp.asarray(f), size)
    full = np.argsort(~f, kind="stable")
    np.testing.assert_array_equal(order, full[:size])
    np.testing.assert_array_equal(order, jax.lax.top_k(jnp.asarray(f, jnp.int32), size)[1])
    np.testing.assert_array_equal(np.asarray(dest)[full], np.arange(len(f)))


def test_stored_templates_stand_in_for_the_computed_ones(sequence):
    """LK from templates of an earlier call (level_templates) = LK that takes them from the frame itself."""
    from sfm_jax.lucas_kanade import _kernels as _lk

    a, b, pts, kw = _frames_0_and_3(sequence, window=11)
    q, eig, used, _, _, none = _lk.lk_batch_levels(a, b, pts, **kw)
    assert none is None
    stored = _lk.level_templates(a, pts, window=kw["window"], margin=kw["margin"])
    assert stored.patch.shape == (3, len(pts), 3, 11, 11) and stored.structure.shape == (3, len(pts), 5)
    # the templates are the window of the frame's level image around p / 2^l (independent computation)
    lev = 1
    off = a.geometry[lev][0]
    c = np.asarray(pts[5]) / 2.0 + np.array([off, 0.0])
    patch = sj.lucas_kanade.window_patch(a.atlas, kw["margin"], jnp.asarray(c), 11)
    np.testing.assert_allclose(stored.patch[lev, 5], patch, atol=1e-6)
    for reuse in (True, False):
        blank = _lk.empty_templates(2, len(pts), 11, jnp.float32)
        given = stored if reuse else blank
        q1, eig1, used1, _, _, back = _lk.lk_batch_levels(a, b, pts, templates=given, reuse=reuse, **kw)
        np.testing.assert_array_equal(used1, used)
        np.testing.assert_allclose(q1, q, atol=1e-4)  # float rounding (other fusions)
        np.testing.assert_allclose(eig1, eig, rtol=1e-5)
        # reused templates come back unchanged; otherwise those taken from the frame come back
        np.testing.assert_allclose(back.patch, stored.patch, atol=1e-6)
        np.testing.assert_allclose(back.structure, stored.structure, rtol=1e-5, atol=1e-9)


def test_coarse_epsilon_saves_coarse_steps_and_keeps_the_converged_positions(sequence):
    """Stopping coarser levels at a larger step: fewer steps there, the same optimum at full resolution."""
    from sfm_jax.lucas_kanade import _kernels as _lk

    a, b, pts, kw = _frames_0_and_3(sequence, window=11)
    q0, _, used0 = _lk.lk_iterations_per_level(a, b, pts, **kw)
    q1, _, used1 = _lk.lk_iterations_per_level(a, b, pts, coarse_epsilon=0.05, **kw)
    same = _lk.lk_iterations_per_level(a, b, pts, coarse_epsilon=0.0, **kw)  # max(epsilon, 0): epsilon
    np.testing.assert_array_equal(same[0], q0)
    assert np.sum(used1[:-1]) < np.sum(used0[:-1])  # coarse levels (coarsest first) stop sooner
    truth = sequence.truth(np.asarray(pts))[3]
    e0 = np.linalg.norm(np.asarray(q0) - truth, axis=1)
    e1 = np.linalg.norm(np.asarray(q1) - truth, axis=1)
    good = e0 < 0.5  # converged to the true point: both stop within a few epsilon of the same optimum
    assert good.mean() > 0.9
    np.testing.assert_allclose(np.asarray(q1)[good], np.asarray(q0)[good], atol=0.05)
    assert np.median(e1[good]) <= np.median(e0[good]) + 0.01
    with pytest.raises(ValueError, match="coarse_epsilon"):
        tracking.track(sequence.images[:2], coarse_epsilon=-1.0)


def test_forward_backward_check_drops_features_pushed_onto_the_occluder(occluded_sequence):
    seq = occluded_sequence
    pts = _corners(seq.images[0])
    truth = seq.truth(pts)
    covered = seq.occluded_at(truth).any(axis=0)
    assert covered.sum() >= 10
    off = tracking.track(seq.images.astype(np.float32), pts, **{**SYN, "fb_threshold": None})
    on = tracking.track(seq.images.astype(np.float32), pts, **SYN)
    err_off = np.linalg.norm(off.pixels[-1] - truth[-1], axis=-1)
    err_on = np.linalg.norm(on.pixels[-1] - truth[-1], axis=-1)
    wrong_off = np.sum(off.mask[-1] & covered & (err_off > 2.0))
    wrong_on = np.sum(on.mask[-1] & covered & (err_on > 2.0))
    assert wrong_off >= 0.5 * covered.sum()  # without the check the tracker is dragged along
    assert wrong_on <= 0.05 * covered.sum()
    assert np.any(on.status == tracking.TrackStatus.LOST_FB)
    fb = on.fb_error[on.status == tracking.TrackStatus.LOST_FB]
    assert np.all(fb > 1.0)


@pytest.mark.slow
def test_dissimilarity_check_alone_drops_occluded_features(occluded_sequence):
    seq = occluded_sequence
    pts = _corners(seq.images[0])
    truth = seq.truth(pts)
    covered = seq.occluded_at(truth).any(axis=0)
    res = tracking.track(
        seq.images.astype(np.float32), pts, window=11, levels=2, fb_threshold=None, max_dissimilarity=0.7
    )
    err = np.linalg.norm(res.pixels[-1] - truth[-1], axis=-1)
    assert np.sum(res.mask[-1] & covered & (err > 2.0)) <= 0.15 * covered.sum()
    assert np.any(res.status == tracking.TrackStatus.LOST_DISSIMILAR)


def test_redetection_keeps_the_target_count_and_given_points_first(sequence):
    pts = _corners(sequence.images[0], n=20)
    res = tracking.track(
        sequence.images.astype(np.float32), pts, **SYN, redetect=True, max_features=60, min_distance=8.0
    )
    assert res.num_given == len(pts)
    np.testing.assert_allclose(res.pixels[0, : len(pts)], pts, atol=1e-5)
    alive = res.mask.sum(axis=1)
    assert np.all(alive >= 55)  # refilled to the target each frame
    assert np.all(alive <= 60)
    new = res.status == tracking.TrackStatus.NEW
    assert np.all(new.sum(axis=0) == 1)  # every column starts once
    # tracks go into Tracks / factorization
    t = res.to_tracks(focal=500.0)
    assert t.pixels.shape[1] <= res.num_points and np.all(t.mask.sum(axis=0) >= 2)
    # no points given: detection in frame 0 (same compiled shapes: 60 slots -> 64)
    res = tracking.track(sequence.images.astype(np.float32), **SYN, max_features=60, min_distance=8.0)
    assert res.num_given == 0
    assert res.mask[0].sum() == 60


def test_redetect_every_detects_only_on_those_frames(sequence):
    res = tracking.track(
        sequence.images.astype(np.float32), **SYN, max_features=60, min_distance=8.0, redetect_every=3
    )
    starts = np.nonzero((res.status == tracking.TrackStatus.NEW).any(axis=1))[0]
    assert starts[0] == 0 and len(starts) > 1
    assert np.all(starts % 3 == 0), starts


def test_affine_every_checks_only_those_frames(occluded_sequence):
    images = occluded_sequence.images.astype(np.float32)
    kw = dict(window=11, levels=2, fb_threshold=None, max_dissimilarity=0.7, max_features=60)
    every = tracking.track(images, **kw, affine_every=2)
    checked = np.isfinite(every.dissimilarity).any(axis=1)
    assert not checked[1::2].any() and checked[2::2].all()
    lost = np.nonzero((every.status == tracking.TrackStatus.LOST_DISSIMILAR).any(axis=1))[0]
    assert len(lost) and np.all(lost % 2 == 0), lost
    assert np.isfinite(tracking.track(images, **kw).dissimilarity[1:]).any(axis=1).all()


# --------------------------------------------------------------------------------------------------
# the affine check's kernel
# --------------------------------------------------------------------------------------------------


def _smooth_texture(u, v):
    """A band-limited analytic texture: exact at any warp, smooth enough for bilinear sampling."""
    return (
        0.5
        + 0.15 * np.sin(0.16 * u + 0.09 * v)
        + 0.12 * np.cos(0.12 * u - 0.15 * v + 1.0)
        + 0.1 * np.sin(0.21 * v + 0.5) * np.cos(0.19 * u)
    )


def test_affine_check_recovers_a_known_warp_with_gain_and_bias():
    """Frame 1 is frame 0 under x1 = c + A (x0 - c) with gain 0.8 and bias 0.1: the inverse compositional
    steps recover D = A - 1 from D = 0 and the dissimilarity is near 0; an unrelated texture is near 1."""
    from sfm_jax.lucas_kanade import affine_dissimilarity, affine_template, margin_for, window_patch
    from sfm_jax.lucas_kanade import level_images as levels_of

    h = w = 96
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    a = np.array([[1.04, 0.03], [-0.02, 0.97]])
    c = np.array([47.0, 45.0])
    ainv = np.linalg.inv(a)
    x0 = np.einsum("ij,jhw->ihw", ainv, np.stack([uu - c[0], vv - c[1]])) + c[:, None, None]
    img0 = _smooth_texture(uu, vv)
    img1 = 0.8 * _smooth_texture(x0[0], x0[1]) + 0.1
    other = _smooth_texture(1.7 * vv + 13.0, 1.3 * uu - 7.0)
    m = margin_for(15, 15)
    pts = jnp.asarray([[40.0, 42.0], [55.0, 50.0], [47.0, 45.0]])
    l0 = levels_of(jnp.asarray(img0), 0, m)
    tmpl = jax.vmap(lambda p: window_patch(l0.atlas, m, p, 15, channels=3))(pts)
    hinv = affine_template(tmpl)
    q = jnp.asarray(c + (np.asarray(pts) - c) @ a.T)  # where the points went
    d0 = jnp.zeros((3, 4))
    dis, D = affine_dissimilarity(
        tmpl, hinv, levels_of(jnp.asarray(img1), 0, m).atlas, q, d0, margin=m, iterations=6
    )
    # the bilinear samples of frame 1 err by about |I''| / 8 (1e-3 here), which moves D by about that over
    # |grad I| |w| (5e-3); no alignment (D = 0) would be off by 0.04
    np.testing.assert_allclose(np.asarray(D), np.tile((a - np.eye(2)).reshape(1, 4), (3, 1)), atol=1e-2)
    assert np.all(np.asarray(dis) < 0.05), dis
    dis_other, _ = affine_dissimilarity(
        tmpl, hinv, levels_of(jnp.asarray(other), 0, m).atlas, q, d0, margin=m, iterations=6
    )
    assert np.all(np.asarray(dis_other) > 0.5), dis_other


def test_affine_template_is_the_inverse_gauss_newton_matrix():
    """Against the matrix built column by column in NumPy and inverted by LAPACK (Baker & Matthews 2004,
    section 3.2: A = [T_u w_u, T_u w_v, T_v w_u, T_v w_v, T_u, T_v, T, 1])."""
    from sfm_jax.lucas_kanade import affine_template

    rng = np.random.default_rng(3)
    w = 7
    tmpl = rng.random((4, 3, w, w))
    off = np.arange(w) - (w - 1) / 2.0
    wv, wu = (x.reshape(-1) for x in np.meshgrid(off, off, indexing="ij"))
    expected = []
    for t in tmpl:
        i, tu, tv = (t[k].reshape(-1) for k in range(3))
        a = np.stack([tu * wu, tu * wv, tv * wu, tv * wv, tu, tv, i, np.ones_like(i)], axis=1)
        m = a.T @ a
        expected.append(np.linalg.inv(m + (1e-6 * np.trace(m) + 1e-12) * np.eye(8)))
    got = np.asarray(affine_template(jnp.asarray(tmpl)))
    # the regularized matrices have condition numbers up to 1e6: float64 inverses agree to 1e-9 relative
    scale = np.abs(np.stack(expected)).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(got / scale, np.stack(expected) / scale, atol=1e-9)


def test_sample_points_channels_samples_the_first_channels():
    from sfm_jax.lucas_kanade import sample_points

    rng = np.random.default_rng(0)
    stack = jnp.asarray(rng.random((3, 20, 30)))
    uv = jnp.asarray(rng.uniform(-2.0, 24.0, (5, 7, 2)))
    full = sample_points(stack, 3, uv, column=2)
    np.testing.assert_array_equal(np.asarray(sample_points(stack, 3, uv, column=2, channels=1)), full[:1])
    np.testing.assert_array_equal(np.asarray(sample_points(stack, 3, uv, column=2, channels=2)), full[:2])


# --------------------------------------------------------------------------------------------------
# hotel
# --------------------------------------------------------------------------------------------------


def _hotel_agreement(n):
    frames = _hotel_frames(n)
    kp = _hotel_keypoints()
    res = tracking.track(frames, kp, **HOTEL_SETTINGS)
    ref, idx, good = _hotel_reference(n)
    ours = res.pixels[:, idx[good]]
    err = np.linalg.norm(ours - ref[:, good], axis=-1)
    m = res.mask[:, idx[good]]
    return res, err[m], m


def test_hotel_agreement_short():
    res, err, m = _hotel_agreement(11)
    assert res.pixels.shape == (11, 555, 2)
    assert np.median(err) <= 0.18
    assert np.mean(err <= 1.0) >= 0.95
    assert m.mean() >= 0.95


@pytest.mark.slow
def test_hotel_agreement_51_frames_matches_opencv():
    """OpenCV calcOpticalFlowPyrLK (window 7, 2 levels): median 0.18 px, 95% within 1.0 px."""
    res, err, m = _hotel_agreement(51)
    assert np.median(err) <= 0.18
    assert np.mean(err <= 1.0) >= 0.95
    assert m.mean() >= 0.9


def _reconstruct_rms(tracks):
    """factorize (mask) -> section 7.1 rejection -> refine; the refined RMS in pixels per coordinate."""
    tn = tracks.normalized(fill=0.0)
    mask = jnp.asarray(tracks.mask)
    para = sj.factorize(tn, "paraperspective", mask=mask, throw=False)
    keep = np.asarray(sj.reject_outliers(tn, para, factor=2.0, mask=mask).keep)
    kept = tracks.select(points=keep)
    kn = kept.normalized(fill=0.0)
    km = jnp.asarray(kept.mask)
    para = sj.factorize(kn, "paraperspective", mask=km, throw=False)
    refined = sj.refine(kn, para, mask=km, throw=False)
    return float(refined.stats.rms) * tracks.focal, int((~keep).sum())


def _e2e(n):
    frames = _hotel_frames(n)
    res = tracking.track(frames, _hotel_keypoints(), **HOTEL_SETTINGS)
    ours = res.to_tracks(focal=sj.data.HOTEL_FOCAL_ASSUMED, principal_point=(255.0, 239.0))
    ref = sj.data.load_hotel().select(frames=np.arange(n))
    return _reconstruct_rms(ours), _reconstruct_rms(ref)


def test_end_to_end_hotel_short_factorization_is_as_good_as_the_reference_tracks():
    """Cheap version: 11 frames, the tracks seen in all of them, paraperspective after rejection."""
    frames = _hotel_frames(11)
    res = tracking.track(frames, _hotel_keypoints(), **HOTEL_SETTINGS)
    ours = res.to_tracks(focal=sj.data.HOTEL_FOCAL_ASSUMED, principal_point=(255.0, 239.0))
    ours = ours.select(points=ours.mask.all(axis=0))
    ref = sj.data.load_hotel().select(frames=np.arange(11))

    def rms(tracks):
        tn = tracks.normalized()
        para = sj.factorize(tn, "paraperspective", throw=False)
        keep = np.asarray(sj.reject_outliers(tn, para, factor=2.0).keep)
        kn = tracks.select(points=keep).normalized()
        para = sj.factorize(kn, "paraperspective", throw=False)
        pred = np.asarray(sj.project(para.points, para.rotations, para.positions, para.model))
        return float(np.sqrt(np.mean((pred - np.asarray(kn)) ** 2))) * tracks.focal

    assert ours.num_points >= 450
    assert rms(ours) <= rms(ref)


@pytest.mark.slow
def test_end_to_end_hotel_short_with_refine_and_mask():
    (ours, _), (ref, _) = _e2e(11)
    assert np.isfinite(ours)
    assert ours <= ref


@pytest.mark.slow
def test_end_to_end_hotel_51_frames_refined_rms_at_most_0433():
    (ours, dropped), (ref, _) = _e2e(51)
    assert ours <= 0.433, (ours, dropped)
    assert ours <= ref + 1e-6


# --------------------------------------------------------------------------------------------------
# gradients by the implicit function theorem
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("frames", [2, 3])
def test_gradient_wrt_intensities_matches_finite_differences(frames):
    # 3 frames: the last step reads its previous frame from the other half of the scan's two-frame atlas
    seq = tracking.homography_sequence(
        frames, (48, 40), noise=0.0, blur=1.0, step=(0.7, -0.4), rotation=0.5, zoom=1.0, tilt=0.0, seed=3
    )
    images = jnp.asarray(seq.images)  # float64
    pts = jnp.asarray([[20.0, 18.0], [27.5, 22.25], [16.0, 24.0]])
    opts = dict(
        window=9,
        levels=1,
        iterations=200,
        epsilon=1e-11,
        fb_threshold=None,
        max_dissimilarity=None,
        min_eigenvalue=1e-9,
    )
    weights = jnp.asarray([[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2]])

    def f(imgs):
        pix, _ = tracking.track_points(imgs, pts, **opts)
        return jnp.sum(pix[-1] * weights)

    g = jax.grad(f)(images)
    assert np.all(np.isfinite(np.asarray(g)))
    rng = np.random.default_rng(0)
    for _ in range(3):
        v = jnp.asarray(rng.standard_normal(images.shape))
        h = 1e-5
        fd = (f(images + h * v) - f(images - h * v)) / (2 * h)
        an = jnp.sum(g * v)
        np.testing.assert_allclose(float(an), float(fd), rtol=1e-4, atol=1e-7)

    # a constant image: the points are lost (status), the gradient stays finite
    flat = jnp.full_like(images, 0.5)
    pix, st = tracking.track_points(flat, pts, **opts)
    assert np.all(np.asarray(st[1]) == tracking.TrackStatus.LOST_EIGEN)
    g = jax.grad(lambda im: jnp.nansum(tracking.track_points(im, pts, **opts)[0]))(flat)
    assert np.all(np.isfinite(np.asarray(g)))


# --------------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------------


def test_bad_inputs_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="empty"):
        tracking.track([])
    with pytest.raises(ValueError, match="different sizes"):
        tracking.track([np.zeros((32, 32)), np.zeros((32, 40))])
    with pytest.raises(ValueError, match="at least 2 frames"):
        tracking.track(np.zeros((1, 32, 32)))
    with pytest.raises(ValueError, match="one image"):
        tracking.track(np.zeros((32, 32)))
    with pytest.raises(ValueError, match="colour"):
        tracking.track(np.zeros((3, 32, 32, 3)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        tracking.track(np.full((2, 32, 32), 7.0))
    with pytest.raises(ValueError, match=r"points"):
        tracking.track(np.zeros((2, 32, 32)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="window"):
        tracking.track(np.zeros((2, 32, 32)), np.zeros((3, 2)), window=1)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        tracking.track([tmp_path / "missing.png", tmp_path / "missing2.png"])


def test_points_outside_and_constant_images_get_a_status_not_nan(sequence):
    imgs = sequence.images.astype(np.float32)
    good = _corners(imgs[0])[:-3]
    pts = np.concatenate([good, [[-20.0, 10.0], [10.0, 1000.0], [np.nan, 3.0]]])
    res = tracking.track(imgs, pts, **SYN)
    assert res.pixels.shape == (20, len(pts), 2)
    assert np.all(res.status[0, -3:] == tracking.TrackStatus.LOST_OUT)
    assert np.all(np.isnan(res.pixels[:, -3:]))
    assert res.mask[0, :-3].all()
    flat = np.full_like(imgs, 0.3)
    res = tracking.track(flat, pts, **SYN)
    assert np.all(res.status[1, :-3] == tracking.TrackStatus.LOST_EIGEN)
    assert not res.mask[1:].any()
    assert not np.any(np.isnan(res.fb_error[1, :-3]) & ~np.isnan(res.min_eigenvalue[1, :-3]))
    res = tracking.track(flat, **SYN, max_features=60)  # no corners: no tracks, no crash
    assert res.num_points == 0


def test_options_object_and_fields_mean_the_same(sequence):
    pts = np.array([[40.0, 40.0], [80.0, 60.0]])
    images = sequence.images[:3].astype(np.float32)
    opts = tracking.TrackOptions(window=11, levels=1, fb_threshold=None)
    by_object = tracking.track(images, pts, options=opts)
    by_fields = tracking.track(images, pts, window=11, levels=1, fb_threshold=None)
    np.testing.assert_array_equal(by_object.pixels, by_fields.pixels)
    assert by_object.options == by_fields.options
    replaced = tracking.track(images, pts, options=opts, window=9)  # a field replaces the object's
    assert replaced.options.window == 9 and replaced.options.levels == 1
    with pytest.raises(ValueError, match="unknown options"):
        tracking.track(images, pts, windw=11)
    with pytest.raises(ValueError, match="TrackOptions"):
        tracking.track(images, pts, options={"window": 11})
