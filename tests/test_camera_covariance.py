"""sj.bundle.camera_covariance: first-order camera centre and orientation uncertainty, gauge fixed."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax.bundle import analyze, camera_covariance, synthetic_sequence
from sfm_jax.intrinsics import get_model

NOISE = 0.2  # px (small: the first-order covariance is exact only as the noise goes to 0)


def _scene(seed=0):
    truth, _ = synthetic_sequence(10, 60, camera_model="pinhole", intrinsics=[800.0, 0.0, 0.0], noise_px=0.0,
                                  seed=seed)
    return truth


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _dense_reference(problem, gauge, sigma):
    """Covariance of (delta, T) per camera from the dense Jacobian and the bordered (constrained) system."""
    m = get_model(problem.camera_model)
    C, P = problem.num_cameras, problem.num_points
    R0, T0, S0 = problem.rotations, problem.translations, problem.points
    K = problem.per_camera_intrinsics()

    def residuals(x):
        d, T, S = x[: 3 * C].reshape(C, 3), x[3 * C : 6 * C].reshape(C, 3), x[6 * C :].reshape(P, 3)
        # (I + [d]_x) R0: the same first derivative at d = 0 as exp([d]_x) R0, all the Jacobian needs
        z = 0 * d[:, 0]
        W = jnp.stack([jnp.stack([z, -d[:, 2], d[:, 1]], 1), jnp.stack([d[:, 2], z, -d[:, 0]], 1),
                       jnp.stack([-d[:, 1], d[:, 0], z], 1)], 1)
        R = R0 + W @ R0
        c, p = problem.camera_index, problem.point_index
        Xc = jnp.einsum("nij,nj->ni", R[c], S[p]) + T[c]
        k = K[c]
        u, v = m.project(Xc[:, 0], Xc[:, 1], Xc[:, 2], tuple(k[:, j] for j in range(k.shape[1])))
        return (jnp.stack([u, v], 1) - problem.observations).ravel()

    x0 = jnp.concatenate([jnp.zeros(3 * C), T0.ravel(), S0.ravel()])
    J = np.asarray(jax.jacfwd(residuals)(x0))
    H = J.T @ J
    t = np.asarray(problem.positions)
    R = np.asarray(R0)
    Jt = [np.concatenate([-R[c].T @ _skew(np.asarray(T0[c])), -R[c].T], axis=1) for c in range(C)]
    n = H.shape[0]
    G = np.zeros((n, 7))
    for c in range(C):
        if gauge == "cameras":
            tc = t[c] - t.mean(0)
            A = np.concatenate([np.eye(3), _skew(tc), tc[None]], axis=0)
        else:
            A = np.zeros((7, 3))
        rows = A @ Jt[c]
        if gauge == "first_camera" and c == 0:
            rows = np.zeros((7, 6))
            rows[:6] = np.eye(6)
        if gauge == "first_camera" and c == 1:
            u = (t[1] - t[0]) / np.linalg.norm(t[1] - t[0])
            rows = np.zeros((7, 6))
            rows[6] = u @ Jt[1]
        G[3 * c : 3 * c + 3] += rows[:, :3].T
        G[3 * C + 3 * c : 3 * C + 3 * c + 3] += rows[:, 3:].T
    B = np.block([[H, G], [G.T, np.zeros((7, 7))]])
    cov = sigma**2 * np.linalg.inv(B)[:n, :n]
    centers = []
    rots = []
    for c in range(C):
        idx = np.r_[3 * c : 3 * c + 3, 3 * C + 3 * c : 3 * C + 3 * c + 3]
        block = cov[np.ix_(idx, idx)]
        centers.append(Jt[c] @ block @ Jt[c].T)
        rots.append(block[:3, :3])
    return np.array(centers), np.array(rots)


@pytest.mark.parametrize("gauge", ["cameras", "first_camera"])
def test_camera_covariance_matches_the_dense_constrained_inverse(gauge):
    truth = _scene()
    cov = camera_covariance(truth, fixed=("f", "cx", "cy"), sigma=NOISE, gauge=gauge)
    centers, rots = _dense_reference(truth, gauge, NOISE)
    np.testing.assert_allclose(cov.center_cov, centers, rtol=1e-6, atol=1e-12 * np.abs(centers).max())
    np.testing.assert_allclose(cov.rotation_cov, rots, rtol=1e-6, atol=1e-12 * np.abs(rots).max())
    assert int(cov.rank_deficiency) == 7
    if gauge == "first_camera":
        np.testing.assert_allclose(cov.center_std[0], 0.0, atol=1e-9 * float(cov.center_std.max()))
    np.testing.assert_allclose(cov.centers, truth.positions)


def test_bad_options():
    truth = _scene()
    with pytest.raises(ValueError, match="gauge"):
        camera_covariance(truth, gauge="nope")


def _align(t, t_ref):
    """The similarity that best maps centres ``t`` onto ``t_ref`` (Umeyama), applied to ``t``."""
    mu, mu_r = t.mean(0), t_ref.mean(0)
    a, b = t - mu, t_ref - mu_r
    U, s, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    Q = U @ D @ Vt
    scale = np.trace(np.diag(s) @ D) / np.sum(a * a)
    return mu_r + scale * a @ Q.T


def _monte_carlo(truth, trials, seed=0):
    rng = np.random.default_rng(seed)
    clean = truth.observations
    lay = analyze(truth, pairs=True)
    errs = []
    for _ in range(trials):
        noisy = dataclasses.replace(truth, observations=clean + NOISE * rng.normal(size=clean.shape))
        res = sj.bundle_adjust(noisy, fixed=("f", "cx", "cy"), layout=lay,
                               options=sj.LMOptions(rtol=1e-10, xtol=1e-10), throw=False)
        t = np.asarray(res.problem.positions)
        errs.append(_align(t, np.asarray(truth.positions)) - np.asarray(truth.positions))
    return np.array(errs)  # (trials, C, 3)


def _compare(truth, trials):
    errs = _monte_carlo(truth, trials)
    cov = camera_covariance(truth, fixed=("f", "cx", "cy"), sigma=NOISE, gauge="cameras")
    predicted = np.sqrt(np.trace(np.asarray(cov.center_cov), axis1=1, axis2=2))  # RMS centre error
    observed = np.sqrt(np.mean(np.sum(errs**2, axis=2), axis=0))
    return np.abs(observed / predicted - 1)


@pytest.mark.slow
def test_camera_centre_covariance_matches_a_monte_carlo_of_the_adjustment():
    # 600 trials: the sampling error of an RMS over 3 x 600 squares is about 1.7 %; median over cameras
    rel = _compare(_scene(), 600)
    assert np.median(rel) <= 0.05, rel


def test_camera_centre_covariance_matches_a_small_monte_carlo():
    # 60 trials: sampling error about 5 % per camera; the median over the cameras within 15 %
    rel = _compare(_scene(), 60)
    assert np.median(rel) <= 0.15, rel
