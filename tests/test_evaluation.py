import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import sfm_jax as sj
from sfm_jax import evaluation
from sfm_jax import synthetic as syn
from sfm_jax.reconstruction import Reconstruction


def _truth_as_reconstruction(s, model="paraperspective", scale=1.0, world_rotation=None):
    """The scene's truth in another gauge (rotated world, scaled) as a Reconstruction."""
    W = jnp.eye(3) if world_rotation is None else world_rotation
    F, P = s.rotations.shape[0], s.points.shape[0]
    return Reconstruction(
        rotations=jnp.einsum("fij,kj->fik", s.rotations, W),
        positions=scale * s.positions @ W.T,
        points=scale * s.points @ W.T,
        depths=jnp.ones(F),
        M=jnp.zeros((2 * F, 3)),
        T=jnp.zeros(2 * F),
        singular_values=jnp.zeros(min(2 * F, P)),
        Q=jnp.eye(3),
        result=sj.RESULTS.successful,
        model=model,
    )


def _scene():
    return syn.random_scene(jax.random.PRNGKey(0), "perspective", num_frames=6, num_points=9)


def test_zero_errors_for_the_truth_in_any_gauge():
    s = _scene()
    R1 = s.rotations[0]
    # the reconstruction's gauge: first camera = world axes, scaled by 0.3
    rec = _truth_as_reconstruction(s, scale=0.3, world_rotation=R1)
    e = evaluation.errors(rec, s)
    for v in (e.rotation, e.shape, e.xy_offset, e.z_offset):
        np.testing.assert_allclose(v, 0.0, atol=1e-12)
    assert not bool(e.used_mirror)


def test_known_errors():
    s = _scene()
    R1 = s.rotations[0]
    rec = _truth_as_reconstruction(s, world_rotation=R1)
    # rotate every camera by 0.1 rad about its optical axis: the rotation error is 0.1
    E = sj.rotations.rotation_from_axis_angle(jnp.array([0.0, 0.0, 0.1]))
    rec2 = eqx.tree_at(lambda r: r.rotations, rec, jnp.einsum("ij,fjk->fik", E, rec.rotations))
    e = evaluation.errors(rec2, s)
    np.testing.assert_allclose(e.rotation, 0.1, rtol=1e-10)
    # perturb the shape: the error is the RMS distance after the best scale
    d = 0.01 * jax.random.normal(jax.random.PRNGKey(1), s.points.shape)
    d = d - d.mean(0, keepdims=True)
    rec3 = eqx.tree_at(lambda r: r.points, rec, rec.points + d @ R1.T)
    e3 = evaluation.errors(rec3, s)
    est, true = np.asarray(rec3.points), np.asarray(s.points @ R1.T)
    c = np.sum(est * true) / np.sum(est * est)
    np.testing.assert_allclose(e3.shape, np.sqrt(np.mean(np.sum((c * est - true) ** 2, 1))), rtol=1e-12)


def test_orthographic_has_no_z_offset_and_mirror_is_scored():
    s = _scene()
    rec = factorize_like = sj.factorize(s.tracks, "orthographic", throw=False)
    e = evaluation.errors(rec, s)
    assert np.isnan(float(e.z_offset))
    assert np.isfinite(float(e.rotation)) and np.isfinite(float(e.shape))
    # swapping the pair does not change the scored errors (the better member is taken)
    swapped = eqx.tree_at(
        lambda r: r.mirror,
        rec.mirror,
        eqx.tree_at(lambda r: r.mirror, rec, None, is_leaf=lambda x: x is None),
        is_leaf=lambda x: x is None,
    )
    e2 = evaluation.errors(swapped, s)
    np.testing.assert_allclose(e2.shape, e.shape)
    np.testing.assert_allclose(e2.rotation, e.rotation)
    assert bool(e2.used_mirror) != bool(e.used_mirror)
    del factorize_like


def test_vmap():
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    scenes = jax.vmap(lambda k: syn.random_scene(k, "perspective", num_frames=6, num_points=9))(keys)
    recs = jax.vmap(lambda s: _truth_as_reconstruction(s, scale=2.0, world_rotation=s.rotations[0]))(scenes)
    e = jax.vmap(evaluation.errors)(recs, scenes)
    assert e.rotation.shape == (3,)
    np.testing.assert_allclose(e.shape, 0.0, atol=1e-12)
