import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax import sensitivity as sens
from sfm_jax.rotations import rotation_from_axis_angle


def _linear_fn(A):
    def fn(t):
        return {"y": A @ t.reshape(-1)}

    return fn


@pytest.mark.parametrize("mode", ["fwd", "rev", "auto"])
def test_linear_exact(mode):
    F, P = 3, 5
    A = jax.random.normal(jax.random.key(0), (4, F * P * 2))
    tracks = jax.random.normal(jax.random.key(1), (F, P, 2))
    cov = sens.covariance(_linear_fn(A), tracks, 0.3, mode=mode)
    np.testing.assert_allclose(cov.matrix, 0.09 * A @ A.T, rtol=1e-12)
    np.testing.assert_allclose(cov.mean["y"], A @ tracks.reshape(-1), rtol=1e-12)
    np.testing.assert_allclose(cov.std()["y"], 0.3 * np.sqrt(np.diag(A @ A.T)), rtol=1e-12)
    gain = sens.noise_gain(_linear_fn(A), tracks, mode=mode)
    np.testing.assert_allclose(gain["y"], np.sqrt(np.diag(A @ A.T)), rtol=1e-12)


def test_mask_and_per_observation_noise():
    F, P = 3, 4
    A = jax.random.normal(jax.random.key(2), (2, F * P * 2))
    tracks = jnp.zeros((F, P, 2))
    mask = jnp.ones((F, P), bool).at[1, 2].set(False)
    sigma = jnp.full((F, P), 0.5).at[0, 0].set(2.0)
    cov = sens.covariance(_linear_fn(A), tracks, sigma, mask=mask)
    w = np.broadcast_to(np.asarray(sigma)[:, :, None], (F, P, 2)) * np.asarray(mask)[:, :, None]
    Aw = np.asarray(A) * w.reshape(-1)[None, :]
    np.testing.assert_allclose(cov.matrix, Aw @ Aw.T, rtol=1e-12)


def test_closed_form_least_squares_fit():
    # Affine camera fit u = [X 1] c by least squares: Cov(c) = sigma^2 (X1^T X1)^-1 for each image axis.
    P = 20
    X = jax.random.normal(jax.random.key(3), (P, 3))
    X1 = jnp.concatenate([X, jnp.ones((P, 1))], axis=1)
    c_true = jax.random.normal(jax.random.key(4), (4, 2))
    tracks = (X1 @ c_true)[None]  # (1, P, 2)

    def fit(t):
        return jnp.linalg.lstsq(X1, t[0])[0]  # (4, 2)

    cov = sens.covariance(fit, tracks, 0.01)
    expected = 1e-4 * np.linalg.inv(np.asarray(X1.T @ X1))
    np.testing.assert_allclose(cov.std(), np.sqrt(np.diag(expected))[:, None] * np.ones((1, 2)), rtol=1e-10)
    np.testing.assert_allclose(cov.mean, c_true, atol=1e-10)


def test_nonlinear_project_pipeline_agrees_with_monte_carlo():
    # Depth of a point triangulated from a stereo pair under perspective: a non-linear function of the tracks.
    s = jnp.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0]])
    R = jnp.stack([jnp.eye(3), rotation_from_axis_angle(jnp.array([0.0, 0.2, 0.0]))])
    t = jnp.array([[0.0, 0.0, -5.0], [1.0, 0.0, -5.0]])
    Xc = jnp.einsum("fij,fpj->fpi", R, s[None, :, :] - t[:, None, :])
    tracks = Xc[..., :2] / Xc[..., 2:]  # (2, 2, 2) perspective images

    def triangulate(tr):
        def rows(f):
            u, v = tr[f, 0]
            A = jnp.stack([u * R[f, 2] - R[f, 0], v * R[f, 2] - R[f, 1]])
            return A, A @ t[f]

        A0, b0 = rows(0)
        A1, b1 = rows(1)
        A = jnp.concatenate([A0, A1])
        b = jnp.concatenate([b0, b1])
        return jnp.linalg.solve(A.T @ A, A.T @ b)

    np.testing.assert_allclose(triangulate(tracks), s[0], atol=1e-10)
    noise = 1e-3
    lin = sens.covariance(triangulate, tracks, noise)
    mc = sens.monte_carlo(triangulate, tracks, noise, jax.random.key(5), 4000)
    np.testing.assert_allclose(np.diag(mc.matrix), np.diag(lin.matrix), rtol=0.1)
    assert np.all(np.isfinite(lin.matrix))


def _reconstruction(key, F=5, P=8):
    kr, kp = jax.random.split(key)
    w = 0.3 * jax.random.normal(kr, (F, 3))
    rotations = jax.vmap(rotation_from_axis_angle)(w.at[0].set(0.0))
    points = jax.random.normal(kp, (P, 3))
    points = points - jnp.mean(points, axis=0, keepdims=True)
    centre = jnp.stack([jnp.zeros(F), jnp.zeros(F), jnp.linspace(1.0, 2.0, F)], axis=-1)
    positions = -jnp.einsum("fij,fi->fj", rotations, centre)
    return sj.Reconstruction(
        rotations=rotations,
        positions=positions,
        points=points,
        depths=jnp.linspace(1.0, 2.0, F),
        M=jnp.ones((2 * F, 3)),
        T=jnp.zeros(2 * F),
        singular_values=jnp.ones(min(2 * F, P)),
        Q=jnp.eye(3),
        result=sj.RESULTS.successful,
        model="perspective",
    )


