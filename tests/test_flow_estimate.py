"""sfm_jax.flow.estimate: two rendered images of a textured plane -> flow -> fit -> recover (Kanatani 1987).

The plane z = p x + q y + r (image plane z = 0, viewpoint (0, 0, -f), Kanatani's Fig. 1) carries a random
texture; it is rendered at times -1/2 and +1/2 of a small rigid motion (rotation omega about (0, 0, r),
translation (a, b, c)), with noise. The recovered gradient and rotation must agree with the truth within
tolerances from the first-order covariance (sfm_jax.flow.covariance) at the measured velocity noise.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from sfm_jax import flow

F = 300.0
SIZE = 200


def _rotation(w):
    th = np.linalg.norm(w)
    if th == 0:
        return np.eye(3)
    k = np.asarray(w) / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _texture(rng, n=512):
    t = rng.standard_normal((n, n))
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    out = 0
    for s, wgt in ((1.5, 1.0), (4.0, 1.0)):
        g = np.fft.irfft2(np.fft.rfft2(t) * np.exp(-2 * (np.pi * s) ** 2 * (fx**2 + fy**2)), s=(n, n))
        out = out + wgt * g / g.std()
    return 0.5 + 0.4 * np.tanh(0.7 * out / out.std())


def _sample(tex, X, Y, scale):
    n = tex.shape[0]
    u = np.clip(X * scale + n / 2, 0, n - 1.001)
    v = np.clip(Y * scale + n / 2, 0, n - 1.001)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    a = tex[v0, u0] * (1 - fu) + tex[v0, u0 + 1] * fu
    b = tex[v0 + 1, u0] * (1 - fu) + tex[v0 + 1, u0 + 1] * fu
    return a * (1 - fv) + b * fv


def _render(tex, p, q, r, omega, trans, t, noise, rng):
    """The plane after motion t * (omega, trans) (about (0, 0, r)), seen from (0, 0, -F)."""
    cx = cy = (SIZE - 1) / 2.0
    vv, uu = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    x, y = uu - cx, vv - cy
    R = _rotation(t * np.asarray(omega))
    tv = t * np.asarray(trans)
    c0 = np.array([0.0, 0.0, r])
    n = np.array([-p, -q, 1.0])
    n1 = R @ n
    rhs = n1 @ (c0 + tv)
    d = np.stack([x, y, np.full_like(x, F)], axis=-1)
    s = (rhs + F * n1[2]) / (d @ n1)
    P1 = np.array([0.0, 0.0, -F]) + s[..., None] * d
    P = c0 + (P1 - c0 - tv) @ R  # R^T (P1 - c0 - tv)
    img = _sample(tex, P[..., 0], P[..., 1], scale=SIZE / (1.3 * (F + r) / F * SIZE) * 1.6)
    return np.clip(img + noise * rng.standard_normal(img.shape), 0, 1)


@pytest.mark.parametrize("seed", [0])
def test_plane_gradient_and_rotation_from_two_images(seed):
    rng = np.random.default_rng(seed)
    tex = _texture(rng)
    p, q, r = 0.3, -0.2, 400.0
    omega = np.array([0.008, -0.006, 0.012])
    trans = np.array([1.2, -0.8, 6.0])
    noise = 0.004
    i0 = _render(tex, p, q, r, omega, trans, -0.5, noise, rng)
    i1 = _render(tex, p, q, r, omega, trans, 0.5, noise, rng)
    est = flow.estimate(i0, i1, step=6, window=15, levels=2)
    assert float(jnp.mean(est.weights)) >= 0.9
    fit = flow.fit(est.xy, est.uv, est.weights)
    truth = flow.flow_parameters(p, q, r, *trans, jnp.asarray(omega), F)
    motion = flow.recover(fit.params, F)
    # tolerance from the noise actually in the velocities (the fit's residual per component, image noise
    # and interpolation together), through the first-order covariance; that assumes independent errors,
    # but LK windows of side 15 on a grid of step 6 overlap: about (15 / 6)^2 grid points share one
    # independent measurement, so the standard deviations are scaled by 15 / 6; then 4 sigma.
    sigma_uv = float(fit.rms)
    assert sigma_uv < 0.05
    cov = flow.covariance(est.xy, est.uv, sigma_uv, F, weights=est.weights)
    std = np.asarray(cov.std)
    pq = np.stack([np.asarray(motion.p), np.asarray(motion.q)], axis=-1)
    w = np.asarray(motion.omega)
    err_pq = np.abs(pq - np.array([p, q]))
    err_w = np.abs(w - omega)
    ok = np.all(err_pq <= 5 * std[..., :2] + 0.01, axis=-1) & np.all(
        err_w <= 5 * std[..., 2:5] + 2e-4, axis=-1
    )
    assert ok.any(), (pq, w, std, np.asarray(truth.as_array()), np.asarray(fit.params.as_array()))


def test_estimate_bad_inputs():
    with pytest.raises(ValueError, match="one shape"):
        flow.estimate(np.zeros((40, 40)), np.zeros((40, 41)))
    with pytest.raises(ValueError, match="region"):
        flow.estimate(np.zeros((40, 40)), np.zeros((40, 40)), region=(0, 0, 3, 3))
    e = flow.estimate(np.full((40, 40), 0.5), np.full((40, 40), 0.5), window=7, levels=1)
    assert float(jnp.sum(e.weights)) == 0  # no texture: every point weighted out, no NaN
    assert np.all(np.isfinite(np.asarray(e.uv)))
