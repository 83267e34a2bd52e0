"""Tests of sfm_jax.refine: perspective refinement (Poelman & Kanade 1997 section 5).

Most tests share one small shape (F, P) = (10, 16) so that the solver compiles once per option set.
"""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import similarity_align

import sfm_jax as sj
from sfm_jax import evaluation, synthetic
from sfm_jax._results import RESULTS
from sfm_jax.reconstruction import Reconstruction
from sfm_jax.refinement import canonical_gauge
from sfm_jax.rotations import rotation_from_axis_angle

F, P = 10, 16


def _scene(seed=0, noise=0.0, depth=4.0, nF=F, nP=P):
    return synthetic.random_scene(jax.random.PRNGKey(seed), "perspective", nF, nP, depth=depth, noise=noise)


def _pk_scene(depth, seed=3):
    return synthetic.poelman_kanade_scene(jax.random.PRNGKey(seed), depth, noise_px=2.0)


def _perturbed(scene, sigma=0.03, seed=1):
    """A user's own Reconstruction: the truth with its cameras and points perturbed."""
    rng = np.random.default_rng(seed)
    nF, nP = scene.rotations.shape[0], scene.points.shape[0]
    dR = jax.vmap(rotation_from_axis_angle)(jnp.asarray(rng.normal(0, sigma, (nF, 3))))
    R = jnp.einsum("fij,fjk->fik", dR, scene.rotations)
    t = scene.positions + sigma * jnp.asarray(rng.normal(size=(nF, 3)))
    S = scene.points + sigma * jnp.asarray(rng.normal(size=(nP, 3)))
    return Reconstruction(
        rotations=R,
        positions=t,
        points=S,
        depths=jnp.ones(nF),
        M=jnp.zeros((2 * nF, 3)),
        T=jnp.zeros(2 * nF),
        singular_values=jnp.zeros(min(2 * nF, nP)),
        Q=jnp.eye(3),
        result=RESULTS.successful,
        model="paraperspective",
    )


def _errors(rec, scene):
    return evaluation.errors(rec, scene)


def _truth_in_gauge(scene):
    T = -jnp.einsum("fij,fj->fi", scene.rotations, scene.positions)
    return canonical_gauge(scene.rotations, T, scene.points)


def _assert_exact(rec, scene, tol):
    R, T, S = _truth_in_gauge(scene)
    positions = -jnp.einsum("fji,fj->fi", R, T)
    assert np.all(np.isfinite(np.asarray(rec.points)))
    np.testing.assert_allclose(rec.points, S, atol=tol)
    np.testing.assert_allclose(rec.rotations, R, atol=tol)
    np.testing.assert_allclose(rec.positions, positions, atol=tol)


# ------------------------------------------------------------------------------------------------ exact


@pytest.mark.parametrize("linear_solver", ["cholesky", "pcg"])
def test_noiseless_perturbed_start_returns_exact_scene(linear_solver):
    scene = _scene()
    rec = sj.refine(scene.tracks, _perturbed(scene), options=sj.LMOptions(linear_solver=linear_solver))
    assert rec.result == RESULTS.successful
    assert rec.model == "perspective"
    assert isinstance(rec.stats, sj.SolverStats)
    _assert_exact(rec, scene, 1e-8)
    assert float(rec.stats.rms) < 1e-10
    assert float(rec.stats.final_cost) < 1e-18 < float(rec.stats.initial_cost)
    assert int(rec.stats.num_accepted) >= 1
    assert int(rec.stats.num_steps) >= int(rec.stats.num_accepted) + int(rec.stats.num_rejected)


