"""Tests for sfm_jax.uniqueness (Hu & Ahuja 1994): every case, with and without 1 px noise."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sfm_jax as sj
from sfm_jax import uniqueness as U
from sfm_jax.rotations import rotation_from_axis_angle

J = np.diag([1.0, 1.0, -1.0])
MODES = ["exact", "noise_given", "noise_estimated"]


def rot(w):
    return np.asarray(rotation_from_axis_angle(jnp.asarray(w, dtype=jnp.float64)))


def Rz(a):
    return rot([0.0, 0.0, a])


def Ry(a):
    return rot([0.0, a, 0.0])


def observe(points, rotations, mode, seed=0):
    """Orthographic tracks of a scene; 1 px noise on a 512-pixel image that the object fills."""
    rng = np.random.default_rng(seed)
    Rs = np.stack(rotations)
    pos = np.stack([-(rng.normal(size=2) @ R[:2]) - 5.0 * R[2] for R in Rs])
    tracks = np.asarray(sj.project(jnp.asarray(points), jnp.asarray(Rs), jnp.asarray(pos), "orthographic"))
    focal_px = 512.0 / np.max(np.ptp(tracks, axis=1))
    sigma = 1.0 / focal_px
    if mode != "exact":
        tracks = tracks + sigma * rng.normal(size=tracks.shape)
    report = U.analyze(tracks, noise=sigma if mode == "noise_given" else None)
    return tracks, (0.0 if mode == "exact" else sigma), report


def truth_in_first_camera(points, rotations):
    """True points and rotations in the gauge of the solutions (first camera's axes, centroid origin)."""
    R0 = rotations[0]
    X = (points - points.mean(0)) @ R0.T
    return X, np.stack([R @ R0.T for R in rotations])


def check_reproduces(report, sigma):
    sols = report.solutions
    assert sols is not None and sols.count >= 1
    for field in (sols.rotations, sols.points, sols.positions, sols.residual):
        assert np.all(np.isfinite(np.asarray(field)))
    bound = 2.0 * sigma + 1e-10
    assert float(np.max(sols.residual)) <= bound
    assert float(np.max(sols.residual_alt)) <= bound
    R = np.asarray(sols.rotations)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(R[:, 0], np.broadcast_to(np.eye(3), R[:, 0].shape), atol=1e-9)  # gauge


def best_point_error(report, X_true):
    P = np.asarray(report.solutions.points)
    return min(float(np.sqrt(np.mean((Xk - X_true) ** 2))) for Xk in P)


def general_scene(seed=0, F=8, P=30):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (P, 3))
    return X, [np.eye(3)] + [rot(rng.normal(size=3) * 0.4) for _ in range(F - 1)]


def planar_scene(F, seed=0, P=24):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1.0, 1.0, (P, 2))
    X = np.c_[xy, 0.4 * xy[:, 0] - 0.3 * xy[:, 1]]
    if F == 3:  # a configuration whose four plane solutions are well separated (eq. 4.39 far from holding)
        return X, [np.eye(3), rot([0.464, -0.94, 0.175]), rot([-0.37, 0.358, -0.371])]
    axes = (
        [0.5, 0, 0],
        [0, 0.5, 0],
        [0.35, 0.35, 0.1],
        [-0.35, 0.25, 0.2],
        [0.1, -0.45, 0.3],
        [0.3, -0.2, -0.4],
    )
    return X, [np.eye(3)] + [rot(axes[f % len(axes)]) for f in range(F - 1)]


def collinear_scene(angles, F=9, seed=0, P=30):
    """Points on the plane y = 0, which contains every view's optical axis; rotations R_z(psi) R_y(theta)."""
    rng = np.random.default_rng(seed)
    xz = rng.uniform(-1.0, 1.0, (P, 2))
    X = np.c_[xz[:, 0], np.zeros(P), xz[:, 1]]
    return X, [Rz(rng.uniform(-1.0, 1.0)) @ Ry(angles[f % len(angles)]) for f in range(F)]


# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_general_mirror_pair(mode):
    X, Rs = general_scene()
    _, sigma, r = observe(X, Rs, mode)
    assert r.case == "general" and r.num_solutions == 2 and r.determined
    assert r.rank_W == 3 and r.rank_D == 6
    assert r.singular_values_D.shape == (6,)
    check_reproduces(r, sigma)
    R = np.asarray(r.solutions.rotations)
    S = np.asarray(r.solutions.points)
    np.testing.assert_allclose(R[1], J @ R[0] @ J, atol=1e-12)  # eq. (2.16)
    np.testing.assert_allclose(S[1], S[0] @ J, atol=1e-12)  # eq. (2.11)
    X_true, R_true = truth_in_first_camera(X, Rs)
    assert best_point_error(r, X_true) <= 10 * sigma + 1e-8
    k = int(np.argmin([np.abs(Rk - R_true).max() for Rk in R]))
    assert np.abs(R[k] - R_true).max() <= 20 * sigma + 1e-8
    if mode == "noise_estimated":
        assert r.noise_estimated and 0.8 * sigma <= r.noise <= 1.2 * sigma


