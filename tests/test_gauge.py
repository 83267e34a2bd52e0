"""Tests of sfm_jax.gauge: the one first-frame gauge, in its world-frame and camera-frame forms."""

import jax
import jax.numpy as jnp
import numpy as np

import sfm_jax as sj
from sfm_jax import gauge
from sfm_jax import synthetic as syn
from sfm_jax.rotations import rotation_from_axis_angle


def _scene():
    return syn.random_scene(jax.random.PRNGKey(3), "perspective", num_frames=5, num_points=7)


def _moved(s, a=2.5):
    """The scene in another world frame: rotated, scaled by ``a`` and shifted."""
    G = rotation_from_axis_angle(jnp.array([0.4, -0.3, 1.0]))
    d = jnp.array([1.0, -2.0, 0.5])
    return s.rotations @ G.T[None], a * s.positions @ G.T + d[None], a * s.points @ G.T + d[None]


def test_align_first_frame_is_the_gauge_and_keeps_projections():
    s = _scene()
    R, t, p = gauge.align_first_frame(*_moved(s))
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(jnp.mean(p, axis=0), 0.0, atol=1e-12)
    R0, t0, p0 = _moved(s)
    np.testing.assert_allclose(
        sj.project(p, R, t, "perspective"), sj.project(p0, R0, t0, "perspective"), atol=1e-12
    )


def test_canonical_gauge_equals_gauge_of_positions():
    s = _scene()
    R0, t0, p0 = _moved(s)
    trans = -jnp.einsum("fij,fj->fi", R0, t0)  # (x_f, y_f, z_f) = -R_f t_f
    R, T, S = gauge.canonical_gauge(R0, trans, p0)
    Ra, ta, pa = gauge.align_first_frame(R0, t0, p0)
    k = gauge.depth_scale(-ta[0, 2])
    np.testing.assert_allclose(R, Ra, atol=1e-12)
    np.testing.assert_allclose(S, k * pa, atol=1e-12)
    np.testing.assert_allclose(T, -jnp.einsum("fij,fj->fi", Ra, k * ta), atol=1e-12)
    np.testing.assert_allclose(T[0, 2], 1.0, rtol=1e-12)
    # refine's name delegates to the same function
    from sfm_jax.refinement import canonical_gauge

    np.testing.assert_allclose(canonical_gauge(R0, trans, p0)[2], S, atol=0)


def test_depth_scale_safe_at_zero():
    assert float(gauge.depth_scale(jnp.asarray(0.0))) == 1.0
    assert float(gauge.depth_scale(jnp.asarray(4.0))) == 0.25
    assert np.isfinite(jax.grad(gauge.depth_scale)(jnp.asarray(0.0)))


def test_sensitivity_gauge_fixed_is_the_gauge_module():
    assert sj.sensitivity.gauge_fixed is gauge.gauge_fixed