def test_gauge_of_the_result():
    scene = _scene(noise=1e-3)
    rec = sj.refine(scene.tracks, _perturbed(scene))
    np.testing.assert_allclose(rec.rotations[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(jnp.mean(rec.points, axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(rec.depths[0], 1.0, atol=1e-12)
    # depths are the centroid's: z_f = -t_f . k_f
    np.testing.assert_allclose(rec.depths, -jnp.einsum("fj,fj->f", rec.positions, rec.rotations[:, 2]))
    # the reconstruction explains the tracks through sj.project with its own model
    proj = sj.project(rec.points, rec.rotations, rec.positions, rec.model)
    rms = jnp.sqrt(jnp.mean((proj - scene.tracks) ** 2))
    np.testing.assert_allclose(rms, rec.stats.rms, rtol=1e-10)
    # M, T: the paraperspective linearisation (eqs. 20, 21) projects the centroid exactly
    x = rec.T[:F]
    np.testing.assert_allclose(x, -jnp.einsum("fj,fj->f", rec.positions, rec.rotations[:, 0]) / rec.depths)


def test_euler_angles_of_the_refined_rotations_round_trip():
    from sfm_jax.rotations import euler_from_rotation, rotation_from_euler

    scene = _scene(noise=1e-3)
    rec = sj.refine(scene.tracks, _perturbed(scene))
    ang = jax.vmap(euler_from_rotation)(rec.rotations)
    np.testing.assert_allclose(ang[0], 0.0, atol=1e-12)  # alpha_1 = beta_1 = gamma_1 = 0 (section 5.2)
    back = jax.vmap(rotation_from_euler)(ang[:, 0], ang[:, 1], ang[:, 2])
    np.testing.assert_allclose(back, rec.rotations, atol=1e-10)


# ------------------------------------------------------------------------------------- paper scenario


@pytest.mark.parametrize("depth", [3.0, 10.0])
def test_paraperspective_start_reaches_noise_level(depth):
    scene = _pk_scene(depth)
    para = sj.factorize(scene.tracks, "paraperspective", throw=False)
    rec = sj.refine(scene.tracks, para)
    assert rec.result == RESULTS.successful
    rms_px = float(rec.stats.rms * scene.focal_px)
    # The least-squares residual of 2FP observations with 6F + 3P - 7 free parameters: ~0.96 sigma.
    assert 0.85 * 2.0 < rms_px < 1.1 * 2.0
    assert float(rec.stats.initial_rms * scene.focal_px) > rms_px
    e_para = _errors(para, scene)
    e_ref = _errors(rec, scene)
    assert float(e_ref.shape) < 0.5 * float(e_para.shape)
    assert float(e_ref.rotation) < float(e_para.rotation)
    # the mirror solution was refined too and is the worse one
    assert rec.mirror is not None and rec.mirror.mirror is None
    assert float(rec.stats.final_cost) <= float(rec.mirror.stats.final_cost)


def test_try_mirror_false_skips_the_mirror():
    scene = _pk_scene(3.0)
    para = sj.factorize(scene.tracks, "paraperspective", throw=False)
    rec = sj.refine(scene.tracks, para, try_mirror=False)
    assert rec.mirror is None


# --------------------------------------------------------------------------------------- both methods


def test_both_methods_reach_the_same_minimum():
    scene = _scene(noise=2e-3, seed=4)
    init = _perturbed(scene, seed=5)
    joint = sj.refine(scene.tracks, init, options=sj.LMOptions(rtol=1e-14, atol=1e-16))
    alt = sj.refine(
        scene.tracks,
        init,
        method="alternating",
        options=sj.LMOptions(rtol=1e-14),
        max_steps=3000,
        throw=False,
    )
    assert alt.result in (RESULTS.successful, RESULTS.not_converged)
    assert alt.stats.method == "alternating" and joint.stats.method == "joint"
    np.testing.assert_allclose(alt.stats.final_cost, joint.stats.final_cost, rtol=1e-6)
    np.testing.assert_allclose(alt.points, joint.points, atol=1e-4)
    np.testing.assert_allclose(alt.rotations, joint.rotations, atol=1e-4)
    # joint LM takes far fewer iterations than the alternating sweeps
    assert int(joint.stats.num_steps) < int(alt.stats.num_steps)


def test_cholesky_and_pcg_agree():
    scene = _scene(noise=2e-3, seed=6)
    init = _perturbed(scene, seed=7)
    a = sj.refine(scene.tracks, init, options=sj.LMOptions(linear_solver="cholesky", rtol=1e-12))
    b = sj.refine(scene.tracks, init, options=sj.LMOptions(linear_solver="pcg", rtol=1e-12))
    assert a.stats.linear_solver == "cholesky" and b.stats.linear_solver == "pcg"
    assert int(b.stats.cg_iterations) > 0 and int(a.stats.cg_iterations) == 0
    np.testing.assert_allclose(a.stats.final_cost, b.stats.final_cost, rtol=1e-8)
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)


@pytest.mark.parametrize("loss", ["squared", "huber", "cauchy"])
def test_factored_normal_equations_match_the_explicit_jacobian(loss):
    """The joint solver's factored blocks (N = A^T A per observation) equal J^T J / J^T r from jvps."""
    from sfm_jax.solve import _grid_problem as pb
    from sfm_jax.solve import _grid_system as sc

    rng = np.random.default_rng(3)
    nF, nP = 5, 7
    R = jax.vmap(rotation_from_axis_angle)(jnp.asarray(rng.normal(0, 0.5, (nF, 3))))
    T = jnp.asarray(rng.normal(0, 0.3, (nF, 3))).at[:, 2].add(5.0)
    S = jnp.asarray(rng.normal(size=(nP, 3)))
    w = jnp.asarray((rng.random((nF, nP)) > 0.2).astype(float))
    u, v = (jnp.asarray(rng.normal(0, 0.2, (nF, nP))) for _ in range(2))
    prob = pb.Problem(u=u, v=v, w=w, R0=R, scale=jnp.asarray(0.05), loss=loss)
    r, J = pb.jacobian_blocks(R, T, S, prob)
    Jc, Jp = J[:, :6], J[:, 6:]
    W = jnp.einsum("cafp,cbfp->fpab", Jc, Jp)
    lin = sc.linearize(R, T, S, prob)
    x = jnp.asarray(rng.normal(size=(nF, 6)))
    y = jnp.asarray(rng.normal(size=(nP, 3)))
    Jd = jnp.einsum("cafp,fa->cfp", Jc, x) + jnp.einsum("cafp,pa->cfp", Jp, y)
    A, B = lin.U + jnp.eye(6)[None], lin.V + jnp.eye(3)[None]
    Binv = jnp.linalg.inv(B)
    pairs = [
        (lin.U, jnp.einsum("cafp,cbfp->fab", Jc, Jc)),
        (lin.V, jnp.einsum("cafp,cbfp->pab", Jp, Jp)),
        (lin.gc, jnp.einsum("cafp,cfp->fa", Jc, r)),
        (lin.gp, jnp.einsum("cafp,cfp->pa", Jp, r)),
        (sc.wt_x(lin, x), jnp.einsum("fpab,fa->pb", W, x)),
        (sc.w_y(lin, y), jnp.einsum("fpab,pb->fa", W, y)),
        (sc._form_w(lin), W),
        (sc.quadratic_form(lin, x, y), jnp.sum(Jd * Jd)),
        (sc._schur_diagonal(lin, A, Binv), A - jnp.einsum("fpab,pbc,fpdc->fad", W, Binv, W)),
    ]
    for got, want in pairs:
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(want))))