@pytest.mark.parametrize("mode", MODES)
def test_two_distinct_views(mode):
    rng = np.random.default_rng(1)
    X = rng.uniform(-1.0, 1.0, (30, 3))
    Ra, Rb = np.eye(3), rot([0.5, 0.2, 0.0])
    Rs = [Rz(rng.uniform(-1.0, 1.0)) @ (Ra if f % 2 == 0 else Rb) for f in range(10)]
    _, sigma, r = observe(X, Rs, mode)
    assert r.case == "two_distinct_views" and r.num_solutions == math.inf and not r.determined
    assert r.rank_W == 3 and r.rank_D == 5
    check_reproduces(r, sigma)
    # The listed members of the family differ in shape: the data do not determine it.
    P = np.asarray(r.solutions.points)
    assert r.solutions.count >= 2 and np.abs(P[0] - P[-1]).max() > 100 * sigma + 1e-3


@pytest.mark.parametrize("mode", MODES)
def test_rotation_about_optical_axis(mode):
    rng = np.random.default_rng(2)
    X = rng.uniform(-1.0, 1.0, (30, 3))
    Rs = [Rz(0.2 * f) for f in range(8)]
    _, sigma, r = observe(X, Rs, mode)
    assert r.case == "rotation_about_optical_axis" and r.num_solutions == math.inf
    assert r.rank_W == 2 and r.num_rotation_solutions == 1
    check_reproduces(r, sigma)
    _, R_true = truth_in_first_camera(X, Rs)
    np.testing.assert_allclose(np.asarray(r.solutions.rotations[0]), R_true, atol=20 * sigma + 1e-9)


def true_plane_in_view(X, Rs, ref):
    Xc = (X - X.mean(0)) @ Rs[ref].T
    return np.linalg.lstsq(Xc[:, :2], Xc[:, 2], rcond=None)[0]


@pytest.mark.parametrize("mode", MODES)
def test_planar_three_views_four_solutions(mode):
    X, Rs = planar_scene(3)
    tracks, sigma, r = observe(X, Rs, mode)
    assert r.case == "planar" and r.rank_W == 2 and r.rank_C == 2
    assert r.num_solutions == 4  # C of rank 2, eq. (4.39) does not hold
    assert r.root_separation > r.threshold_root_separation and r.discriminant > 0
    assert r.num_rotation_solutions == 2
    check_reproduces(r, sigma)
    planes = np.asarray(r.solutions.plane)
    assert planes.shape == (4, 2)
    np.testing.assert_allclose(planes[1::2], -planes[0::2])  # mirror pairs
    l_true = true_plane_in_view(X, Rs, r.reference_frame)
    assert np.min(np.linalg.norm(planes - l_true, axis=1)) <= 50 * sigma + 1e-8
    X_true, _ = truth_in_first_camera(X, Rs)
    assert best_point_error(r, X_true) <= 20 * sigma + 1e-8
    # Any per-view choice between the two rotations of eq. (4.27) reproduces the data.
    sols = r.solutions
    mixed = np.asarray(sols.rotations[0]).copy()
    mixed[2] = np.asarray(sols.rotations_alt[0])[2]
    pred = np.einsum(
        "fpk,fik->fpi",
        np.asarray(sols.points[0])[None] - np.asarray(sols.positions[0])[:, None],
        mixed[:, :2],
    )
    pred = pred - pred.mean(1, keepdims=True) + tracks.mean(1, keepdims=True)
    assert np.sqrt(np.mean((pred - tracks) ** 2)) <= 2 * sigma + 1e-10
    assert np.abs(mixed[2] - np.asarray(sols.rotations[0])[2]).max() > 1e-3  # a genuinely different rotation


@pytest.mark.parametrize("mode", MODES)
def test_planar_many_views_two_solutions(mode):
    X, Rs = planar_scene(6, seed=3)  # C of rank 3 (F >= 4 distinct views)
    _, sigma, r = observe(X, Rs, mode)
    assert r.case == "planar" and r.rank_W == 2 and r.rank_C == 3
    assert r.num_solutions == 2 and r.num_rotation_solutions == 2
    check_reproduces(r, sigma)
    planes = np.asarray(r.solutions.plane)
    l_true = true_plane_in_view(X, Rs, r.reference_frame)
    assert np.min(np.linalg.norm(planes - l_true, axis=1)) <= 20 * sigma + 1e-8
    X_true, _ = truth_in_first_camera(X, Rs)
    assert best_point_error(r, X_true) <= 10 * sigma + 1e-8


