"""End to end: sj.factorize(tracks, model, mask=...) on band-shaped missing data (section 7.2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_recovered, count_compilations, is_success

import sfm_jax as sj


def band_visibility(F, P, missing, seed):
    """(F, P) visibility: each point tracked over one contiguous run of frames (enter, leave)."""
    rng = np.random.default_rng(seed)
    length = max(2, int(round((1.0 - missing) * F)))
    starts = np.sort(rng.integers(-length // 2, F - length // 2, size=P))
    starts = np.clip(starts, 0, F - length)
    frames = np.arange(F)[:, None]
    return (frames >= starts[None]) & (frames < starts[None] + length)


# One shape, (F, P) = (20, 40), wherever a test's point does not need another: the low-rank solver and the
# eager operations around it compile once per shape, and compilation is most of this file's time.
def scene(model, F=20, P=40, noise=0.0, seed=0):
    return sj.synthetic.random_scene(
        jax.random.key(seed), model, num_frames=F, num_points=P, depth=10.0, noise=noise
    )


@pytest.mark.parametrize(("missing", "F", "P"), [(0.5, 20, 40), (0.8, 30, 60)])
@pytest.mark.parametrize("model", ["orthographic", "paraperspective"])
def test_factorize_band_missing_noiseless_recovers_truth(model, missing, F, P):
    sc = scene(model, F, P, seed=1)
    vis = band_visibility(F, P, missing, seed=2)
    assert abs((1 - vis.mean()) - missing) < 0.1
    tracks = np.where(vis[..., None], np.asarray(sc.tracks), np.nan)  # missing entries are NaN
    rec = sj.factorize(jnp.asarray(tracks), model, mask=jnp.asarray(vis), num_starts=6, throw=False)
    assert is_success(rec.result), rec.result
    assert_recovered(rec, sc, tol=1e-6, check_positions=model != "orthographic")


def test_factorize_mask_all_observed_equals_full_data_path():
    sc = scene("paraperspective", noise=1e-3, seed=3)
    full = sj.factorize(sc.tracks, "paraperspective")
    masked = sj.factorize(sc.tracks, "paraperspective", mask=jnp.ones((20, 40), bool), num_starts=2)
    assert is_success(masked.result)
    np.testing.assert_allclose(masked.singular_values[:3], full.singular_values[:3], rtol=1e-7)
    # the mask path then fits the metric cameras and points to the data (the full path keeps the paper's
    # affine points and the cameras of the metric step): close to them at the noise level (1e-3), and a
    # better fit
    np.testing.assert_allclose(masked.rotations, full.rotations, atol=1e-2)
    np.testing.assert_allclose(masked.positions, full.positions, atol=1e-1)
    np.testing.assert_allclose(masked.points, full.points, atol=1e-2)

    def rms(rec):
        proj = sj.project(rec.points, rec.rotations, rec.positions, "paraperspective")
        return float(np.sqrt(np.mean((np.asarray(proj) - np.asarray(sc.tracks)) ** 2)))

    assert rms(masked) <= rms(full)


@pytest.mark.parametrize("model", ["orthographic", "paraperspective"])
def test_factorize_mask_points_are_least_squares_for_the_cameras(model):
    """With missing data the returned points minimise the masked reprojection error for the cameras."""
    import jax.numpy as jnp

    F, P = 16, 30
    sc = scene(model, F, P, noise=1e-3, seed=8)
    vis = band_visibility(F, P, 0.5, seed=9)
    rec = sj.factorize(sc.tracks, model, mask=vis, num_starts=3)
    assert abs(float(np.mean(np.asarray(rec.points), axis=0).max())) < 1e-12  # centroid at the origin

    def cost(points):
        proj = sj.project(points, rec.rotations, rec.positions, model)
        return jnp.sum(jnp.where(vis[..., None], proj - sc.tracks, 0.0) ** 2)

    g = np.asarray(jax.grad(cost)(rec.points))
    g = g - g.mean(axis=0)  # directions that keep the centroid (the gauge) fixed
    off = rec.points + 1e-3 * np.random.default_rng(0).normal(size=(P, 3))
    scale = np.asarray(jax.grad(cost)(off)).std()  # a gradient away from the optimum
    assert np.abs(g).max() < 1e-8 * max(scale, 1.0)


@pytest.mark.parametrize(
    "w", [[0.0, 0.0, 0.0], [1e-5, -2e-5, 1e-5], [0.3, -0.2, 0.5], [2.0, 1.0, -0.5], [0.0, 3.0, 0.1]]
)
def test_polish_rodrigues_and_its_derivative_match_the_rotation_module(w):
    from sfm_jax.factorization._missing import _rodrigues

    w = jnp.asarray(w)
    R, dR = _rodrigues(w[None])
    np.testing.assert_allclose(R[0], sj.rotations.rotation_from_axis_angle(w), rtol=0, atol=1e-15)
    dR_ad = jax.jacfwd(sj.rotations.rotation_from_axis_angle)(w)
    np.testing.assert_allclose(dR[0], dR_ad, rtol=0, atol=1e-14)


@pytest.mark.parametrize("model", ["orthographic", "scaled_orthographic", "paraperspective"])
def test_polish_camera_normal_equations_match_jacfwd_of_project(model):
    # The camera re-fit's normal equations from the point moments against forward-mode AD of the public
    # projection, summed over the points, at a nonzero increment (the iterates after the first step).
    from sfm_jax.factorization._missing import _camera_normal_equations, _homogeneous

    sc = scene(model, F=4, P=9, seed=3)
    rng = np.random.default_rng(4)
    pts = sc.points - jnp.mean(sc.points, axis=0, keepdims=True)  # paraperspective: reference point at 0
    x = jnp.asarray(rng.normal(scale=0.1, size=(4, 9, 2)))
    w = jnp.asarray(rng.uniform(0.5, 2.0, size=(4, 9)))
    th = jnp.asarray(rng.normal(scale=0.05, size=(4, 6)))

    def residual(th_f, R, t, x_f, w_f):
        Rf = sj.rotations.rotation_from_axis_angle(th_f[:3]) @ R
        uv = sj.project(pts, Rf[None], (t + th_f[3:])[None], model)[0]
        return jnp.sqrt(w_f)[:, None] * (uv - x_f)

    args = (sc.rotations, sc.positions, x, w)
    r_ad = jax.vmap(residual)(th, *args)  # (F, P, 2)
    J_ad = jax.vmap(jax.jacfwd(residual))(th, *args)  # (F, P, 2, 6)
    sh = _homogeneous(pts)
    M2 = jnp.einsum("fp,pk,pl->fkl", w, sh, sh)[None]
    X = jnp.einsum("fp,pk,fpc->fkc", w, sh, x)[None]
    JtJ, Jtr = _camera_normal_equations(th[None], sc.rotations[None], sc.positions[None], M2, X, model)
    ref_JtJ = np.einsum("fpck,fpcl->fkl", J_ad, J_ad)
    ref_Jtr = np.einsum("fpck,fpc->fk", J_ad, r_ad)
    np.testing.assert_allclose(JtJ[0], ref_JtJ, rtol=1e-10, atol=1e-12 * np.abs(ref_JtJ).max())
    np.testing.assert_allclose(Jtr[0], ref_Jtr, rtol=1e-9, atol=1e-11 * np.abs(ref_Jtr).max())


def test_factorize_band_missing_with_noise_fits_at_noise_level():
    F, P, sigma = 20, 40, 1e-3
    sc = scene("orthographic", F, P, noise=sigma, seed=4)
    vis = band_visibility(F, P, 0.5, seed=5)
    rec = sj.factorize(sc.tracks, "orthographic", mask=vis, num_starts=4, throw=False)
    assert is_success(rec.result)
    proj = sj.project(rec.points, rec.rotations, rec.positions, "orthographic")
    rms = np.sqrt(np.mean(np.sum((np.asarray(proj) - np.asarray(sc.tracks)) ** 2, axis=-1)[vis]) / 2)
    assert rms < 1.2 * sigma
    e = assert_recovered(rec, sc, tol=0.05, check_positions=False)
    assert e["rotations"] < 0.05


def test_factorize_weights_only_path():
    sc = scene("scaled_orthographic", seed=6)
    w = jnp.ones((20, 40))
    rec = sj.factorize(sc.tracks, "scaled_orthographic", weights=w, throw=False)
    assert is_success(rec.result)
    assert_recovered(rec, sc, tol=1e-6)


def test_factorize_point_seen_once_is_insufficient():
    sc = scene("orthographic", seed=7)
    vis = np.ones((20, 40), bool)
    vis[1:, 3] = False  # point 3 seen in one frame only
    rec = sj.factorize(sc.tracks, "orthographic", mask=jnp.asarray(vis), throw=False)
    assert rec.result == sj.RESULTS.insufficient_data
    with pytest.raises(Exception, match="Too few observations"):
        sj.factorize(sc.tracks, "orthographic", mask=jnp.asarray(vis))


def test_reject_and_resolve_loop_compiles_the_solver_once():
    """Rejected features are masked, not dropped: every round reuses the one compiled factorize program."""
    ex = sj.data.load_example()
    tracks = jnp.asarray(ex.normalized(fill=0.0))
    mask = np.asarray(ex.mask)
    rec = sj.factorize(tracks, "paraperspective", mask=jnp.asarray(mask), throw=False, num_starts=3)
    masks = [mask]
    with count_compilations() as compiled:
        for _ in range(3):
            mask = np.asarray(sj.reject_outliers(tracks, rec, 2.0, mask=mask).mask)
            masks.append(mask)
            rec = sj.factorize(tracks, "paraperspective", mask=jnp.asarray(mask), throw=False, num_starts=3)
    assert masks[1].sum() < masks[0].sum()  # the loop did reject (the example has two faulty tracks)
    assert [n for n in compiled.names if "factorize" in n or "missing" in n or "starts" in n] == []


def test_factorize_with_another_mask_of_the_same_shape_compiles_nothing():
    """One compiled program per shape: a second call with a different mask (and weights) compiles nothing."""
    ex = sj.data.load_example()
    tracks = np.asarray(ex.normalized(fill=0.0))
    mask = np.asarray(ex.mask)
    rng = np.random.default_rng(0)
    first = sj.factorize(tracks, "paraperspective", mask=mask, throw=False)
    other = mask & (rng.random(mask.shape) > 0.1)
    with count_compilations() as compiled:
        second = sj.factorize(tracks, "paraperspective", mask=other, throw=False)
        jnp.asarray(second.points).block_until_ready()
    assert compiled.count == 0, compiled.names
    assert first.points.shape == second.points.shape


def test_reconstruct_robust_rejects_the_faulty_tracks():
    ex = sj.data.load_example()
    truth = sj.data.example_truth()
    # throw=False is the pipeline's own (refine's meaning), not passed on to factorize a second time
    out = sj.reconstruct_robust(ex.normalized(), "paraperspective", mask=ex.mask, num_starts=3, throw=False)
    keep = np.asarray(out.keep)
    assert not keep[truth["outliers"]].any()
    assert keep.sum() >= ex.num_points - 4
    assert out.rejected.shape == (2,) and int(out.rejected.sum()) == ex.num_points - keep.sum()
    assert out.reconstruction.model == "perspective"
    assert is_success(out.reconstruction.result)
    np.testing.assert_array_equal(np.asarray(out.mask), np.asarray(ex.mask) & keep[None])
    e = sj.evaluation.errors(out.reconstruction, truth_scene(truth))
    assert float(e.rotation) < 0.05


def test_reconstruct_robust_with_another_mask_of_the_same_shape_compiles_nothing():
    """The whole loop (factorize, reject, re-factorize, refine) is a fixed set of programs per shape."""
    ex = sj.data.load_example()
    tracks = ex.normalized()
    sj.reconstruct_robust(tracks, "paraperspective", mask=ex.mask, num_starts=3, throw=False)
    other = np.array(ex.mask)
    other[0, :3] = False
    with count_compilations() as compiled:
        out = sj.reconstruct_robust(tracks, "paraperspective", mask=other, num_starts=3, throw=False)
        jnp.asarray(out.reconstruction.points).block_until_ready()
    assert compiled.count == 0, compiled.names
    np.testing.assert_array_equal(np.asarray(out.mask), other & np.asarray(out.keep)[None])


def truth_scene(truth):
    """The example's true scene as an object with rotations, positions and points (for sj.evaluation)."""

    class Scene:
        rotations = truth["rotations"]
        positions = truth["positions"]
        points = truth["points"]

    return Scene()