# ------------------------------------------------------------------------------------ masks and losses


def test_missing_entries_mask_and_nan_agree_and_recover():
    scene = _scene(seed=8)
    rng = np.random.default_rng(0)
    mask = rng.random((F, P)) > 0.3  # 30% missing
    mask[:, :] |= np.eye(F, P, dtype=bool)  # keep every point and frame observed a few times
    assert mask.sum(1).min() >= 3 and mask.sum(0).min() >= 2
    init = _perturbed(scene, seed=9)
    garbage = jnp.where(jnp.asarray(mask)[..., None], scene.tracks, 1e3)
    rec_mask = sj.refine(garbage, init, mask=mask)
    nan_tracks = jnp.where(jnp.asarray(mask)[..., None], scene.tracks, jnp.nan)
    rec_nan = sj.refine(nan_tracks, init)
    assert rec_mask.result == RESULTS.successful and rec_nan.result == RESULTS.successful
    assert int(rec_mask.stats.num_observations) == int(mask.sum())
    _assert_exact(rec_mask, scene, 1e-8)
    np.testing.assert_allclose(rec_nan.points, rec_mask.points, atol=1e-12)


def test_too_few_observations_reported():
    scene = _scene(seed=10, noise=1e-3)
    mask = np.ones((F, P), bool)
    mask[1:, 0] = False  # point 0 seen in a single frame: not determined
    rec = sj.refine(scene.tracks, _perturbed(scene), mask=mask, throw=False)
    assert rec.result == RESULTS.insufficient_data
    with pytest.raises(Exception, match="Too few observations"):
        sj.refine(scene.tracks, _perturbed(scene), mask=mask)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_losses_resist_gross_outliers(loss):
    scene = _scene(seed=11, noise=1e-3)
    rng = np.random.default_rng(1)
    bad = rng.random((F, P)) < 0.1  # 10% gross outliers
    kick = 0.3 * rng.choice([-1.0, 1.0], size=(F, P, 2))
    tracks = jnp.where(jnp.asarray(bad)[..., None], scene.tracks + kick, scene.tracks)
    init = _perturbed(scene, seed=12)
    clean = sj.refine(scene.tracks, init)
    plain = sj.refine(tracks, init, throw=False)
    robust = sj.refine(tracks, init, loss=loss, loss_scale=5e-3, throw=False)
    assert robust.result == RESULTS.successful
    e_plain = float(jnp.max(jnp.abs(plain.points - clean.points)))
    e_robust = float(jnp.max(jnp.abs(robust.points - clean.points)))
    assert e_robust < 0.1 * e_plain
    assert e_robust < 5e-3
    # the default scale (from the median error at the start) works too
    auto = sj.refine(tracks, init, loss=loss, throw=False)
    assert float(jnp.max(jnp.abs(auto.points - clean.points))) < 0.2 * e_plain