def test_gauge_fixed_undoes_similarity():
    rec = _reconstruction(jax.random.key(6))
    G = rotation_from_axis_angle(jnp.array([0.4, -0.3, 1.0]))
    a, d = 2.5, jnp.array([1.0, -2.0, 0.5])
    moved = dataclasses.replace(
        rec,
        rotations=rec.rotations @ G.T[None],
        points=a * rec.points @ G.T + d[None],
        positions=a * rec.positions @ G.T + d[None],
        depths=a * rec.depths,
        M=rec.M @ G.T / a,
        Q=rec.Q / a**2,
    )
    back = sens.gauge_fixed(moved)
    for name in ("rotations", "points", "positions", "depths", "M", "Q"):
        np.testing.assert_allclose(getattr(back, name), getattr(rec, name), atol=1e-12, err_msg=name)
    # Already in the gauge: unchanged.
    same = sens.gauge_fixed(rec)
    np.testing.assert_allclose(same.points, rec.points, atol=1e-12)
    summary = sens.summarize(moved)
    np.testing.assert_allclose(summary.rotations[0], 0.0, atol=1e-12)
    assert summary.points.shape == (8, 3)


def test_gauge_fixed_grad_finite():
    rec = _reconstruction(jax.random.key(7))

    def f(points):
        return jnp.sum(sens.summarize(dataclasses.replace(rec, points=points)).rotations ** 2) + jnp.sum(
            sens.summarize(dataclasses.replace(rec, points=points)).points
        )

    g = jax.grad(f)(rec.points)
    assert np.all(np.isfinite(g))


def test_bad_input():
    fn = _linear_fn(jnp.ones((1, 8)))
    with pytest.raises(ValueError, match="tracks"):
        sens.covariance(fn, jnp.zeros((4, 2)), 1.0)
    with pytest.raises(ValueError, match="noise"):
        sens.covariance(fn, jnp.zeros((1, 4, 2)), jnp.ones(3))
    with pytest.raises(ValueError, match="mask"):
        sens.covariance(fn, jnp.zeros((1, 4, 2)), 1.0, mask=jnp.ones(3, bool))
    with pytest.raises(ValueError, match=r"mask=\.\.\.\)` must have shape \(1, 4\)"):  # masks are (F, P)
        sens.covariance(fn, jnp.zeros((1, 4, 2)), 1.0, mask=jnp.ones((1, 4, 2), bool))
    with pytest.raises(ValueError, match="mode"):
        sens.covariance(fn, jnp.zeros((1, 4, 2)), 1.0, mode="central")
    with pytest.raises(ValueError, match="floating"):
        sens.covariance(lambda t: jnp.zeros(3, int), jnp.zeros((1, 4, 2)), 1.0)
    with pytest.raises(ValueError, match="num_samples"):
        sens.monte_carlo(fn, jnp.zeros((1, 4, 2)), 1.0, jax.random.key(0), 1)


def _scene(depth, num_frames, num_points, model="paraperspective"):
    from sfm_jax import synthetic

    sc = synthetic.poelman_kanade_scene(
        jax.random.key(0), depth, 0.0, num_frames=num_frames, num_points=num_points, object="cloud"
    )
    tracks = sj.project(sc.points, sc.rotations, sc.positions, model)
    return tracks, 1.0 / sc.focal_px  # 1 px of noise in normalized units


def _check_against_monte_carlo(tracks, noise, num_samples, rtol, model="paraperspective"):
    def fn(t):
        return sj.factorize(t, model, throw=False)

    lin = sens.covariance(fn, tracks, noise)
    mc = sens.monte_carlo(fn, tracks, noise, jax.random.key(1), num_samples)
    assert np.all(np.isfinite(lin.matrix))
    names = ("rotations", "positions", "points") + (("depths",) if model != "orthographic" else ())
    for name in names:
        a = float(lin.trace(lambda v, n=name: getattr(v, n)))
        b = float(mc.trace(lambda v, n=name: getattr(v, n)))
        assert abs(b / a - 1) < rtol, (name, a, b)
    # The gauge: frame 1's rotation and depth are fixed, so their variance is zero.
    np.testing.assert_allclose(lin.variance().rotations[0], 0.0, atol=1e-20)
    np.testing.assert_allclose(lin.variance().depths[0], 0.0, atol=1e-20)
    # First-order mean: the noiseless reconstruction; the Monte Carlo mean is within its standard error.
    se = np.sqrt(np.asarray(lin.variance().points) / num_samples)
    assert np.all(np.abs(np.asarray(mc.mean.points - lin.mean.points)) < 5 * se + 1e-12)
    return lin


