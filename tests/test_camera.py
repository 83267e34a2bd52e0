import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sfm_jax as sj
from sfm_jax import synthetic as syn


def _scene(seed=0):
    return syn.random_scene(
        jax.random.PRNGKey(seed), "perspective", num_frames=4, num_points=5, offset_scale=0.4
    )


def _hand(points, R, t, model):
    """Eqs. (1), (50), (15) with c the centroid, (40), written per point with numpy loops."""
    points, R, t = np.asarray(points), np.asarray(R), np.asarray(t)
    c = points.mean(0)
    out = np.zeros((R.shape[0], points.shape[0], 2))
    for f in range(R.shape[0]):
        i, j, k = R[f]
        zf = (c - t[f]) @ k  # eq. (14) / (49)
        for p in range(points.shape[0]):
            s = points[p]
            if model == "orthographic":
                out[f, p] = [i @ (s - t[f]), j @ (s - t[f])]
            elif model == "scaled_orthographic":
                out[f, p] = [i @ (s - t[f]) / zf, j @ (s - t[f]) / zf]
            elif model == "perspective":
                out[f, p] = [i @ (s - t[f]) / (k @ (s - t[f])), j @ (s - t[f]) / (k @ (s - t[f]))]
            else:  # eq. (13) then (14): project along c - t onto the plane through c parallel to the image
                sp = s - ((s @ k) - (c @ k)) / ((c - t[f]) @ k) * (c - t[f])
                out[f, p] = [i @ (sp - t[f]) / zf, j @ (sp - t[f]) / zf]
    return out


@pytest.mark.parametrize("model", ["orthographic", "scaled_orthographic", "paraperspective", "perspective"])
def test_project_matches_hand_formulas(model):
    s = _scene()
    # a world origin away from the centroid exercises eq. (15)'s general c
    pts = s.points + jnp.array([[0.3, -0.2, 0.1]])
    got = sj.project(pts, s.rotations, s.positions, model)
    np.testing.assert_allclose(got, _hand(pts, s.rotations, s.positions, model), rtol=1e-12, atol=1e-14)


def test_paraperspective_eq_17_form():
    # eq. (17) with the origin at the centroid
    s = _scene(1)
    R, t, pts = s.rotations, s.positions, s.points
    i, j, k = R[:, 0], R[:, 1], R[:, 2]
    z = -jnp.sum(t * k, 1)
    ti, tj = jnp.sum(t * i, 1), jnp.sum(t * j, 1)
    u = ((pts @ (i + (ti / z)[:, None] * k).T).T - ti[:, None]) / z[:, None]
    v = ((pts @ (j + (tj / z)[:, None] * k).T).T - tj[:, None]) / z[:, None]
    np.testing.assert_allclose(sj.project(pts, R, t, "paraperspective"), jnp.stack([u, v], -1), atol=1e-14)


def test_models_agree_far_away():
    s = syn.random_scene(jax.random.PRNGKey(2), "perspective", num_frames=3, num_points=5, depth=1e5)
    a = sj.project(s.points, s.rotations, s.positions, "perspective")
    for model in ("scaled_orthographic", "paraperspective"):
        b = sj.project(s.points, s.rotations, s.positions, model)
        np.testing.assert_allclose(b, a, rtol=1e-4)  # relative differences O(size / depth)


@settings(max_examples=10)
@given(
    focal=st.floats(10.0, 5000.0),
    ox=st.floats(-300.0, 300.0),
    oy=st.floats(-300.0, 300.0),
    aspect=st.floats(0.5, 2.0),
)
def test_normalize_tracks_round_trip(focal, ox, oy, aspect):
    px = jax.random.uniform(jax.random.PRNGKey(0), (3, 4, 2), minval=0.0, maxval=512.0)
    n = sj.normalize_tracks(px, focal, (ox, oy), aspect)
    np.testing.assert_allclose(n[..., 0], (px[..., 0] - ox) / focal, rtol=1e-12)
    np.testing.assert_allclose(n[..., 1], (px[..., 1] - oy) / (focal * aspect), rtol=1e-12)
    np.testing.assert_allclose(sj.denormalize_tracks(n, focal, (ox, oy), aspect), px, rtol=1e-12, atol=1e-9)


def test_measurement_matrix_layout_and_inverse():
    tracks = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 2))
    W = sj.measurement_matrix(tracks)
    assert W.shape == (6, 5)
    np.testing.assert_array_equal(W[1], tracks[1, :, 0])  # u rows first (eq. 5)
    np.testing.assert_array_equal(W[3 + 2], tracks[2, :, 1])  # then v rows
    np.testing.assert_array_equal(sj.tracks_from_measurement_matrix(W), tracks)


def test_bad_inputs():
    s = _scene()
    with pytest.raises(ValueError, match="model"):
        sj.project(s.points, s.rotations, s.positions, "fisheye")
    with pytest.raises(ValueError, match="points"):
        sj.project(s.points[:, :2], s.rotations, s.positions, "perspective")
    with pytest.raises(ValueError, match="positions"):
        sj.project(s.points, s.rotations, s.positions[:2], "perspective")
    with pytest.raises(ValueError, match="tracks"):
        sj.measurement_matrix(jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match="W"):
        sj.tracks_from_measurement_matrix(jnp.zeros((5, 4)))
    with pytest.raises(ValueError, match="pixels"):
        sj.normalize_tracks(jnp.zeros((3, 3)), 100.0)