def test_reject_outliers_flags_badly_tracked_features():
    scene = _scene(seed=13, noise=1e-3)
    rng = np.random.default_rng(2)
    tracks = np.asarray(scene.tracks).copy()
    bad = [2, 7]
    tracks[:, bad] += rng.normal(0, 0.05, (F, len(bad), 2))
    init = _perturbed(scene, seed=14)
    rec = sj.refine(tracks, init, throw=False)
    out = sj.reject_outliers(tracks, rec, factor=2.0)
    assert isinstance(out, sj.OutlierRejection)
    assert not np.any(np.asarray(out.keep)[bad])
    assert np.sum(~np.asarray(out.keep)) <= 4
    again = sj.refine(tracks, rec, mask=out.mask)
    assert again.result == RESULTS.successful  # the dropped features have no observations: ignored
    keep = np.asarray(out.keep)

    def kept_error(r):
        src, dst = np.asarray(r.points)[keep], np.asarray(scene.points)[keep]
        c, R, t = similarity_align(src, dst)
        return np.sqrt(np.mean(np.sum((c * src @ R.T + t - dst) ** 2, axis=1)))

    assert kept_error(again) < 0.2 * kept_error(rec)


# --------------------------------------------------------------------------------------------- failures


def test_point_behind_camera_gives_clear_result():
    scene = _scene(seed=15, noise=1e-3)
    init = _perturbed(scene, seed=16)
    t = init.positions.at[0].set(init.points[0] + 0.5 * init.rotations[0, 2])  # point 0 behind camera 0
    bad = eqx.tree_at(lambda r: r.positions, init, t)
    rec = sj.refine(scene.tracks, bad, throw=False)
    assert rec.result == RESULTS.behind_camera
    with pytest.raises(Exception, match="behind"):
        sj.refine(scene.tracks, bad)


def test_nan_init_gives_nonfinite_result():
    scene = _scene(seed=17)
    init = _perturbed(scene)
    bad = eqx.tree_at(lambda r: r.points, init, init.points.at[3, 1].set(jnp.nan))
    for method in ["joint", "alternating"]:
        rec = sj.refine(scene.tracks, bad, method=method, throw=False)
        assert rec.result == RESULTS.nonfinite
        assert rec.stats.result == RESULTS.nonfinite


