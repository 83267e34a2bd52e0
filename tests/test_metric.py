import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax import synthetic as syn
from sfm_jax.factorization import metric

MODELS = ("orthographic", "scaled_orthographic", "paraperspective")


def _true_motion(model, seed=0):
    """The true M (2F, 3) and T (2F,) of eq. (22) from the paper's formulas, checked against sj.project."""
    s = syn.random_scene(jax.random.PRNGKey(seed), model, num_frames=6, num_points=9, offset_scale=0.4)
    R, t = s.rotations, s.positions
    i, j, k = R[:, 0], R[:, 1], R[:, 2]
    z = -jnp.sum(t * k, axis=1)  # eq. (19)
    if model == "orthographic":
        x, y = -jnp.sum(t * i, axis=1), -jnp.sum(t * j, axis=1)  # eq. (3)
        m, n = i, j  # eq. (4)
    elif model == "scaled_orthographic":
        x, y = -jnp.sum(t * i, axis=1) / z, -jnp.sum(t * j, axis=1) / z  # eq. (53)
        m, n = i / z[:, None], j / z[:, None]  # eq. (54)
    else:
        x, y = -jnp.sum(t * i, axis=1) / z, -jnp.sum(t * j, axis=1) / z  # eq. (20)
        m = (i - x[:, None] * k) / z[:, None]  # eq. (21)
        n = (j - y[:, None] * k) / z[:, None]
    M = jnp.concatenate([m, n], axis=0)
    T = jnp.concatenate([x, y])
    # the OCR'd equations agree with the forward model: W = M S + T 1^T (eqs. 6, 22)
    W = sj.measurement_matrix(s.tracks)
    np.testing.assert_allclose(M @ s.points.T + T[:, None], W, atol=1e-13)
    return s, M, T, z


@pytest.mark.parametrize("model", MODELS)
def test_true_motion_satisfies_the_constraints(model):
    s, M, T, z = _true_motion(model)
    C, b = metric.constraints(M, T, model)
    F = s.rotations.shape[0]
    assert C.shape == ((3 * F, 6) if model == "orthographic" else (2 * F + 1, 6))
    q = metric.vec_from_sym(jnp.eye(3))
    if model != "orthographic":
        q = q / jnp.sum(M[0] ** 2)  # |m_1| = 1 (eqs. 32, 58) fixes the scale
    np.testing.assert_allclose(C @ q, b, atol=1e-12)
    sol = metric.solve(M, T, model)
    assert sol.result == sj.RESULTS.successful
    np.testing.assert_allclose(sol.Q, metric.sym_from_vec(q), atol=1e-10)
    np.testing.assert_allclose(sol.A @ sol.A.T, sol.Q, atol=1e-12)
    assert sol.residual < 1e-12


@pytest.mark.parametrize("model", MODELS)
def test_solve_undoes_an_arbitrary_affine_transformation(model):
    s, M, T, z = _true_motion(model, seed=3)
    B = jnp.array([[1.0, 0.3, -0.2], [0.1, 0.8, 0.4], [-0.5, 0.2, 1.3]])
    Mhat = M @ jnp.linalg.inv(B)  # M = Mhat B
    sol = metric.solve(Mhat, T, model)
    Mrec = Mhat @ sol.A
    # M Mrec^T = M M^T up to the overall scale: Mrec = c M U with U orthogonal
    G, Grec = M @ M.T, Mrec @ Mrec.T
    c = jnp.sum(G * Grec) / jnp.sum(Grec * Grec)
    np.testing.assert_allclose(c * Grec, G, atol=1e-10)


@pytest.mark.parametrize("model", MODELS)
def test_recover_motion_from_true_M(model):
    s, M, T, z = _true_motion(model, seed=1)
    R, depths = metric.recover_motion(M, T, model)
    np.testing.assert_allclose(R, s.rotations, atol=1e-10)
    if model == "orthographic":
        np.testing.assert_allclose(depths, 1.0)
    else:
        np.testing.assert_allclose(depths, z, rtol=1e-10)  # eqs. (29), (55)
        np.testing.assert_allclose(metric.depths(M, T, model), z, rtol=1e-10)


def test_paraperspective_recovery_tolerates_noise():
    s, M, T, z = _true_motion("paraperspective", seed=2)
    Mn = M + 1e-4 * jax.random.normal(jax.random.PRNGKey(0), M.shape)
    R, _ = metric.recover_motion(Mn, T, "paraperspective")
    RRt = jnp.einsum("fij,fkj->fik", R, R)
    np.testing.assert_allclose(RRt, np.broadcast_to(np.eye(3), RRt.shape), atol=1e-12)
    assert np.max(np.abs(np.asarray(R - s.rotations))) < 1e-2


