"""Images to cameras (sfm_jax.images_to_cameras): the search kernel, loop closure, keypoints, order, pipeline.

The kernels are scored against the forward model of a rendered turntable (a textured box seen from known
orbiting cameras, sfm_jax.tracking.turntable_sequence): the true pixels of points on its visible faces.
"""

from __future__ import annotations

import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax import tracking
from sfm_jax.images_to_cameras._keypoints import refine_keypoints
from sfm_jax.images_to_cameras._order import order_by_similarity, sequence_breaks
from sfm_jax.images_to_cameras._patches import align_affine, frame_stacks, sample_windows
from sfm_jax.images_to_cameras._reobserve import merge_tracks, reobserve

MARGIN = 24


def _surface_points(seq, n, rng):
    """Points ``(n, 3)`` on the box faces, their pixels, ``(F, n)`` well seen and ``(F, n)`` visible."""
    a = seq.half_extents
    axis = rng.integers(0, 3, n)
    side = rng.choice([-1.0, 1.0], n)
    p = rng.uniform(-0.8, 0.8, (n, 3)) * a
    p[np.arange(n), axis] = side * a[axis]
    normal = np.zeros((n, 3))
    normal[np.arange(n), axis] = side
    facing = np.einsum("pi,fpi->fp", normal, seq.positions[:, None] - p[None]) > 0
    px = seq.project(p)
    h, w = seq.images.shape[1:]
    inside = (px[..., 0] > 12) & (px[..., 0] < w - 13) & (px[..., 1] > 12) & (px[..., 1] < h - 13)
    # keep points seen at a grazing angle out: their windows are too distorted to be found
    ray = seq.positions[:, None] - p[None]
    cos = np.einsum("pi,fpi->fp", normal, ray) / np.linalg.norm(ray, axis=-1)
    return p, px, facing & inside & (cos > 0.5), facing & inside


def _K(seq):
    cx, cy = seq.principal_point
    K = np.array([[seq.focal, 0.0, cx], [0.0, seq.focal, cy], [0.0, 0.0, 1.0]])
    return np.broadcast_to(K, (len(seq.images), 3, 3)).copy()


@pytest.fixture(scope="module")
def seq():
    return tracking.turntable_sequence(12, (200, 150), step_deg=10.0, focal=300.0, noise=0.002, seed=3)


def test_align_affine_recovers_a_known_shift(seq):
    """A window aligned 1.3 px away from where it was cut out comes back to the true position."""
    stacks = frame_stacks(seq.images, MARGIN)
    q = np.array([[100.0, 75.0], [90.3, 70.6], [110.2, 80.1]])
    tpl = sample_windows(stacks, np.zeros(3, int), q, margin=MARGIN, window=15)
    pos, D, ncc = align_affine(tpl, stacks[0], q + [1.3, -0.9], margin=MARGIN)
    np.testing.assert_allclose(pos, q, atol=0.02)
    assert np.all(ncc > 0.999) and np.all(np.abs(D) < 0.01)


def test_sample_windows_derivatives_are_those_of_the_warped_window(seq):
    """The derivative channels equal central differences of the intensity window, warped by D."""
    stacks = frame_stacks(seq.images, MARGIN)
    q = np.array([[100.0, 75.0], [80.4, 60.7]])
    D = np.array([[0.08, -0.05, 0.03, -0.1], [0.0, 0.12, -0.07, 0.04]])
    t = sample_windows(stacks, np.array([2, 5]), q, D, margin=MARGIN, window=9)
    h = 0.05  # the window coordinates shifted by +-h along u (v): q + (I + D)(w + h e_u)
    for k, col in ((1, 0), (2, 1)):
        dq = h * (np.eye(2)[col] + D.reshape(2, 2, 2)[:, :, col])
        plus = sample_windows(stacks, np.array([2, 5]), q + dq, D, margin=MARGIN, window=9)[:, 0]
        minus = sample_windows(stacks, np.array([2, 5]), q - dq, D, margin=MARGIN, window=9)[:, 0]
        fd = (plus - minus) / (2 * h)
        # the Scharr derivative is a smoothed one: compare where the window is smooth enough
        assert np.corrcoef(fd.ravel(), t[:, k].ravel())[0, 1] > 0.95