def test_factorization_covariance_gauge_and_gain():
    # Through the SVD and the metric solve of the orthographic method, one compiled Jacobian.
    tracks, noise = _scene(5.0, 8, 10, "scaled_orthographic")

    def fn(t):
        return sj.factorize(t, "orthographic", throw=False)

    lin = sens.covariance(fn, tracks, noise)
    assert lin.matrix.shape == (8 * 3 + 8 * 3 + 10 * 3 + 8,) * 2
    assert np.all(np.isfinite(lin.matrix))
    np.testing.assert_allclose(lin.matrix, lin.matrix.T, atol=1e-18)
    assert np.min(np.linalg.eigvalsh(np.asarray(lin.matrix))) > -1e-14
    np.testing.assert_allclose(lin.variance().rotations[0], 0.0, atol=1e-20)
    assert float(lin.trace(lambda v: v.points)) > 0
    gain = sens.noise_gain(fn, tracks)  # reuses the compiled Jacobian
    np.testing.assert_allclose(gain.points * noise, lin.std().points, rtol=1e-10)


@pytest.mark.slow
def test_factorization_covariance_agrees_with_monte_carlo_small():
    # Through the SVD and the metric solve of the orthographic method (cheap to compile).
    tracks, noise = _scene(5.0, 10, 12, "scaled_orthographic")
    lin = _check_against_monte_carlo(tracks, noise, 500, 0.12, model="orthographic")
    gain = sens.noise_gain(lambda t: sj.factorize(t, "orthographic", throw=False), tracks)
    np.testing.assert_allclose(gain.points * noise, lin.std().points, rtol=1e-10)


@pytest.mark.slow
def test_factorization_covariance_agrees_with_monte_carlo_60x60():
    # The contract: within 10% at 1 px on a 60 x 60 paraperspective scene (measured: within 1.5%).
    tracks, noise = _scene(5.0, 60, 60)
    _check_against_monte_carlo(tracks, noise, 1000, 0.10)


@pytest.mark.slow
def test_refined_covariance_agrees_with_monte_carlo():
    # Through factorize and the perspective refiner (implicit differentiation of the LM solution).
    from sfm_jax import synthetic

    sc = synthetic.poelman_kanade_scene(
        jax.random.key(3), 4.0, 0.0, num_frames=12, num_points=16, object="cloud"
    )
    tracks, noise = sc.tracks_clean, 1.0 / sc.focal_px

    def fn(t):
        return sj.refine(t, sj.factorize(t, "paraperspective", throw=False), throw=False)

    lin = sens.covariance(fn, tracks, noise)
    mc = sens.monte_carlo(fn, tracks, noise, jax.random.key(4), 400)
    assert np.all(np.isfinite(lin.matrix))
    for name in ("rotations", "positions", "points", "depths"):
        a = float(lin.trace(lambda v, n=name: getattr(v, n)))
        b = float(mc.trace(lambda v, n=name: getattr(v, n)))
        assert abs(b / a - 1) < 0.15, (name, a, b)
    # Refinement of perfect perspective data returns the truth (in the gauge) as the linearisation point.
    truth = sens.summarize(
        sj.Reconstruction(
            rotations=sc.rotations,
            positions=sc.positions,
            points=sc.points,
            depths=jnp.ones(12),
            M=jnp.zeros((24, 3)),
            T=jnp.zeros(24),
            singular_values=jnp.zeros(16),
            Q=jnp.eye(3),
            result=sj.RESULTS.successful,
            model="perspective",
        )
    )
    np.testing.assert_allclose(lin.mean.points, truth.points, atol=1e-6)


def test_vmapped_covariance():
    A = jax.random.normal(jax.random.key(8), (3, 1 * 4 * 2))
    tracks = jax.random.normal(jax.random.key(9), (5, 1, 4, 2))
    sigma = jnp.linspace(0.1, 0.5, 5)
    covs = jax.vmap(lambda t, s: sens.covariance(_linear_fn(A), t, s))(tracks, sigma)
    assert covs.matrix.shape == (5, 3, 3)
    np.testing.assert_allclose(
        covs.variance()["y"], sigma[:, None] ** 2 * jnp.sum(A**2, 1)[None, :], rtol=1e-12
    )
    np.testing.assert_allclose(covs.trace(), sigma**2 * jnp.sum(A**2), rtol=1e-12)
    assert covs.std()["y"].shape == (5, 3)


@pytest.mark.slow
def test_refine_jacobian_forward_equals_reverse():
    from sfm_jax import synthetic

    sc = synthetic.poelman_kanade_scene(
        jax.random.key(5), 4.0, 0.0, num_frames=6, num_points=8, object="cloud"
    )

    def fn(t):
        return sj.refine(t, sj.factorize(t, "paraperspective", throw=False), throw=False, try_mirror=False)

    fwd = sens.covariance(fn, sc.tracks_clean, 1e-3, mode="fwd")
    rev = sens.covariance(fn, sc.tracks_clean, 1e-3, mode="rev")
    np.testing.assert_allclose(rev.matrix, fwd.matrix, rtol=1e-6, atol=1e-14)