def test_step_limit_gives_not_converged():
    scene = _scene(seed=18, noise=1e-3)
    rec = sj.refine(scene.tracks, _perturbed(scene, sigma=0.1), max_steps=1, throw=False)
    assert rec.result == RESULTS.not_converged
    assert np.all(np.isfinite(np.asarray(rec.points)))


def test_bad_static_input_raises():
    scene = _scene()
    init = _perturbed(scene)
    with pytest.raises(ValueError, match="method"):
        sj.refine(scene.tracks, init, method="newton")
    with pytest.raises(ValueError, match="loss"):
        sj.refine(scene.tracks, init, loss="l1")
    with pytest.raises(ValueError, match=r"tracks.*\(F, P, 2\)"):
        sj.refine(scene.tracks[..., 0], init)
    with pytest.raises(ValueError, match="mask"):
        sj.refine(scene.tracks, init, mask=np.ones((F, P + 1), bool))
    with pytest.raises(ValueError, match="init.points"):
        sj.refine(scene.tracks[:, :-1], init)
    with pytest.raises(ValueError, match="Reconstruction"):
        sj.refine(scene.tracks, {"points": init.points})


# ------------------------------------------------------------------------------------ differentiability


def test_implicit_gradient_matches_finite_differences():
    """The implicit gradient against Richardson-extrapolated central differences, tolerance from both.

    The step and the tolerance come from the computation, not from one machine: ``nu``, the noise of where
    the solver stops, is measured at every evaluation point as the spread of f between two inits that reach
    the same optimum; a central difference at step h then carries a noise of at most ``nu / h`` and a
    truncation of ``c h**2``.
    Richardson's ``(4 D(h/2) - D(h)) / 3`` removes the h**2 term; what is left is bounded by the size of
    that correction, ``|D(h/2) - D(h)| / 3``, plus ``3 nu / h`` of noise. h is chosen well above the noise
    (at h = 1e-6 the difference sat below it, and its error differed between CPUs).
    """
    scene = _scene(seed=20, noise=2e-3, nF=5, nP=8)
    init = _perturbed(scene, seed=21)
    weights = jnp.asarray(np.random.default_rng(3).normal(size=(8, 3)))

    def f_from(start):
        def f(tracks):
            rec = sj.refine(
                tracks, start, options=sj.LMOptions(rtol=1e-14, atol=1e-14), try_mirror=False, throw=False
            )
            return jnp.sum(weights * rec.points) + jnp.sum(rec.depths)

        return f

    f, f_other = f_from(init), f_from(_perturbed(scene, seed=22))
    tracks = scene.tracks
    grad_f = jax.jit(jax.grad(f))  # one program: an eager grad compiles each piece of refine on its own
    g = grad_f(tracks)
    assert np.all(np.isfinite(np.asarray(g)))
    tiny = 8 * np.finfo(float).eps
    rng = np.random.default_rng(4)
    h = 3e-4

    def richardson(d):
        """Richardson's derivative along d and its error bound (truncation and stopping noise)."""
        nu = [0.0]

        def value(x):
            a, b = float(f(x)), float(f_other(x))
            nu[0] = max(nu[0], abs(a - b) + tiny * abs(a))  # where the solver stops, from two inits
            return a

        def central(step):
            return (value(tracks + step * d) - value(tracks - step * d)) / (2 * step)

        D1, D2 = central(h), central(h / 2)
        return (4 * D2 - D1) / 3, abs(D2 - D1) / 3 + 3 * nu[0] / h

    for _ in range(3):
        d = jnp.asarray(rng.normal(size=tracks.shape))
        estimate, bound = richardson(d)
        exact = float(jnp.sum(g * d))
        assert bound < 1e-3 * abs(exact)  # the check is sharp: noise and truncation are small here
        assert abs(exact - estimate) <= 2 * bound, (exact, estimate, bound)
    # forward mode through the same implicit derivative: its program stops the solver at its own iterate,
    # so it agrees with reverse mode within the same bound as the finite difference
    d = jnp.asarray(rng.normal(size=tracks.shape))
    jvp_f = jax.jit(lambda t, d: jax.jvp(f, (t,), (d,))[1])
    jvp = jvp_f(tracks, d)
    _, bound = richardson(d)
    assert abs(float(jvp) - float(jnp.sum(g * d))) <= 2 * bound
    # no host callback (eqx.error_if) in the differentiated programs, so that they persist in JAX's
    # compilation cache (sfm_jax/_adjoint.py; optimistix's own adjoint puts two in each)
    for program, args in ((grad_f, (tracks,)), (jvp_f, (tracks, d))):
        assert "callback" not in program.lower(*args).as_text()