def test_reobserve_finds_points_at_their_true_pixels(seq):
    """Points observed only in their first two visible frames are found in the others, at the projection."""
    rng = np.random.default_rng(0)
    S, px, vis, seen = _surface_points(seq, 200, rng)
    first = np.cumsum(vis, axis=0)
    mask = vis & (first <= 2)
    pixels = np.where(mask[..., None], px, np.nan)
    stacks = frame_stacks(seq.images, MARGIN)
    # the cameras and points are true; the search starts at their projections
    out, new, cand, added = reobserve(
        stacks, pixels, mask, _K(seq), seq.rotations, seq.positions, S, mask.sum(0) >= 2, margin=MARGIN
    )
    gained = new & ~mask
    assert added == int(gained.sum()) and added > 0.5 * int((vis & ~mask).sum())
    assert not np.any(gained & ~seen), "found where the point is not visible"
    err = np.linalg.norm(out[gained] - px[gained], axis=-1)
    assert np.median(err) < 0.1 and np.max(err) < 2.0


def test_merge_tracks_joins_one_point_split_in_two():
    """Columns at one pixel in a frame and consistent elsewhere merge; a conflicting one does not."""
    F = 5
    pix = np.full((F, 3, 2), np.nan)
    mask = np.zeros((F, 3), bool)
    pix[0:3, 0] = [[10.0, 10.0], [12.0, 10.0], [14.0, 10.0]]
    pix[2:5, 1] = [[14.3, 10.0], [16.0, 10.0], [18.0, 10.0]]  # the same point, from frame 2 on
    pix[1:3, 2] = [[12.2, 10.0], [14.1, 14.0]]  # near column 0 in frame 1, far in frame 2
    mask[:] = np.isfinite(pix[..., 0])
    out, m, merged = merge_tracks(pix, mask, radius=0.5)
    assert merged == 1
    np.testing.assert_array_equal(m[:, 0], np.ones(F, bool))
    assert not m[:, 1].any() and m[:, 2].sum() == 2
    np.testing.assert_allclose(out[4, 0], [18.0, 10.0])


def test_refine_keypoints_moves_noisy_observations_towards_the_truth(seq):
    """Observations displaced by 0.4 px noise move to the true pixels (median), the reference held fixed."""
    rng = np.random.default_rng(1)
    S, px, vis, _ = _surface_points(seq, 150, rng)
    keep = vis.sum(0) >= 3
    S, px, vis = S[keep], px[:, keep], vis[:, keep]
    ref = np.argmax(vis, axis=0)  # the first visible frame: exact
    noisy = px + 0.4 * rng.standard_normal(px.shape)
    noisy[ref, np.arange(len(ref))] = px[ref, np.arange(len(ref))]
    pixels = np.where(vis[..., None], noisy, np.nan)
    stacks = frame_stacks(seq.images, MARGIN)
    out, info = refine_keypoints(stacks, pixels, vis, ref, margin=MARGIN)
    others = vis.copy()
    others[ref, np.arange(len(ref))] = False
    moved = others & (np.linalg.norm(out - noisy, axis=-1) > 0)
    assert info.moved == moved.sum() > 0.7 * others.sum()
    before = np.median(np.linalg.norm((noisy - px)[moved], axis=-1))
    after = np.median(np.linalg.norm((out - px)[moved], axis=-1))
    assert after < 0.3 * before


def test_order_by_similarity_restores_a_shuffled_sequence_with_turned_frames(seq):
    """Shuffled frames, two of them upside down, come back in order (or reversed), the turned ones named."""
    rng = np.random.default_rng(2)
    perm = rng.permutation(len(seq.images))
    frames = seq.images[perm].copy()
    turned = np.zeros(len(frames), bool)
    turned[[3, 7]] = True
    frames[turned] = frames[turned][:, ::-1, ::-1]
    order, found = order_by_similarity(frames)
    back = perm[order]
    assert list(back) in (list(range(12)), list(range(11, -1, -1)))
    np.testing.assert_array_equal(found, turned)


