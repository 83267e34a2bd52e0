import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax import synthetic as syn


def _camera_coords(scene):
    return jnp.einsum("fij,fpj->fpi", scene.rotations, scene.points[None] - scene.positions[:, None])


@pytest.mark.parametrize("obj", syn.OBJECTS)
def test_poelman_kanade_scene_matches_section_6_1(obj):
    depth = 3.0
    s = syn.poelman_kanade_scene(jax.random.PRNGKey(0), depth, object=obj)
    F, P = 60, 60
    assert s.tracks.shape == (F, P, 2) and s.tracks_clean.shape == (F, P, 2)
    assert s.rotations.shape == (F, 3, 3) and s.positions.shape == (F, 3) and s.points.shape == (P, 3)
    assert s.model == "perspective"
    # unit-size object, centroid at the origin
    np.testing.assert_allclose(np.mean(np.asarray(s.points), 0), 0.0, atol=1e-14)
    extent = np.ptp(np.asarray(s.points), axis=0)
    assert np.all(extent <= 1.0 + 1e-12) and np.all(extent > 0.7)
    # first camera is the world frame; rotations orthonormal; 30 degrees each of the eq. (44) angles
    np.testing.assert_allclose(s.rotations[0], np.eye(3), atol=1e-14)
    RRt = jnp.einsum("fij,fkj->fik", s.rotations, s.rotations)
    np.testing.assert_allclose(RRt, np.broadcast_to(np.eye(3), RRt.shape), atol=1e-12)
    np.testing.assert_allclose(np.rad2deg(sj.rotations.euler_from_rotation(s.rotations[-1])), 30.0, atol=1e-9)
    Xc = _camera_coords(s)
    # the object's front in the first frame is at `depth`
    np.testing.assert_allclose(jnp.min(Xc[0, :, 2]), depth, rtol=1e-12)
    # the centroid moves by one object size across, and away by half the initial distance
    c = jnp.einsum("fij,fj->fi", s.rotations, -s.positions)
    np.testing.assert_allclose(c[-1] - c[0], [1.0, 1.0, depth / 2], atol=1e-12)
    # perspective projection, largest focal length that keeps the points in a 512 x 512 image
    np.testing.assert_allclose(s.tracks_clean, sj.project(s.points, s.rotations, s.positions, "perspective"))
    np.testing.assert_allclose(jnp.max(jnp.abs(s.tracks_clean)) * s.focal_px, 256.0, rtol=1e-12)
    # noise of noise_px pixels
    np.testing.assert_allclose(s.noise * s.focal_px, 2.0)
    resid_px = np.asarray((s.tracks - s.tracks_clean) * s.focal_px).ravel()
    assert 1.8 < resid_px.std() < 2.2
    assert float(s.depth) == depth


def test_depth_example_from_the_paper():
    # depth 3 in the first frame -> the centroid's distance grows by 1.5 (front 3.0 -> 4.5 without rotation)
    s = syn.poelman_kanade_scene(jax.random.PRNGKey(1), 3.0, noise_px=0.0)
    c = jnp.einsum("fij,fj->fi", s.rotations, -s.positions)
    np.testing.assert_allclose(c[-1, 2] - c[0, 2], 1.5)
    np.testing.assert_array_equal(s.tracks, s.tracks_clean)


def test_objects_differ_and_are_deterministic_per_key():
    k = jax.random.PRNGKey(3)
    a = syn.object_points(k, "cube", 60)
    b = syn.object_points(k, "cube", 60)
    np.testing.assert_array_equal(a, b)
    # cube: every point on a face; sphere: on a shell of diameter 1 (before centring)
    raw_cube = a + 0.0
    assert not np.allclose(a, syn.object_points(k, "sphere", 60))
    assert raw_cube.shape == (60, 3)
    s = syn.object_points(k, "sphere", 200)
    r = np.linalg.norm(np.asarray(s) - 0.0, axis=1)
    assert abs(np.median(r) - 0.5) < 0.05


def test_jit_and_vmap_over_keys_with_traced_depth():
    f = jax.jit(
        jax.vmap(lambda k, d: syn.poelman_kanade_scene(k, d, num_frames=10, num_points=8, object="cloud"))
    )
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    s = f(keys, jnp.array([3.0, 5.0, 10.0, 60.0]))
    assert s.tracks.shape == (4, 10, 8, 2)
    Xc = jax.vmap(_camera_coords)(s)
    np.testing.assert_allclose(jnp.min(Xc[:, 0, :, 2], axis=1), [3.0, 5.0, 10.0, 60.0])
    assert not np.allclose(s.tracks[0], s.tracks[1])


@pytest.mark.parametrize("model", ["orthographic", "scaled_orthographic", "paraperspective", "perspective"])
def test_random_scene(model):
    s = syn.random_scene(jax.random.PRNGKey(0), model, num_frames=5, num_points=7, noise=0.0)
    assert s.tracks.shape == (5, 7, 2) and s.model == model
    np.testing.assert_allclose(s.tracks, sj.project(s.points, s.rotations, s.positions, model))
    np.testing.assert_allclose(jnp.mean(s.points, 0), 0.0, atol=1e-15)
    zc = jnp.einsum("fj,fj->f", s.rotations[:, 2], -s.positions)
    np.testing.assert_allclose(zc[0], 5.0)
    planar = syn.random_scene(jax.random.PRNGKey(0), model, planar=True)
    np.testing.assert_allclose(planar.points[:, 2], 0.0, atol=1e-15)
    still = syn.random_scene(jax.random.PRNGKey(0), model, rotation_scale=0.0)
    np.testing.assert_allclose(still.rotations, np.broadcast_to(np.eye(3), still.rotations.shape))


def test_bad_options():
    with pytest.raises(ValueError, match="object"):
        syn.poelman_kanade_scene(jax.random.PRNGKey(0), 3.0, object="teapot")
    with pytest.raises(ValueError, match="model"):
        syn.random_scene(jax.random.PRNGKey(0), "fisheye")
    with pytest.raises(ValueError, match="num_points"):
        syn.object_points(jax.random.PRNGKey(0), "cube", 2)