def _reference_eq33_fit(m, n, x, y, R, z, steps=30):
    """Independent Gauss-Newton fit of eq. (33): autodiff Jacobian, exponential-map increments."""
    from sfm_jax.rotations import rotation_from_axis_angle

    def residual(p, R):
        Rn = rotation_from_axis_angle(p[:3]) @ R
        return jnp.concatenate([Rn[0] - p[3] * m - x * Rn[2], Rn[1] - p[3] * n - y * Rn[2]])

    for _ in range(steps):
        p0 = jnp.concatenate([jnp.zeros(3), z[None]])
        J = jax.jacfwd(residual)(p0, R)
        d = jnp.linalg.solve(J.T @ J, -J.T @ residual(p0, R))
        R, z = rotation_from_axis_angle(d[:3]) @ R, z + d[3]
    return R


def test_paraperspective_eq33_fit_matches_an_independent_solver():
    # The hand-written Jacobian and Cayley increments of the recovery reach the same least-squares fit of
    # eq. (33) as an autodiff Jacobian with exponential-map increments (noisy M: a non-zero residual).
    s, M, T, z = _true_motion("paraperspective", seed=3)
    Mn = M + 3e-3 * jax.random.normal(jax.random.PRNGKey(1), M.shape)
    R, z0 = metric.recover_motion(Mn, T, "paraperspective")
    F = M.shape[0] // 2
    for f in range(0, F, 7):
        Rref = _reference_eq33_fit(Mn[f], Mn[F + f], T[f], T[F + f], R[f], z0[f])
        np.testing.assert_allclose(R[f], Rref, atol=1e-11)
    assert np.max(np.abs(np.asarray(R - s.rotations))) > 1e-5  # the noise did move the fit


def test_D_matrix_rows_follow_the_errata():
    L = jax.random.normal(jax.random.PRNGKey(0), (8, 3))
    D = metric.D_matrix(L)
    assert D.shape == (12, 6)
    Q = jax.random.normal(jax.random.PRNGKey(1), (3, 3))
    Q = Q + Q.T
    q = metric.vec_from_sym(Q)
    u, v = L[:4], L[4:]
    np.testing.assert_allclose(D[:4] @ q, jnp.einsum("fi,ij,fj->f", u, Q, u))
    np.testing.assert_allclose(D[4:8] @ q, jnp.einsum("fi,ij,fj->f", v, Q, v))
    np.testing.assert_allclose(D[8:] @ q, jnp.einsum("fi,ij,fj->f", u, Q, v))
    u1, u2, u3 = u[0]
    np.testing.assert_allclose(D[0], [u1**2, 2 * u1 * u2, 2 * u1 * u3, u2**2, 2 * u2 * u3, u3**2])


def test_not_positive_definite_is_clipped_and_reported():
    # A motion matrix whose orthographic constraints are solved exactly by an indefinite Q:
    # Q11 = Q22 = 1, Q12 = Q13 = Q23 = 0 and Q33 = -3/4.
    m = jnp.array([[1.0, 0, 0], [2.0, 0, 2.0], [2.0, 0, -2.0]])
    n = jnp.array([[0, 1.0, 0], [0, 1.0, 0], [0, 1.0, 0]])
    Mhat = jnp.concatenate([m, n])
    T = jnp.zeros(6)
    sol = metric.solve(Mhat, T, "orthographic")
    np.testing.assert_allclose(sol.Q_raw, np.diag([1.0, 1.0, -0.75]), atol=1e-12)
    assert float(jnp.min(sol.eigenvalues)) < 0
    assert sol.result == sj.RESULTS.not_positive_definite
    lam = np.linalg.eigvalsh(np.asarray(sol.Q))
    assert np.all(lam > 0)
    assert np.all(np.isfinite(np.asarray(sol.A)))


def test_psd_factor_gradient_finite_with_repeated_eigenvalues():
    def f(Q):
        A, _ = metric._common.psd_factor(Q, 1e-12)
        M = jnp.array([[1.0, 2.0, 3.0], [0.5, -1.0, 2.0]]) @ A
        return jnp.sum((M @ M.T) ** 2)  # depends on A only through A A^T

    Q = jnp.eye(3) * 2.0
    g = jax.grad(f)(Q)
    assert np.all(np.isfinite(np.asarray(g)))
    d = jnp.array([[0.3, 0.1, -0.2], [0.1, -0.4, 0.5], [-0.2, 0.5, 0.2]])
    h = 1e-6
    fd = (f(Q + h * d) - f(Q - h * d)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(g * d), fd, rtol=1e-6)


def test_bad_model():
    with pytest.raises(ValueError, match="model"):
        metric.constraints(jnp.zeros((6, 3)), jnp.zeros(6), "perspective")
    with pytest.raises(ValueError, match="model"):
        metric.recover_motion(jnp.zeros((6, 3)), jnp.zeros(6), "affine")