def test_planar_rank_C_one_is_undetermined():
    # Two distinct views of a plane (frames alternate): C has rank 1, infinitely many planes.
    X, _ = planar_scene(6)
    Rs = [np.eye(3) if f % 2 == 0 else rot([0.5, -0.3, 0.2]) for f in range(6)]
    _, _, r = observe(X, Rs, "exact")
    assert r.case == "planar" and r.rank_C == 1 and r.num_solutions == math.inf
    check_reproduces(r, 0.0)


@pytest.mark.parametrize("mode", MODES)
def test_collinear_three_distinct_angles(mode):
    angles = [0.0, 0.35, 0.8]
    X, Rs = collinear_scene(angles)
    _, sigma, r = observe(X, Rs, mode)
    assert r.case == "collinear" and r.num_solutions == 2
    assert r.rank_Psi == 2 and r.rank_d == 3 and max(r.rank_w) == 1
    check_reproduces(r, sigma)
    theta = np.asarray(r.solutions.angles)
    np.testing.assert_allclose(theta[1], -theta[0])  # Theorem 5.1's mirror pair
    true = np.array([angles[f % 3] for f in range(9)]) - angles[0]
    err = min(np.abs(np.angle(np.exp(1j * (t - s * true)))).max() for t in theta for s in (1, -1))
    assert err <= 50 * sigma + 1e-8
    X_true, _ = truth_in_first_camera(X, Rs)
    assert best_point_error(r, X_true) <= 20 * sigma + 1e-8


@pytest.mark.parametrize("mode", MODES)
def test_collinear_two_distinct_angles(mode):
    X, Rs = collinear_scene([0.0, 0.5])
    _, sigma, r = observe(X, Rs, mode)
    assert r.case == "collinear" and r.num_solutions == math.inf
    assert r.rank_Psi == 2 and r.rank_d == 2
    check_reproduces(r, sigma)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("collinear", [False, True])
def test_no_motion(mode, collinear):
    rng = np.random.default_rng(4)
    X = rng.uniform(-1.0, 1.0, (30, 3))
    if collinear:
        X[:, 1] = 0.0
    _, sigma, r = observe(X, [np.eye(3)] * 6, mode)
    assert r.case == "no_motion" and r.num_solutions == math.inf
    assert r.motion <= r.threshold_motion
    if collinear:
        assert r.rank_Psi == 1
    check_reproduces(r, sigma)


@pytest.mark.parametrize("mode", MODES)
def test_points_on_a_line_undetermined(mode):
    rng = np.random.default_rng(5)
    t = rng.uniform(-1.0, 1.0, 30)
    X = np.c_[0.8 * t, np.zeros(30), 0.6 * t]
    Rs = [Rz(rng.uniform(-1.0, 1.0)) @ Ry(0.3 * f) for f in range(8)]
    _, sigma, r = observe(X, Rs, mode)
    assert r.case == "undetermined" and r.num_solutions == math.inf and r.rank_Psi == 1
    check_reproduces(r, sigma)


@pytest.mark.parametrize("shape", [(1, 10, 2), (5, 2, 2), (1, 1, 2)])
def test_insufficient_data(shape):
    tracks = np.random.default_rng(0).normal(size=shape)
    r = U.analyze(tracks)
    assert r.case == "insufficient_data" and r.num_solutions == math.inf and r.solutions is None
    assert not r.determined
    assert "insufficient_data" in r.summary()


@pytest.mark.parametrize(
    "tracks, kwargs, match",
    [
        (np.zeros((4, 10)), {}, r"shape \(F, P, 2\)"),
        (np.zeros((4, 10, 3)), {}, r"shape \(F, P, 2\)"),
        (np.zeros((0, 10, 2)), {}, r"F >= 1"),
        (np.full((4, 10, 2), np.nan), {}, "finite"),
        (np.ones((4, 10, 2)), {}, "distinct points"),
        (np.ones((4, 10, 2), dtype=complex), {}, "real"),
        (np.random.default_rng(0).normal(size=(4, 10, 2)), {"noise": -1.0}, "noise"),
        (np.random.default_rng(0).normal(size=(4, 10, 2)), {"rtol": float("nan")}, "rtol"),
        (np.random.default_rng(0).normal(size=(4, 10, 2)), {"noise": "abc"}, "noise"),
    ],
)
def test_invalid_input(tracks, kwargs, match):
    with pytest.raises(ValueError, match=match):
        U.analyze(tracks, **kwargs)