def test_sequence_breaks_names_an_upside_down_neighbour(seq):
    frames = seq.images.copy()
    frames[5] = frames[5][::-1, ::-1]
    common = np.full(len(frames) - 1, 100)
    breaks = sequence_breaks(frames, common)
    assert any("5 looks turned upside down" in b for b in breaks)
    assert sequence_breaks(seq.images, common) == []
    assert "only 3 features" in sequence_breaks(seq.images, np.r_[common[:-1], 3])[0]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(intrinsics=np.eye(2)), "intrinsics"),
        (dict(intrinsics=np.array([[1.0, 0, 0], [0.5, 1, 0], [0, 0, 1]])), "upper triangular"),
        (dict(order="random"), "order"),
        (dict(reobserve_rounds=-1), "reobserve_rounds"),
    ],
)
def test_bad_arguments_raise_naming_them(seq, kwargs: dict, match):
    with pytest.raises(ValueError, match=match):
        sj.reconstruct_images(seq.images[:4], **kwargs)


def test_two_frames_are_too_few():
    with pytest.raises(ValueError, match="at least 3 frames"):
        sj.reconstruct_images(np.zeros((2, 40, 40)))


@pytest.mark.slow
def test_loop_closure_lowers_the_camera_error_on_a_full_ring():
    """A full ring: re-observation ties the end to the start, and the camera errors drop (with vs without)."""
    ring = tracking.turntable_sequence(24, (240, 180), step_deg=15.0, seed=1)
    errs = {}
    for name, rounds in (("open", 0), ("closed", 4)):
        r = sj.reconstruct_images(
            ring.images, intrinsics=_K(ring)[0], reobserve_rounds=rounds, keypoints=False
        )
        assert r.registered.all()
        errs[name] = tracking.camera_errors(
            r.rotations, r.positions, ring.rotations, ring.positions, ring.scene_size
        )
    assert errs["closed"]["position"] < 0.7 * errs["open"]["position"]
    assert errs["closed"]["rotation_deg"] < errs["open"]["rotation_deg"]


@pytest.mark.slow
def test_self_calibration_recovers_the_focal_length_of_a_rendered_ring():
    """Without intrinsics the focal length of a rendered full ring comes back within four of its reported
    first-order standard deviations, and that deviation is small (the ring determines the focal length)."""
    ring = tracking.turntable_sequence(24, (240, 180), step_deg=15.0, seed=1)
    r = sj.reconstruct_images(ring.images, keypoints=False)
    assert r.registered.all()
    assert 0 < r.focal_std < 0.01 * ring.focal
    assert abs(r.focal - ring.focal) < 4 * r.focal_std
    e = tracking.camera_errors(r.rotations, r.positions, ring.rotations, ring.positions, ring.scene_size)
    assert e["position"] < 0.03


def _write_ring(folder, seq):
    from PIL import Image

    folder.mkdir()
    for f, img in enumerate(seq.images):
        Image.fromarray(np.round(255 * img).astype(np.uint8)).save(folder / f"frame_{f:02d}.png")


@pytest.mark.slow
def test_cli_reconstructs_cameras_from_a_folder_of_images(tmp_path, capsys):
    """``sfm-jax reconstruct FOLDER --focal F`` writes cameras close to the truth, and names every output."""
    import json

    from sfm_jax.cli import main

    ring = tracking.turntable_sequence(10, (200, 150), step_deg=8.0, focal=300.0, seed=4)
    _write_ring(tmp_path / "frames", ring)
    out = tmp_path / "rec"
    code = main(["reconstruct", str(tmp_path / "frames"), "--focal", "300", "--out", str(out), "--quiet"])
    assert code == 0
    assert "10 of 10 frames registered" in capsys.readouterr().out
    cams = json.loads((out / "cameras.json").read_text())["cameras"]
    R = np.array([c["R"] for c in cams])
    pos = np.array([c["position"] for c in cams])
    err = tracking.camera_errors(R, pos, ring.rotations, ring.positions, ring.scene_size)
    assert err["position"] < 0.02 and err["rotation_deg"] < 1.0
    assert {p.name for p in out.iterdir()} == {"cameras.json", "points.npz", "tracks.csv", "summary.txt"}


