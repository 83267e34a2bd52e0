import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sfm_jax import rotations as rot

vec3 = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


@settings(max_examples=15)
@given(w=vec3, scale=st.sampled_from([1e-9, 1e-5, 1e-2, 1.0, 3.0]))
def test_exp_log_round_trip(w, scale):
    w = jnp.asarray(w) * scale
    if float(jnp.linalg.norm(w)) > np.pi - 1e-3:
        return
    R = rot.rotation_from_axis_angle(w)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(jnp.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot.axis_angle_from_rotation(R), w, atol=1e-9)


def test_exp_matches_series_and_log_near_pi():
    w = jnp.array([0.3, -0.2, 0.5])
    K = rot.hat(w)
    series = sum(np.linalg.matrix_power(np.asarray(K), n) / math.factorial(n) for n in range(25))
    np.testing.assert_allclose(rot.rotation_from_axis_angle(w), series, atol=1e-13)
    axis = jnp.array([1.0, 2.0, -0.5]) / jnp.linalg.norm(jnp.array([1.0, 2.0, -0.5]))
    w = (np.pi - 1e-4) * axis
    np.testing.assert_allclose(rot.axis_angle_from_rotation(rot.rotation_from_axis_angle(w)), w, atol=1e-8)


def test_grads_finite_at_zero():
    g = jax.grad(lambda w: jnp.sum(rot.rotation_from_axis_angle(w) ** 3))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    g = jax.grad(lambda R: jnp.sum(rot.axis_angle_from_rotation(R)))(jnp.eye(3))
    assert np.all(np.isfinite(np.asarray(g)))
    g = jax.grad(lambda R: rot.rotation_angle(jnp.eye(3), R))(jnp.eye(3))
    assert np.all(np.isfinite(np.asarray(g)))
    # d exp(w) / dw at 0 is hat(.)
    J = jax.jacfwd(rot.rotation_from_axis_angle)(jnp.zeros(3))
    for a in range(3):
        np.testing.assert_allclose(J[..., a], rot.hat(jnp.eye(3)[a]), atol=1e-14)


def test_rotation_angle():
    R1 = rot.rotation_from_axis_angle(jnp.array([0.1, 0.2, -0.3]))
    E = rot.rotation_from_axis_angle(jnp.array([0.0, 0.0, 0.25]))
    np.testing.assert_allclose(rot.rotation_angle(R1, R1 @ E), 0.25, rtol=1e-12)
    np.testing.assert_allclose(rot.rotation_angle(R1, R1), 0.0, atol=1e-15)


def test_euler_round_trip_and_eq_44():
    a, b, g = 0.3, -0.4, 0.7
    R = rot.rotation_from_euler(a, b, g)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(rot.euler_from_rotation(R), [a, b, g], atol=1e-12)
    # eq. (44): columns i, j, k; R_z(alpha) R_y(beta) R_x(gamma)
    Rz = rot.rotation_from_axis_angle(jnp.array([0.0, 0.0, a]))
    Ry = rot.rotation_from_axis_angle(jnp.array([0.0, b, 0.0]))
    Rx = rot.rotation_from_axis_angle(jnp.array([g, 0.0, 0.0]))
    np.testing.assert_allclose(R.T, Rz @ Ry @ Rx, atol=1e-13)


def test_nearest_rotation_matches_svd():
    mats = [jax.random.normal(jax.random.PRNGKey(seed), (3, 3)) for seed in range(5)]
    mats.append(jnp.diag(jnp.array([3.0, 2.0, -1.0])) + 0.1)  # a reflection-like matrix, det < 0
    assert any(np.linalg.det(np.asarray(A)) < 0 for A in mats)
    for A in mats:
        U, _, Vt = np.linalg.svd(np.asarray(A))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        expected = U @ D @ Vt
        got = rot.nearest_rotation(A)
        np.testing.assert_allclose(got, expected, atol=1e-10)
        np.testing.assert_allclose(got @ got.T, np.eye(3), atol=1e-10)
        np.testing.assert_allclose(jnp.linalg.det(got), 1.0, atol=1e-10)
    g = jax.grad(lambda A: jnp.sum(rot.nearest_rotation(A)))(jnp.eye(3))  # repeated singular values
    assert np.all(np.isfinite(np.asarray(g)))


def test_nearest_orthonormal_pair_matches_svd():
    a = jnp.array([1.0, 0.1, 0.2])
    b = jnp.array([0.05, 0.9, -0.1])
    i, j = rot.nearest_orthonormal_pair(a, b)
    X = np.stack([np.asarray(a), np.asarray(b)], 1)
    U, _, Vt = np.linalg.svd(X, full_matrices=False)
    P = U @ Vt
    np.testing.assert_allclose(np.stack([i, j], 1), P, atol=1e-12)
    g = jax.grad(lambda a: jnp.sum(rot.nearest_orthonormal_pair(a, jnp.array([0.0, 1.0, 0.0]))[0]))(
        jnp.array([1.0, 0.0, 0.0])
    )
    assert np.all(np.isfinite(np.asarray(g)))
