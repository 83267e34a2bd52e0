import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_finite, assert_recovered, best_of_mirror
from hypothesis import given, settings
from hypothesis import strategies as st

import sfm_jax as sj
from sfm_jax import evaluation
from sfm_jax import synthetic as syn
from sfm_jax.factorization import factorize, metric

MODELS = ("orthographic", "scaled_orthographic", "paraperspective")
F, P = 8, 12  # one shape for most tests: one compilation per model


def _scene(seed, model, **kw):
    return syn.random_scene(jax.random.PRNGKey(seed), model, num_frames=F, num_points=P, **kw)


# ----------------------------------------------------------------------------------------------------
# Exact recovery of noiseless data from the matching model.


@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=4)
@given(
    seed=st.integers(0, 10_000),
    depth=st.floats(2.0, 50.0),
    rotation_scale=st.floats(0.2, 1.0),
    offset_scale=st.floats(0.0, 0.4),
)
def test_noiseless_recovery_is_exact(model, seed, depth, rotation_scale, offset_scale):
    s = _scene(seed, model, depth=depth, rotation_scale=rotation_scale, offset_scale=offset_scale)
    with warnings.catch_warnings():
        # orthographic tracks do not shrink with depth: far, offset scenes reach |u| > 10, the pixel heuristic
        warnings.simplefilter("ignore", sj.PixelCoordinatesWarning)
        rec = factorize(s.tracks, model, throw=False)
    assert rec.result == sj.RESULTS.successful
    assert rec.model == model and rec.mirror is not None and rec.mirror.mirror is None
    e = assert_recovered(rec, s, 1e-8, check_positions=model != "orthographic")
    if model == "orthographic":
        np.testing.assert_allclose(e["scale"], 1.0, rtol=1e-8)  # orthography fixes the scale
        np.testing.assert_allclose(rec.depths, 1.0)
    else:
        np.testing.assert_allclose(rec.depths[0], 1.0, rtol=1e-12)  # gauge: z_1 = 1
    # first-frame gauge, centroid at the origin, reprojection exact under the matching model
    np.testing.assert_allclose(rec.rotations[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(jnp.mean(rec.points, 0), 0.0, atol=1e-12)
    proj = model if model != "orthographic" else "orthographic"
    for r in (rec, rec.mirror):
        if model == "orthographic":
            np.testing.assert_allclose(
                sj.project(r.points, r.rotations, r.positions, proj), s.tracks, atol=1e-9
            )
        else:
            np.testing.assert_allclose(
                sj.project(r.points, r.rotations, r.positions, proj), s.tracks, atol=1e-9
            )


def test_outputs_shapes_and_fields():
    s = _scene(0, "paraperspective")
    rec = factorize(s.tracks, "paraperspective")
    assert rec.rotations.shape == (F, 3, 3) and rec.positions.shape == (F, 3) and rec.points.shape == (P, 3)
    assert rec.M.shape == (2 * F, 3) and rec.T.shape == (2 * F,) and rec.depths.shape == (F,)
    assert rec.singular_values.shape == (min(2 * F, P),) and rec.Q.shape == (3, 3)
    assert np.all(np.diff(np.asarray(rec.singular_values)) <= 1e-12)
    # T is the registration of eq. (25); M S reproduces W* (exact affine data)
    W = sj.measurement_matrix(s.tracks)
    np.testing.assert_allclose(rec.T, W.mean(1))
    np.testing.assert_allclose(rec.M @ rec.points.T + rec.T[:, None], W, atol=1e-10)
    # Q is symmetric positive definite
    assert np.all(np.linalg.eigvalsh(np.asarray(rec.Q)) > 0)


def test_mirror_is_not_a_reflection_for_paraperspective_and_fits_equally():
    s = _scene(3, "paraperspective", depth=3.0, offset_scale=0.4)
    rec = factorize(s.tracks, "paraperspective")
    W = sj.measurement_matrix(s.tracks)
    for r in (rec, rec.mirror):
        np.testing.assert_allclose(r.M @ r.points.T + r.T[:, None], W, atol=1e-10)
    # reflecting the shape through the first image plane is not the mirror solution under paraperspective
    J = np.diag([1.0, 1.0, -1.0])
    reflected = np.asarray(rec.points) @ J
    assert np.max(np.abs(reflected - np.asarray(rec.mirror.points))) > 1e-3


@pytest.mark.slow
def test_mirror_order_breaks_the_tie_at_close_range():
    # Perspective data at close range: the returned member is the true one, the mirror fits worse.
    s = syn.random_scene(jax.random.PRNGKey(5), "perspective", num_frames=F, num_points=P, depth=3.0)
    rec = factorize(s.tracks, "paraperspective", throw=False)
    e_rec = evaluation.errors(eqx_tree_without_mirror(rec), s)
    e_mir = evaluation.errors(rec.mirror, s)
    assert e_rec.shape < e_mir.shape


def eqx_tree_without_mirror(rec):
    import equinox as eqx

    return eqx.tree_at(lambda r: r.mirror, rec, None, is_leaf=lambda x: x is None)


# ----------------------------------------------------------------------------------------------------
# Section 6.3 with 2 px noise.


def _study(model, depths, keys, obj):
    def one(k, d):
        s = syn.poelman_kanade_scene(k, d, object=obj)
        return evaluation.errors(factorize(s.tracks, model, throw=False), s)

    kk = jnp.repeat(keys, len(depths), axis=0)
    dd = jnp.tile(jnp.asarray(depths), len(keys))
    e = jax.jit(jax.vmap(one))(kk, dd)
    shape = (len(keys), len(depths))
    return {k: np.asarray(getattr(e, k)).reshape(shape).mean(0) for k in ("rotation", "shape", "xy_offset")}


@pytest.mark.slow
def test_section_6_3_findings_with_2px_noise():
    depths = [3.0, 10.0, 60.0]
    keys = jax.random.split(jax.random.PRNGKey(2026), 3)
    o = _study("orthographic", depths, keys, "cube")
    s = _study("scaled_orthographic", depths, keys, "cube")
    p = _study("paraperspective", depths, keys, "cube")
    # paraperspective far better than orthographic at every depth (rotation and shape)
    assert np.all(p["rotation"] < 0.5 * o["rotation"])
    assert np.all(p["shape"] < 0.5 * o["shape"])
    assert np.all(p["xy_offset"] < 0.5 * o["xy_offset"])
    # much better than scaled orthographic at close range ...
    assert p["rotation"][0] < 0.25 * s["rotation"][0]
    assert p["shape"][0] < 0.75 * s["shape"][0]
    # ... and about equal far away
    np.testing.assert_allclose(p["rotation"][-1], s["rotation"][-1], rtol=0.5)
    np.testing.assert_allclose(p["shape"][-1], s["shape"][-1], rtol=0.25)
    np.testing.assert_allclose(p["xy_offset"][-1], s["xy_offset"][-1], rtol=0.1)


# ----------------------------------------------------------------------------------------------------
# Batching and gradients.


def test_vmap_over_1000_scene_keys():
    def one(k):
        s = syn.random_scene(k, "perspective", num_frames=5, num_points=6, depth=10.0, noise=1e-3)
        rec = factorize(s.tracks, "paraperspective", throw=False)
        return evaluation.errors(rec, s), rec.result

    keys = jax.random.split(jax.random.PRNGKey(0), 1000)
    e, res = jax.jit(jax.vmap(one))(keys)
    assert e.rotation.shape == (1000,)
    ok = np.asarray(res._value == sj.RESULTS.successful._value)
    assert ok.mean() > 0.9
    assert np.all(np.isfinite(np.asarray(e.rotation)[ok])) and np.all(np.isfinite(np.asarray(e.shape)[ok]))
    assert np.median(np.asarray(e.rotation)[ok]) < 0.2


def _invariant_loss(tracks, model):
    # A function of the recovered points and depths invariant to the gauge and to the mirror.
    rec = factorize(tracks, model, throw=False)
    d = rec.points[:, None, :] - rec.points[None, :, :]
    w = jnp.arange(rec.points.shape[0], dtype=tracks.dtype)
    return jnp.sum(jnp.sum(d * d, axis=-1) * w[None, :]) + jnp.sum(rec.depths**2)


def _check_grad(tracks, model, seed=0, h=1e-6, rtol=1e-4):
    g = jax.grad(_invariant_loss)(tracks, model)
    assert np.all(np.isfinite(np.asarray(g)))
    d = jax.random.normal(jax.random.PRNGKey(seed), tracks.shape, tracks.dtype)
    fd = (_invariant_loss(tracks + h * d, model) - _invariant_loss(tracks - h * d, model)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(g * d), fd, rtol=rtol, atol=1e-6)


@pytest.mark.parametrize(
    "model",
    [
        pytest.param("orthographic", marks=pytest.mark.slow),
        pytest.param("scaled_orthographic", marks=pytest.mark.slow),
        "paraperspective",
    ],
)
def test_grad_finite_and_correct_noiseless_rank3(model):
    # Noiseless affine data: W* has exact rank 3 (sigma_4.. = 0), where a plain SVD gradient divides by 0.
    _check_grad(_scene(1, model).tracks, model)


@pytest.mark.parametrize("model", ["orthographic", pytest.param("paraperspective", marks=pytest.mark.slow)])
def test_grad_finite_with_repeated_singular_values(model):
    # Cube vertices seen along three cyclically permuted axes: sigma_1 = sigma_2 = sigma_3 exactly.
    pts = jnp.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    E = np.eye(3)
    R = jnp.asarray(np.stack([E, E[np.array([1, 2, 0])], E[np.array([2, 0, 1])]]))
    t = -jnp.einsum("fij,fi->fj", R, jnp.tile(jnp.array([0.0, 0.0, 5.0]), (3, 1)))
    tracks = sj.project(pts, R, t, model)
    rec = factorize(tracks, model, throw=False)
    sv = np.asarray(rec.singular_values)
    np.testing.assert_allclose(sv[1:3], sv[0], rtol=1e-12)
    assert_finite(rec)
    _check_grad(tracks, model)


@pytest.mark.slow
def test_grad_noisy_perspective():
    s = syn.random_scene(jax.random.PRNGKey(7), "perspective", num_frames=F, num_points=P, noise=1e-3)
    _check_grad(s.tracks, "paraperspective")


# ----------------------------------------------------------------------------------------------------
# Bad input and degenerate data.


def test_bad_input_raises_value_error():
    s = _scene(0, "orthographic")
    with pytest.raises(ValueError, match="model"):
        factorize(s.tracks, "perspective")
    with pytest.raises(ValueError, match=r"\(F, P, 2\)"):
        factorize(s.tracks[..., 0], "orthographic")
    with pytest.raises(ValueError, match="F >= 3"):
        factorize(s.tracks[:2], "orthographic")
    with pytest.raises(ValueError, match="P >= 4"):
        factorize(s.tracks[:, :3], "orthographic")
    with pytest.raises(ValueError, match="finite"):
        factorize(s.tracks.at[1, 2, 0].set(jnp.nan), "orthographic")
    with pytest.raises(ValueError, match="finite"):
        factorize(s.tracks.at[1, 2, 0].set(jnp.inf), "orthographic")
    with pytest.raises(ValueError, match="identical"):
        factorize(jnp.ones((F, P, 2)), "orthographic")
    with pytest.raises(ValueError, match="mask"):
        factorize(s.tracks, "orthographic", mask=jnp.ones((F, P + 1), bool))


@pytest.mark.parametrize("model", MODELS)
def test_degenerate_data_gives_result_codes(model):
    cases = {
        "planar": _scene(0, model, planar=True),
        # no rotation and no translation: every frame the same view
        "static": _scene(0, model, rotation_scale=0.0, offset_scale=0.0, depth_spread=0.0),
    }
    if model != "paraperspective":
        # No rotation at all; paraperspective sees the object from different directions as it
        # translates (the position effect), so there the motion is still determined.
        cases["no_rotation"] = _scene(0, model, rotation_scale=0.0)
    for name, s in cases.items():
        rec = factorize(s.tracks, model, throw=False)
        assert rec.result == sj.RESULTS.rank_deficient, name
        assert_finite(rec)
        with pytest.raises(Exception, match="rank below 3"):
            factorize(s.tracks, model, throw=True)
    # only two distinct views: rank W* = 3 but rank D < 6
    two = syn.random_scene(jax.random.PRNGKey(4), model, num_frames=2, num_points=P)
    tracks = jnp.tile(two.tracks, (F // 2, 1, 1))
    rec = factorize(tracks, model, throw=False)
    assert rec.result == sj.RESULTS.not_unique
    assert_finite(rec)


def test_no_rotation_paraperspective_is_determined_by_the_position_effect():
    s = _scene(0, "paraperspective", rotation_scale=0.0, offset_scale=0.4)
    rec = factorize(s.tracks, "paraperspective")
    assert_recovered(rec, s, 1e-8)


def test_nonfinite_under_jit_is_a_result_code():
    s = _scene(0, "orthographic")
    rec = jax.jit(lambda t: factorize(t, "orthographic", throw=False))(s.tracks.at[0, 0, 0].set(jnp.nan))
    assert rec.result == sj.RESULTS.nonfinite
    zeros = jax.jit(lambda t: factorize(t, "orthographic", throw=False))(jnp.zeros((F, P, 2)))
    assert zeros.result == sj.RESULTS.degenerate  # every point at one image position (issue 16)
    assert_finite(zeros)


@pytest.mark.slow
def test_not_positive_definite_is_reported():
    # Strong noise overwhelms the third singular value: Q may come out indefinite; then it is corrected
    # and reported, and the output is finite.
    found = False
    for seed in range(20):
        s = syn.random_scene(
            jax.random.PRNGKey(seed),
            "orthographic",
            num_frames=F,
            num_points=P,
            rotation_scale=0.05,
            noise=0.05,
        )
        rec = factorize(s.tracks, "orthographic", throw=False)
        assert_finite(rec)
        sol = metric.solve(*_affine(s.tracks), "orthographic")
        if float(sol.eigenvalues[0]) <= 0:
            found = True
            assert rec.result == sj.RESULTS.not_positive_definite
            assert np.all(np.linalg.eigvalsh(np.asarray(rec.Q)) > 0)
            break
    assert found


def _affine(tracks):
    from sfm_jax.factorization import affine_factors, register

    T, Ws = register(sj.measurement_matrix(tracks))
    Mhat, _, _ = affine_factors(Ws)
    return Mhat, T


# ----------------------------------------------------------------------------------------------------
# Missing data path (sfm_jax.lowrank).


@pytest.mark.slow
def test_mask_all_observed_matches_full_data():
    s = _scene(2, "paraperspective", noise=1e-4)
    full = factorize(s.tracks, "paraperspective")
    masked = factorize(s.tracks, "paraperspective", mask=jnp.ones((F, P), bool))
    e, _ = best_of_mirror(masked, full.rotations, full.positions, full.points)
    assert e["points"] < 1e-6 and e["rotations"] < 1e-6


@pytest.mark.slow
def test_mask_ignores_missing_entries():
    s = _scene(2, "scaled_orthographic")
    mask = jnp.ones((F, P), bool).at[0, 1].set(False).at[3, 4].set(False).at[6, 10].set(False)
    tracks = jnp.where(mask[..., None], s.tracks, jnp.nan)
    rec = factorize(tracks, "scaled_orthographic", mask=mask)
    assert_recovered(rec, s, 1e-6)


def test_perspective_tie_break_score_matches_project():
    # The mirror pair is ordered by the perspective RMS of eq. (40); the fast component-wise score must
    # equal the one computed with sj.project, honour the mask, and be inf (never NaN) when an observed
    # point projects to a non-finite value.
    from sfm_jax.factorization import _perspective_rms

    scene = syn.poelman_kanade_scene(jax.random.PRNGKey(4), 5.0, num_frames=12, num_points=15)
    rec = factorize(scene.tracks, "paraperspective")
    W = sj.measurement_matrix(scene.tracks)
    pred = sj.project(rec.points, rec.rotations, rec.positions, "perspective")
    r2 = np.sum((np.asarray(pred) - np.asarray(scene.tracks)) ** 2, axis=-1)
    obs = np.ones((12, 15), bool)
    np.testing.assert_allclose(
        _perspective_rms(rec.points, rec.rotations, rec.positions, W, obs), np.sqrt(r2.mean()), rtol=1e-12
    )
    obs[3, :5] = False
    np.testing.assert_allclose(
        _perspective_rms(rec.points, rec.rotations, rec.positions, W, obs),
        np.sqrt(r2[obs].mean()),
        rtol=1e-12,
    )
    # a point that projects to a non-finite value (NaN coordinates: a point on a focal plane is one only
    # when its depth rounds to exactly 0, which depends on the CPU's summation order): inf where observed,
    # ignored where masked
    pts = rec.points.at[0].set(jnp.nan)
    assert _perspective_rms(pts, rec.rotations, rec.positions, W, obs) == np.inf
    obs[1:, 0] = False
    assert _perspective_rms(pts, rec.rotations, rec.positions, W, obs) == np.inf  # one entry suffices
    obs[0, 0] = False
    assert np.isfinite(_perspective_rms(pts, rec.rotations, rec.positions, W, obs))