@pytest.mark.slow
def test_cli_names_frames_that_are_not_a_sequence(tmp_path, capsys):
    from sfm_jax.cli import main

    ring = tracking.turntable_sequence(6, (200, 150), step_deg=8.0, focal=300.0, seed=4)
    ring = ring.__class__(
        images=np.concatenate([ring.images[:3], ring.images[3:, ::-1, ::-1]]),
        rotations=ring.rotations,
        positions=ring.positions,
        half_extents=ring.half_extents,
        focal=ring.focal,
    )
    _write_ring(tmp_path / "frames", ring)
    code = main(["reconstruct", str(tmp_path / "frames"), "--focal", "300", "--out", str(tmp_path / "o")])
    assert code != 0
    assert "2 and 3: 3 looks turned upside down" in capsys.readouterr().err


def test_normalisation_by_K_inverse_handles_skew_and_an_outside_principal_point():
    """``_normalize`` equals ``K^-1 (u, v, 1)`` for a K with skew and its principal point off the image."""
    from sfm_jax.images_to_cameras._pipeline import _normalize

    K = np.array([[800.0, 12.5, -250.0], [0.0, 790.0, 900.0], [0.0, 0.0, 1.0]])
    uv = np.random.default_rng(0).uniform(0, 640, (20, 2))
    h = np.linalg.solve(K, np.c_[uv, np.ones(20)].T).T
    np.testing.assert_allclose(_normalize(uv, K), h[:, :2] / h[:, 2:], rtol=1e-12, atol=1e-12)


def test_a_turned_frame_projects_like_the_turned_image():
    """Turning a frame by 180 degrees: pixel (W-1-u, H-1-v) is K' diag(-1, -1, 1) R's projection."""
    from sfm_jax.images_to_cameras._pipeline import _turn_K
    from sfm_jax.images_to_cameras._reobserve import project_pixels

    W, H = 320, 240
    K = np.array([[300.0, 4.0, 150.0], [0.0, 310.0, 130.0], [0.0, 0.0, 1.0]])
    R = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)
    c = np.array([0.1, -0.2, -5.0])
    S = np.random.default_rng(2).normal(size=(10, 3)) * 0.5 + c + 5 * R[2]  # in front of the camera
    px, _ = project_pixels(K[None], R[None], c[None], S)
    turned, _ = project_pixels(_turn_K(K, W, H)[None], (np.diag([-1.0, -1.0, 1.0]) @ R)[None], c[None], S)
    np.testing.assert_allclose(turned[0], np.stack([W - 1 - px[0, :, 0], H - 1 - px[0, :, 1]], -1), atol=1e-9)


@pytest.mark.slow
def test_temple_ring_cameras_with_the_calibration_given():
    """templeRing, per-view K: well inside the errors of track + reconstruct_robust (2.67%, 0.74 deg).

    The bounds lie between those and the measured figures (benchmarks/results/images_to_cameras.md), with
    room for the run-to-run differences of the tracker's float32 arithmetic across CPUs.
    """
    from helpers import load_temple_ring

    images, cams = load_temple_ring()
    Kp = cams["K"]
    K = np.zeros((len(Kp), 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = Kp[:, 0], Kp[:, 1], Kp[:, 2], Kp[:, 3], 1.0
    r = sj.reconstruct_images(images, intrinsics=K)
    assert r.registered.all()
    e = tracking.camera_errors(r.rotations, r.positions, cams["R"], cams["positions"], cams["scene_size"])
    assert e["position"] < 0.012 and e["rotation_deg"] < 0.45
    assert r.stages[-1].rms_px < 1.0


def test_close_pairs_agree_with_all_distances():
    from sfm_jax.images_to_cameras._reobserve import _close_pairs

    xy = np.random.default_rng(0).uniform(0, 60, (800, 2))
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    i, j = np.nonzero(np.triu(d <= 1.0, 1))
    assert {tuple(sorted(p)) for p in _close_pairs(xy, 1.0)} == set(zip(i.tolist(), j.tolist(), strict=True))


def _look_at_ring(F, step_deg, distance):
    """Rotations ``(F, 3, 3)`` and centres ``(F, 3)`` of cameras on a ring about the y axis (down), each
    looking at the origin."""
    a = np.radians(np.arange(F) * step_deg)
    pos = np.stack([distance * np.sin(a), np.full(F, -1.0), -distance * np.cos(a)], -1)
    z = -pos / np.linalg.norm(pos, axis=1, keepdims=True)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], 1), pos