@pytest.mark.slow
def test_dinosaur_end_to_end_metric_reconstruction():
    """The real dinosaur tracks (77% missing; intrinsics unknown: nominal focal, weak-perspective reading)."""
    from sfm_jax.lowrank import affine_low_rank

    dino = sj.data.load_dino()
    tracks, mask = dino.normalized(fill=0.0), np.asarray(dino.mask)
    W = sj.measurement_matrix(tracks)
    aff = affine_low_rank(W, np.concatenate([mask, mask]), num_starts=5)
    assert np.asarray(aff.result._value)[int(aff.best)] == sj.RESULTS.successful._value
    assert int(aff.agree) >= 3
    optimum = float(aff.rms[int(aff.best)])  # the rank-3 affine optimum (1.27 px at the nominal focal)

    def rms(rec, model):
        proj = np.asarray(sj.project(rec.points, rec.rotations, rec.positions, model))
        err = np.where(mask[..., None], proj - np.asarray(tracks), 0.0)
        return float(np.sqrt(np.sum(err**2) / (2 * mask.sum())))

    rec = sj.factorize(tracks, "paraperspective", mask=jnp.asarray(mask))  # throws unless successful
    assert np.all(np.isfinite(np.asarray(rec.points)))
    para = rms(rec, "paraperspective")
    # The metric (orthonormal-camera) upgrade of the affine optimum alone gave 1.64x it (2.08 px at the
    # nominal focal); re-fitting cameras and points to the data (factorization._polish) gives 1.035x.
    assert optimum <= para < 1.1 * optimum
    np.testing.assert_allclose(  # M and T are the paraperspective linearisation of the returned cameras
        np.asarray(
            sj.measurement_matrix(sj.project(rec.points, rec.rotations, rec.positions, "paraperspective"))
        ),
        np.asarray(rec.M @ rec.points.T + rec.T[:, None]),
        atol=1e-12,
    )
    ref = sj.refine(tracks, rec, mask=mask)
    assert rms(ref, "perspective") < 1.1 * optimum  # measured 0.92x