def test_traced_input_is_rejected():
    with pytest.raises(ValueError, match="host-level"):
        jax.jit(lambda t: U.analyze(t).rank_W)(jnp.zeros((4, 10, 2)))


def test_rtol_mode_and_summary():
    X, Rs = general_scene(seed=6)
    tracks, _, _ = observe(X, Rs, "exact")
    r = U.analyze(tracks, rtol=1e-6)
    assert r.case == "general" and r.rtol == 1e-6 and r.noise is None
    text = r.summary()
    for needle in ("general", "rank W = 3", "rank D = 6", "solutions: 2"):
        assert needle in text
    # Summaries of the other cases are printable too.
    for X2, R2 in (planar_scene(3), collinear_scene([0.0, 0.4, 0.9])):
        text = U.analyze(observe(X2, R2, "exact")[0]).summary()
        assert "rank W = 2" in text and "\n" in text


def test_jittable_helpers():
    X, Rs = general_scene(seed=7, F=5)
    tracks, _, _ = observe(X, Rs, "exact")
    W = U.registered_matrix(sj.measurement_matrix(jnp.asarray(tracks)))
    D = jax.jit(U.D_from_measurements)(W)
    assert D.shape == (15, 6)
    s = jnp.linalg.svd(D, compute_uv=False)
    assert int(jax.jit(lambda s: U.numerical_rank(s, rtol=1e-8))(s)) == 6
    sW = jnp.linalg.svd(W, compute_uv=False)
    assert int(U.numerical_rank(sW, noise=1e-6, shape=W.shape)) == 3
    assert int(U.numerical_rank(sW)) == 3
    with pytest.raises(ValueError, match="shape"):
        U.rank_threshold(sW, noise=1e-3)
    # The errata's D rows express eq. (3.8): D e(P) = B for P = A A^T with M = L A.
    from sfm_jax.uniqueness._matrices import _factor3

    L, _, _ = _factor3(W)
    M = np.concatenate([np.asarray(Rs)[:, 0], np.asarray(Rs)[:, 1]], axis=0)
    A = np.linalg.lstsq(np.asarray(L), M, rcond=None)[0]
    P = A @ A.T
    e = P[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    np.testing.assert_allclose(np.asarray(D) @ e, np.tile([1.0, 1.0, 0.0], 5), atol=1e-10)
    # C and d under jit.
    Cm, delta = jax.jit(U.C_matrix)(jnp.stack([jnp.eye(2), 0.9 * jnp.eye(2)]))
    np.testing.assert_allclose(Cm[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(delta[1], 0.19**2 * -1.0 + 0.0, atol=1e-12)
    assert jax.jit(U.d_matrix)(jnp.ones((4, 2))).shape == (4, 3)


@settings(max_examples=10)
@given(seed=st.integers(0, 10_000), F=st.integers(4, 8))
def test_general_scenes_property(seed, F):
    X, Rs = general_scene(seed=seed, F=F, P=12)
    # Make sure the views are distinct: the last rotation is 0.5 rad about an in-plane axis.
    Rs[-1] = rot([0.5, 0.1, 0.0])
    _, _, r = observe(X, Rs, "exact", seed=seed)
    assert r.case == "general" and r.num_solutions == 2
    check_reproduces(r, 0.0)
    X_true, _ = truth_in_first_camera(X, Rs)
    assert best_point_error(r, X_true) <= 1e-8


def test_float32_input_keeps_dtype():
    X, Rs = general_scene(seed=8)
    tracks, sigma, _ = observe(X, Rs, "noise_given")
    r = U.analyze(tracks.astype(np.float32), noise=sigma)
    assert r.case == "general" and r.solutions.points.dtype == jnp.float32
    assert float(np.max(r.solutions.residual)) <= 2 * sigma


def test_small_and_perspective_inputs():
    # Four non-coplanar points in four views: the smallest general problem (noise not estimable: rtol used).
    X, Rs = general_scene(seed=9, F=4, P=4)
    r = observe(X, Rs, "exact")[2]
    assert r.case == "general" and r.rtol == U.DEFAULT_RTOL and not r.noise_estimated
    # Two frames never determine the motion (rank D <= 5).
    assert observe(*general_scene(seed=9, F=2), "exact")[2].case == "two_distinct_views"
    # Close-range perspective data are not rank 3 within 1 px: said so in the notes.
    X, Rs = general_scene(seed=10)
    Rs = np.stack(Rs)
    tr = np.asarray(sj.project(jnp.asarray(X), jnp.asarray(Rs), jnp.asarray(-4.0 * Rs[:, 2]), "perspective"))
    r = U.analyze(tr, noise=1.0 / 512)
    assert r.rank_W > 3 and any("not rigid orthographic" in n for n in r.notes)