def test_public_names():
    import inspect

    from sfm_jax import refinement, robust, solve

    assert inspect.isfunction(sj.refine) and sj.refine is refinement.refine
    params = inspect.signature(sj.refine).parameters
    assert list(params)[:2] == ["tracks", "init"] and "throw" in params and "force" in params
    assert "Poelman & Kanade 1997 section 5" in sj.refine.__doc__
    assert sj.reject_outliers is robust.reject_outliers
    assert sj.SolverStats is solve.SolverStats and sj.LMOptions is solve.LMOptions
    assert not hasattr(sj, "RefineStats")
    assert sj.refine is refinement.refine


def test_refine_is_the_function_in_a_fresh_process():
    """No import-order trick: ``sfm_jax.refine`` is the function however the package is imported."""
    import subprocess
    import sys

    code = (
        "import inspect, sfm_jax as sj\n"
        "from sfm_jax import refine\n"
        "assert inspect.isfunction(sj.refine) and refine is sj.refine\n"
        "import sfm_jax.refinement\n"
        "assert sj.refine is sfm_jax.refinement.refine\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.parametrize("n", [None, 2])
def test_refine_leaves_the_blas_threads_as_it_found_them(n):
    """``refine`` limits the OpenBLAS threads for the call and restores them (no process setting left
    changed); the result is the same whatever the setting before."""
    from sfm_jax import runtime

    scene = _scene(noise=1e-3)  # this file's shape and options: programs compiled by other tests here
    init = _perturbed(scene)
    before = runtime.blas_threads()
    a = sj.refine(scene.tracks, init, throw=False)
    assert runtime.blas_threads() == before
    if n is not None and before:
        runtime.limit_blas_threads(n)
        try:
            b = sj.refine(scene.tracks, init, throw=False)
            assert runtime.blas_threads() == (n,) * len(before)
        finally:
            for _ in before:
                runtime.limit_blas_threads(before[0])
        np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    assert runtime.blas_threads() == before


def test_enable_compilation_cache(tmp_path):
    prev = jax.config.jax_compilation_cache_dir
    try:
        path = sj.runtime.enable_compilation_cache(str(tmp_path / "cache"))
        assert jax.config.jax_compilation_cache_dir == path
    finally:
        jax.config.update("jax_compilation_cache_dir", prev)


# ------------------------------------------------------------------------------ hard and soft failures


def _with_result(rec, name):
    return eqx.tree_at(lambda r: r.result, rec, getattr(RESULTS, name))


@pytest.mark.parametrize("code", ["rank_deficient", "nonfinite", "insufficient_data", "degenerate"])
def test_refine_from_a_hard_failure_is_bad_init_unless_forced(code):
    from sfm_jax._results import ResultError

    scene = _scene()
    init = _with_result(_perturbed(scene), code)
    rec = sj.refine(scene.tracks, init, throw=False)
    assert rec.result == RESULTS.bad_init and rec.stats.init_result == getattr(RESULTS, code)
    forced = sj.refine(scene.tracks, init, throw=False, force=True)
    assert forced.result == RESULTS.successful
    with pytest.raises(ResultError) as info:  # eager: a plain exception whose first line is the message
        sj.refine(scene.tracks, init)
    assert str(info.value).startswith("refine was started from a reconstruction that had failed hard")
    assert "RESULTS.bad_init" in str(info.value)


def test_refine_from_a_soft_failure_goes_on_and_says_it_recovered():
    scene = _scene(noise=1e-3)
    rec = sj.refine(scene.tracks, _with_result(_perturbed(scene), "not_positive_definite"))
    assert rec.result == RESULTS.successful
    assert rec.stats.init_result == RESULTS.not_positive_definite
    assert "started from not_positive_definite: recovered" in rec.stats.summary()


def test_refine_never_succeeds_on_coincident_points():
    """Every point at one pixel: zero cost by collapse is not a success (issue 16)."""
    rng = np.random.default_rng(0)
    tracks = jnp.asarray(0.1 + 1e-11 * rng.normal(size=(F, P, 2)))
    rec = sj.refine(tracks, _perturbed(_scene()), throw=False)
    assert rec.result == RESULTS.collapsed
    fact = sj.factorize(tracks, throw=False)
    assert fact.result == RESULTS.degenerate
    assert sj.refine(tracks, fact, throw=False).result == RESULTS.bad_init


def test_refine_never_succeeds_on_a_static_camera():
    """The same frame F times: the cameras do not move; refine must not report success (issue 16)."""
    scene = _scene(noise=1e-4)
    tracks = jnp.broadcast_to(scene.tracks[:1], scene.tracks.shape)
    fact = sj.factorize(tracks, throw=False)
    assert fact.result == RESULTS.rank_deficient
    assert sj.refine(tracks, fact, throw=False).result == RESULTS.bad_init
    assert sj.refine(tracks, fact, throw=False, force=True).result == RESULTS.collapsed


def test_reject_outliers_does_nothing_on_a_zero_or_nonfinite_mean():
    scene = _scene()
    import dataclasses

    exact = dataclasses.replace(_perturbed(scene, sigma=0.0), model="perspective")  # the truth
    out = sj.reject_outliers(scene.tracks, exact)  # round-off only: mean error ~1e-17
    assert not bool(out.applied) and bool(jnp.all(out.keep))
    bad = eqx.tree_at(lambda r: r.points, exact, exact.points.at[0].set(jnp.nan))
    out = sj.reject_outliers(scene.tracks, bad)
    noisy = sj.reject_outliers(_scene(noise=1e-3).tracks, exact)
    assert not bool(out.applied) and bool(jnp.all(out.keep))
    assert bool(noisy.applied)


def test_readable_summaries():
    scene = _scene(noise=1e-3)
    rec = sj.refine(scene.tracks, _perturbed(scene))
    text = repr(rec.stats)
    assert text.startswith("SolverStats(joint/cholesky: RMS reprojection error")
    assert "result successful" in text
    assert "px" in rec.stats.summary(focal=1000.0)
    assert "perspective, 10 frames x 16 points, result successful" in repr(rec)
    assert "first frame's depth is 1" in rec.summary()
    assert repr(RESULTS.successful).endswith("RESULTS<successful>")
    assert "RESULTS<rank_deficient: The registered" in repr(RESULTS.rank_deficient)
    err = _errors(rec, scene)
    assert re.match(r"Errors\(rotation [0-9.e-]+ deg, shape [0-9.e-]+, x-y offset", repr(err))
    batched = jax.vmap(lambda r: r)(jax.tree.map(lambda x: jnp.stack([x, x]), err))
    assert repr(batched).startswith("Errors(mean of 2: rotation")
    # under tracing, the default field-by-field repr (no error)
    jax.jit(lambda r: (repr(r), r)[1])(rec.stats)


def test_pixels_are_named():
    scene = _scene(noise=1e-3)
    px = sj.denormalize_tracks(scene.tracks, 800.0, (320.0, 240.0))
    from sfm_jax._checks import PixelCoordinatesWarning

    with pytest.warns(PixelCoordinatesWarning, match="sj.normalize_tracks"):
        sj.factorize(px, throw=False)
    with pytest.warns(PixelCoordinatesWarning, match="looks like pixels"):
        sj.refine(px, _perturbed(scene), throw=False, max_steps=1)
    # jit and vmap are untouched (nothing concrete to look at)
    jax.jit(lambda t: sj.factorize(t, throw=False))(px)
    jax.vmap(lambda t: sj.factorize(t, throw=False).result._value)(px[None])