def _ring_tracks(seed, P, f_true, pp, F=18):
    """A closed ring of ``F`` cameras looking at ``P`` points in a cube, with short tracks (6 consecutive
    frames each, as a tracker gives) and 0.3 px of noise: ``(K, R, positions, points, pixels, mask)``."""
    from sfm_jax.images_to_cameras._reobserve import project_pixels

    rng = np.random.default_rng(seed)
    R, pos = _look_at_ring(F, 20.0, 6.0)
    S = rng.uniform(-1.0, 1.0, (P, 3))
    K = np.broadcast_to(np.array([[f_true, 0, pp[0]], [0, f_true, pp[1]], [0, 0, 1.0]]), (F, 3, 3))
    px, z = project_pixels(K, R, pos, S)
    assert np.all(z > 0)
    start = rng.integers(0, F, P)
    mask = ((np.arange(F)[:, None] - start[None]) % F) < 6
    pix = np.where(mask[..., None], px + 0.3 * rng.standard_normal(px.shape), np.nan)
    return K, R, pos, S, pix, mask


def test_the_free_focal_length_is_shared_and_recovered_within_its_sigma():
    """Adjusting with the focal length free (one for all frames, principal point fixed) from 20% too low
    recovers it within four first-order standard deviations, and every frame's K follows."""
    from sfm_jax.bundle import intrinsics_covariance
    from sfm_jax.images_to_cameras._pipeline import _State

    F, f_true, pp = 18, 500.0, (159.5, 119.5)
    K, R, pos, S, pix, mask = _ring_tracks(0, 400, f_true, pp)
    K0 = K.copy()
    K0[:, 0, 0] = K0[:, 1, 1] = 0.8 * f_true
    st = _State(pix, mask, K0, R, pos, S)
    res = st.solve_focal("huber")
    cov = intrinsics_covariance(res.problem, shared_intrinsics=True, fixed=("cx", "cy"))
    f_hat, sigma = float(np.asarray(cov.values)[0]), float(np.asarray(cov.std)[0])
    assert 0 < sigma < 0.01 * f_true
    assert abs(f_hat - f_true) < 4 * sigma
    np.testing.assert_allclose(st.K[:, 0, 0], f_hat, rtol=1e-12)
    np.testing.assert_allclose(st.K[:, 1, 1], f_hat, rtol=1e-12)
    np.testing.assert_allclose(st.K[:, :2, 2], np.broadcast_to(pp, (F, 2)), rtol=1e-12)


@pytest.mark.slow
def test_the_reconstruction_is_repeated_until_the_free_focal_length_settles():
    """From a first focal length 30% too low, stage 3 reconstructs again at the focal length reached until
    it stops moving, and ends within four first-order standard deviations of the truth."""
    from sfm_jax.images_to_cameras._pipeline import REFOCUS_TOLERANCE, _focal_and_std, _reconstruct

    f_true = 500.0
    K, _, _, _, pix, mask = _ring_tracks(1, 300, f_true, (159.5, 119.5))
    K0 = K.copy()
    K0[:, 0, 0] = K0[:, 1, 1] = 0.7 * f_true
    st, res, _, focals = _reconstruct(pix, mask, K0, "huber", 2.0, free=True)
    f_hat, sigma = _focal_and_std(res)
    assert len(focals) >= 3 and focals[0] == 0.7 * f_true
    assert abs(focals[-1] - focals[-2]) <= REFOCUS_TOLERANCE * focals[-1]
    assert 0 < sigma < 0.01 * f_true
    assert abs(f_hat - f_true) < 4 * sigma
    np.testing.assert_allclose(st.K[:, 0, 0], focals[-1], rtol=1e-12)
