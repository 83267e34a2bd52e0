"""sj.bundle_adjust: the sparse engine against the file, Ceres, the dense refiner and the truth."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax import intrinsics
from sfm_jax._results import RESULTS
from sfm_jax.bundle import (
    analyze,
    bundle_adjust,
    cost,
    intrinsics_covariance,
    problem_from_tracks,
    synthetic_sequence,
)
from sfm_jax.reconstruction import Reconstruction
from sfm_jax.solve import LMOptions, SolverStats

BAL = Path(__file__).parent / "data" / "bal-ladybug-problem-49-7776-pre-shrink-1800.txt"


def _bal():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sj.io.load_bal(BAL)


# ------------------------------------------------------------------------------------------ camera models


def test_camera_models_match_their_formulas():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(5, 3)) + [0, 0, 5]
    x, y = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    r2 = x * x + y * y
    f, cx, cy, k1, k2 = 700.0, 3.0, -2.0, -0.2, 0.05
    d = f * (1 + k1 * r2 + k2 * r2 * r2)
    cases = {
        "normalized": ((), np.stack([x, y], 1)),
        "pinhole": ((f, cx, cy), np.stack([f * x + cx, f * y + cy], 1)),
        "pinhole_fxfy": ((f, 1.1 * f, cx, cy), np.stack([f * x + cx, 1.1 * f * y + cy], 1)),
        "radial": ((f, cx, cy, k1, k2), np.stack([d * x + cx, d * y + cy], 1)),
        "bal": ((f, k1, k2), np.stack([d * x, d * y], 1)),
    }
    for name, (k, want) in cases.items():
        got = intrinsics.project_points(name, X, jnp.asarray(k, float))
        np.testing.assert_allclose(got, want, rtol=1e-13, err_msg=name)
    with pytest.raises(ValueError, match="must be one of"):
        intrinsics.get_model("fisheye")


# --------------------------------------------------------------------------------------------- BAL / Ceres


@pytest.mark.slow
def test_reaches_ceres_optimum_on_shrink_1800():
    prob = _bal()
    res = bundle_adjust(prob, camera_model="bal")
    assert res.result == RESULTS.successful
    # initial cost = the cost computed directly from the file's numbers (points behind dropped, as Ceres)
    np.testing.assert_allclose(res.stats.initial_cost, cost(prob), rtol=1e-12)
    np.testing.assert_allclose(res.stats.initial_cost, 234409.43, atol=0.01)
    assert float(res.stats.final_cost) <= 2945.24 * (1 + 1e-4)  # Ceres 2.2 through pycolmap: 2,945.24
    assert int(res.stats.num_steps) <= 20
    np.testing.assert_allclose(res.stats.final_cost, cost(res.problem), rtol=1e-10)
    # long tracks (4.4 pairs per observation) and 10,863 observations: PCG, in float64
    assert res.stats.linear_solver == "pcg" and int(res.stats.cg_iterations) > 0
    # the direct solver reaches the same optimum
    chol = bundle_adjust(prob, options=LMOptions(linear_solver="cholesky"))
    assert float(chol.stats.final_cost) <= 2945.24 * (1 + 1e-4)
    assert int(chol.stats.cg_iterations) == 0
    # and so does PCG with float32 point-elimination products (costs and steps still in float64)
    pcg32 = bundle_adjust(
        prob, options=LMOptions(linear_solver="pcg", schur_precision="float32", jacobian_precision="float64")
    )
    assert float(pcg32.stats.final_cost) <= 2945.24 * (1 + 1e-4)
    assert pcg32.problem.points.dtype == jnp.float64
    chol32 = bundle_adjust(prob, options=LMOptions(linear_solver="cholesky", schur_precision="float32"))
    assert float(chol32.stats.final_cost) <= 2945.24 * (1 + 1e-4)
    # and with float32 Jacobian blocks as well (the fastest configuration on problem-49)
    fast = bundle_adjust(
        prob, options=LMOptions(linear_solver="pcg", schur_precision="float32", jacobian_precision="float32")
    )
    assert fast.result == RESULTS.successful
    assert float(fast.stats.final_cost) <= 2945.24 * (1 + 1e-4)
    np.testing.assert_allclose(fast.stats.final_cost, cost(fast.problem), rtol=1e-10)
    # behind="keep" is BAL's own definition of the cost
    keep = bundle_adjust(prob, behind="keep", max_steps=1, throw=False)
    np.testing.assert_allclose(keep.stats.initial_cost, cost(prob, behind="keep"), rtol=1e-12)


@pytest.mark.slow
def test_bal_problem_small_solve_matches_cost_function():
    # a few steps on the real file: the initial cost is the file's, the cost only decreases
    prob = _bal()
    res = bundle_adjust(prob, max_steps=2, throw=False)
    np.testing.assert_allclose(res.stats.initial_cost, cost(prob), rtol=1e-12)
    assert float(res.stats.final_cost) < 0.2 * float(res.stats.initial_cost)
    assert res.result == RESULTS.not_converged
    assert int(res.stats.num_behind_initial) == 31


# ------------------------------------------------------------------------------- agreement with sj.refine


def _recon(R, t, S):
    F, P = R.shape[0], S.shape[0]
    return Reconstruction(
        rotations=R,
        positions=t,
        points=S,
        depths=jnp.ones(F),
        M=jnp.zeros((2 * F, 3)),
        T=jnp.zeros(2 * F),
        singular_values=jnp.zeros(min(2 * F, P)),
        Q=jnp.eye(3),
        result=RESULTS.successful,
        model="perspective",
    )


def test_agrees_with_dense_refine_on_fully_visible_data():
    truth, init = synthetic_sequence(6, 40, camera_model="normalized", noise_px=1e-3, perturb=0.02, seed=3)
    res = bundle_adjust(
        init, options=LMOptions(rtol=1e-14, atol=1e-16, xtol=1e-14), max_steps=200, throw=False
    )
    assert res.result in (RESULTS.successful, RESULTS.not_converged)
    F, P = 6, 40
    tracks = jnp.zeros((F, P, 2)).at[init.camera_index, init.point_index].set(init.observations)
    ref = sj.refine(
        tracks,
        _recon(init.rotations, init.positions, init.points),
        try_mirror=False,
        options=LMOptions(rtol=1e-14, atol=1e-16, xtol=1e-14),
        max_steps=200,
        throw=False,
    )
    # one engine, one cost convention: 0.5 sum |e|^2 in both
    assert isinstance(ref.stats, SolverStats) and isinstance(res.stats, SolverStats)
    np.testing.assert_allclose(res.stats.final_cost, ref.stats.final_cost, rtol=1e-9)
    np.testing.assert_allclose(res.stats.initial_cost, ref.stats.initial_cost, rtol=1e-12)


@pytest.mark.parametrize("solver", ["pcg", "cholesky"])
def test_float32_schur_products_reach_the_float64_optimum(solver):
    # a partial-visibility synthetic sequence with per-camera radial intrinsics: the float32 products only
    # change the LM steps, not the cost they are judged by, so both precisions end at the same minimum
    _, init = synthetic_sequence(
        10, 150, track_length=(3, 7), camera_model="radial", shared=False, perturb=0.02, seed=4
    )
    kw: dict[str, Any] = dict(fixed=("cx", "cy", "k2"), max_steps=60)
    f64: dict[str, Any] = dict(schur_precision="float64", jacobian_precision="float64")
    r64 = bundle_adjust(init, options=LMOptions(linear_solver=solver, rtol=1e-12, **f64), **kw)
    f32: dict[str, Any] = dict(f64, schur_precision="float32")
    r32 = bundle_adjust(init, options=LMOptions(linear_solver=solver, rtol=1e-12, **f32), **kw)
    assert r32.result == RESULTS.successful
    assert (int(r32.stats.cg_iterations) > 0) == (solver == "pcg")
    np.testing.assert_allclose(r32.stats.final_cost, r64.stats.final_cost, rtol=1e-8)
    np.testing.assert_allclose(r32.stats.final_cost, cost(r32.problem), rtol=1e-10)


@pytest.mark.parametrize(
    ("solver", "shared", "loss"),
    [
        ("pcg", False, "squared"),
        ("cholesky", False, "squared"),
        pytest.param("pcg", False, "huber", marks=pytest.mark.slow),
        pytest.param("pcg", True, "squared", marks=pytest.mark.slow),
    ],
)
def test_float32_jacobian_blocks_reach_the_float64_optimum(solver, shared, loss):
    # float32 Jacobian blocks (and float32 Schur products) only change the LM steps: the residuals, costs,
    # normal-equation sums and gain ratio stay in float64, so both end at the same minimum
    _, init = synthetic_sequence(
        10, 150, track_length=(3, 7), camera_model="radial", shared=shared, perturb=0.02, seed=4
    )
    # (one shared focal length converges slowly in both precisions: 70 to 100 steps at rtol=1e-12)
    kw: dict[str, Any] = dict(fixed=("cx", "cy", "k2"), max_steps=150, loss=loss)
    f64: dict[str, Any] = dict(schur_precision="float64", jacobian_precision="float64")
    r64 = bundle_adjust(init, options=LMOptions(linear_solver=solver, rtol=1e-12, **f64), **kw)
    fast = LMOptions(
        linear_solver=solver, rtol=1e-12, schur_precision="float32", jacobian_precision="float32"
    )
    r32 = bundle_adjust(init, options=fast, **kw)
    assert r32.result == RESULTS.successful
    assert r32.problem.points.dtype == jnp.float64
    np.testing.assert_allclose(r32.stats.final_cost, r64.stats.final_cost, rtol=1e-8)
    np.testing.assert_allclose(r32.stats.initial_cost, r64.stats.initial_cost, rtol=1e-14)
    # the minimum is flat along the intrinsics (f 3e-6, k1 5e-5 relative apart at rtol=1e-12): same cost
    np.testing.assert_allclose(r32.problem.intrinsics, r64.problem.intrinsics, rtol=1e-3)


def test_auto_linear_solver_takes_pcg_for_long_tracks_on_lists():
    from sfm_jax.solve import AUTO_PCG_PAIRS_PER_OBSERVATION as K
    from sfm_jax.solve import auto_linear_solver

    n = 10_000
    assert auto_linear_solver(441, int(K * n), 9, n) == "cholesky"
    assert auto_linear_solver(441, int(K * n) + 1, 9, n) == "pcg"
    assert auto_linear_solver(441, int(K * n) + 1, 9) == "cholesky"  # grids: the size rule only
    assert auto_linear_solver(18_000, n, 9, n) == "pcg"


def test_default_precisions_are_float32_then_float64_under_pcg():
    # "auto": float64 under Cholesky; float32 products and Jacobian blocks under PCG, on observation lists
    # until the termination test passes, then float64 blocks until it passes again; a float32 problem
    # stays in float32 throughout; a small list problem stays in its dtype
    from sfm_jax.solve import AUTO_FLOAT32_MIN_OBSERVATIONS as M

    o = LMOptions()
    for n in (M, 10 * M):
        assert o.precisions("pcg", jnp.float64, "list", n) == ("float32", "float32")
        assert o.phased("pcg", jnp.float64, "list", n)
    assert o.precisions("pcg", jnp.float64, "list", M - 1) == (None, None)
    assert not o.phased("pcg", jnp.float64, "list", M - 1)
    assert o.precisions("pcg", jnp.float64, "grid", M - 1) == ("float32", "float32")  # grids: unchanged
    explicit32 = LMOptions(jacobian_precision="float32", schur_precision="float32")
    assert explicit32.precisions("pcg", jnp.float64, "list", M - 1) == ("float32", "float32")
    for layout in ("grid", "list"):
        assert o.precisions("pcg", jnp.float64, layout) == ("float32", "float32")
        assert o.precisions("cholesky", jnp.float64, layout) == (None, None)
        assert o.precisions("pcg", jnp.float32, layout) == (None, None)
        assert not o.phased("cholesky", jnp.float64, layout)
    assert o.phased("pcg", jnp.float64, "list")
    assert not o.phased("pcg", jnp.float64, "grid")
    assert not o.phased("pcg", jnp.float32, "list")
    assert LMOptions(schur_precision="float64").precisions("pcg", jnp.float64) == (None, "float32")
    explicit = LMOptions(jacobian_precision="float32")
    assert explicit.precisions("cholesky", jnp.float64, "list") == (None, "float32")
    assert not explicit.phased("pcg", jnp.float64, "list")


@pytest.mark.parametrize("solver", ["pcg", "cholesky"])
def test_default_precisions_reach_the_float64_optimum(solver, monkeypatch):
    # the float64 phase ends where float64 blocks end: the costs agree to the stopping rule's resolution
    # (rtol=1e-12 here: the last accepted steps' decrease, far below the 1e-8 asserted); the float32
    # phase applies at this size once its observation threshold is lowered
    from sfm_jax.solve import _options

    monkeypatch.setattr(_options, "AUTO_FLOAT32_MIN_OBSERVATIONS", 0)
    _, init = synthetic_sequence(
        10, 150, track_length=(3, 7), camera_model="radial", shared=False, perturb=0.02, seed=4
    )
    kw: dict[str, Any] = dict(fixed=("cx", "cy", "k2"), max_steps=150)
    f64: dict[str, Any] = dict(schur_precision="float64", jacobian_precision="float64")
    r64 = bundle_adjust(init, options=LMOptions(linear_solver=solver, rtol=1e-12, **f64), **kw)
    rdef = bundle_adjust(init, options=LMOptions(linear_solver=solver, rtol=1e-12), **kw)
    assert rdef.result == RESULTS.successful
    assert (int(rdef.stats.cg_iterations) > 0) == (solver == "pcg")
    assert rdef.problem.points.dtype == jnp.float64
    np.testing.assert_allclose(rdef.stats.final_cost, r64.stats.final_cost, rtol=1e-8)
    np.testing.assert_allclose(rdef.stats.final_cost, cost(rdef.problem), rtol=1e-10)


def test_default_precisions_honour_float32_problems():
    _, init = synthetic_sequence(6, 60, track_length=(3, 5), camera_model="bal", perturb=0.01, seed=2)
    init32 = jax.tree.map(
        lambda v: v.astype(jnp.float32) if jnp.issubdtype(v.dtype, jnp.floating) else v, init
    )
    res = bundle_adjust(init32, throw=False)
    assert res.problem.points.dtype == jnp.float32
    assert res.stats.final_cost.dtype == jnp.float32
    assert float(res.stats.final_cost) < float(res.stats.initial_cost)


def test_jacobian_precision_is_checked():
    _, init = synthetic_sequence(4, 30, track_length=(2, 4), camera_model="bal", seed=1)
    with pytest.raises(ValueError, match="jacobian_precision"):
        bundle_adjust(init, options=LMOptions(jacobian_precision="float16"))  # pyright: ignore[reportArgumentType]


# ----------------------------------------------------------------------------------- recovering the truth


@pytest.mark.slow
@pytest.mark.parametrize("shared", [True, False])
def test_recovers_focal_length_and_k1_within_their_standard_deviations(shared):
    truth, init = synthetic_sequence(
        8, 120, camera_model="radial", shared=shared, noise_px=0.5, perturb=0.02, seed=1
    )
    fixed = ("cx", "cy", "k2")
    res = bundle_adjust(init, fixed=fixed)
    cov = intrinsics_covariance(res.problem, fixed=fixed)
    assert cov.names == ("f", "k1")
    assert int(cov.rank_deficiency) == 7  # the similarity gauge only
    want = np.asarray(truth.intrinsics)[..., [0, 3]]
    z = np.abs(np.asarray(cov.values) - want) / np.asarray(cov.std)
    # first-order standard deviations: within 3 sigma each, and of the right size on average
    assert np.all(z < 3.0), z
    np.testing.assert_allclose(float(cov.sigma), 0.5, rtol=0.2)


# --------------------------------------------------------------------------------------------- bad input


def test_bad_input_raises_naming_the_argument():
    prob = _bal()
    with pytest.raises(ValueError, match="fixed=.*must name intrinsics.*got \\['cx'\\]"):
        bundle_adjust(prob, fixed=("cx",))
    with pytest.raises(ValueError, match="linear_solver"):
        bundle_adjust(prob, options=LMOptions(linear_solver="qr"))  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="schur_precision"):
        bundle_adjust(prob, options=LMOptions(linear_solver="pcg", schur_precision="float16"))  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="camera_model"):
        bundle_adjust(prob, camera_model="fisheye")
    with pytest.raises(ValueError, match="intrinsics=.*must have shape \\(49, 5\\) or \\(5,\\)"):
        bundle_adjust(prob, camera_model="radial")
    bad = dataclasses.replace(prob, camera_index=prob.camera_index.at[3].set(49))
    with pytest.raises(ValueError, match="camera_index=.*must lie in \\[0, 49\\).*observation 3"):
        bundle_adjust(bad)
    bad = dataclasses.replace(prob, point_index=prob.point_index[:-1])
    with pytest.raises(ValueError, match="point_index=.*must have shape"):
        bundle_adjust(bad)
    with pytest.raises(ValueError, match="must be a BundleProblem"):
        bundle_adjust("problem.txt")  # pyright: ignore[reportArgumentType]  (the error is the test)


def test_nonfinite_start_is_reported_not_raised_with_throw_false():
    # same shapes and options as test_agrees_with_dense_refine: the compiled solve is reused
    truth, init = synthetic_sequence(6, 40, camera_model="normalized", noise_px=1e-3, perturb=0.02, seed=3)
    bad = dataclasses.replace(init, points=init.points.at[0, 0].set(jnp.nan))
    opts: dict[str, Any] = dict(options=LMOptions(rtol=1e-14, atol=1e-16, xtol=1e-14), max_steps=200)
    res = bundle_adjust(bad, throw=False, **opts)
    assert res.result == RESULTS.nonfinite
    with pytest.raises(Exception, match="non-finite"):
        jax.block_until_ready(bundle_adjust(bad, **opts).problem.points)


# ------------------------------------------------------------------------------------------- constructors


def test_problem_from_tracks_and_layout():
    truth, _ = synthetic_sequence(5, 12, camera_model="pinhole", noise_px=0.0, seed=2)
    F, P = 5, 12
    pix = np.full((F, P, 2), np.nan)
    pix[np.asarray(truth.camera_index), np.asarray(truth.point_index)] = np.asarray(truth.observations)
    mask = np.isfinite(pix[..., 0])
    mask[0, :3] = False
    pix[~mask] = np.nan
    tracks = sj.io.Tracks(
        pixels=pix,
        mask=mask,
        weights=None,
        frame_ids=np.arange(F),
        point_ids=np.arange(P),
        focal=800.0,
        principal_point=(0.0, 0.0),
    )
    prob = problem_from_tracks(tracks, truth.rotations, truth.positions, truth.points, camera_model="pinhole")
    assert prob.num_observations == F * P - 3
    np.testing.assert_allclose(prob.intrinsics, [800.0, 0.0, 0.0])
    np.testing.assert_allclose(cost(prob), 0.0, atol=1e-18)
    lay = analyze(prob)
    assert lay.pair_tabs is not None and lay.same_camera_pairs is not None
    assert np.all(np.diff(np.asarray(lay.pt)) >= 0)
    assert sum(int(np.sum(np.asarray(ti) < prob.num_observations)) for ti, _, _ in lay.pair_tabs) + int(
        lay.same_camera_pairs[0].shape[0]
    ) == sum(n * (n - 1) // 2 for n in np.bincount(np.asarray(prob.point_index)))


def test_gradient_programs_carry_no_host_callback():
    """The default adjoint puts no eqx.error_if into a differentiated solve, so its program persists in
    JAX's compilation cache (sfm_jax/_adjoint.py; lowering only: the values are checked by the slow test
    below and by tests/test_refine.py)."""
    _, init = synthetic_sequence(3, 8, camera_model="normalized", noise_px=1e-3, perturb=0.01, seed=5)

    def final_cost(obs):
        res = bundle_adjust(dataclasses.replace(init, observations=obs), max_steps=5, throw=False)
        return res.stats.final_cost

    assert "callback" not in jax.jit(jax.grad(final_cost)).lower(init.observations).as_text()


@pytest.mark.slow
def test_implicit_gradient_through_the_optimum():
    """d(final cost)/d(observations) = -(predicted - observed) at the optimum (envelope theorem), and the
    refined points' derivative matches finite differences of the solve."""
    truth, init = synthetic_sequence(4, 12, camera_model="normalized", noise_px=1e-3, perturb=0.01, seed=5)
    opts: dict[str, Any] = dict(
        options=LMOptions(rtol=1e-14, atol=1e-16, xtol=1e-14), max_steps=100, throw=False
    )

    def final_cost(obs):
        return bundle_adjust(dataclasses.replace(init, observations=obs), **opts).stats.final_cost

    g = jax.grad(final_cost)(init.observations)
    res = bundle_adjust(init, **opts)
    e, _ = sj.bundle.reprojection_errors(res.problem)
    np.testing.assert_allclose(g, -e, atol=1e-9)

    def reprojection(obs):  # gauge invariant: the refined model's predicted observations
        p = bundle_adjust(dataclasses.replace(init, observations=obs), **opts).problem
        return sj.bundle.reprojection_errors(p)[0] + obs

    # Finite differences of re-solves are only as good as the re-solves. LM accepts a step by the decrease
    # of the cost, which it cannot resolve below the cost's rounding (~eps x cost ~ 4e-21 here), so each
    # re-solve stops within delta ~ 3e-11 of the optimum in the reprojections (measured: a restart from the
    # returned optimum still moves them by 1e-11, and rtol = atol = 0 so that no tolerance stops it earlier).
    # A central difference at h = 1e-6 carries delta / h ~ 3e-5 of solver noise (the old failure), and no h
    # brings a two-point difference below ~1.5e-6 (its truncation h^2 |f'''| / 6 is ~800 h^2 here). The
    # five-point stencil at h = 1e-4 has noise <= (8 + 8 + 1 + 1) delta / (12 h) = 1.5 delta / h ~ 5e-7 and
    # truncation h^4 |f^(5)| / 30 ~ 3e-9 (5e-8 measured at h = 2e-4): a total below 1e-6.
    opts = dict(opts, options=LMOptions(rtol=0.0, atol=0.0, xtol=1e-14))
    v = jnp.zeros_like(init.observations).at[3, 0].set(1.0)
    _, jv = jax.jvp(reprojection, (init.observations,), (v,))
    h = 1e-4
    f = {k: reprojection(init.observations + k * h * v) for k in (-2, -1, 1, 2)}
    fd = (8 * (f[1] - f[-1]) - (f[2] - f[-2])) / (12 * h)
    np.testing.assert_allclose(jv, fd, atol=1e-6)


@pytest.mark.slow
def test_robust_loss_resists_an_outlier():
    truth, init = synthetic_sequence(6, 40, camera_model="pinhole", noise_px=0.3, perturb=0.01, seed=7)
    bad = dataclasses.replace(init, observations=init.observations.at[5].add(jnp.array([40.0, -30.0])))
    fixed = ("f", "cx", "cy")
    sq = bundle_adjust(bad, fixed=fixed)
    hub = bundle_adjust(bad, fixed=fixed, loss="huber", loss_scale=1.0)
    e_sq, _ = sj.bundle.reprojection_errors(sq.problem)
    e_hub, _ = sj.bundle.reprojection_errors(hub.problem)
    others = np.ones(bad.num_observations, bool)
    others[5] = False
    # the robust fit explains the other observations at the noise level and leaves the outlier out
    assert float(np.sqrt(np.mean(np.asarray(e_hub)[others] ** 2))) < 0.4
    assert float(np.sqrt(np.mean(np.asarray(e_hub)[others] ** 2))) < float(
        np.sqrt(np.mean(np.asarray(e_sq)[others] ** 2))
    )
    assert float(np.linalg.norm(e_hub[5])) > 40.0


def test_no_deprecated_names():
    for name in ("refine_sparse", "estimate_focal", "FocalEstimate", "BundleStats"):
        assert not hasattr(sj.bundle, name)


@pytest.mark.parametrize("chunk", [None, 40])
def test_reduced_matrix_is_the_dense_schur_complement(monkeypatch, chunk):
    # the explicit reduced camera system (pair-table products, one per bucket or in chunks with a
    # remainder) against the Schur complement of a dense Jacobian assembled from the same blocks
    from sfm_jax.bundle import _adjust
    from sfm_jax.solve import _list_linearize as ln
    from sfm_jax.solve import _list_reduced as _reduced

    if chunk is not None:
        monkeypatch.setattr(_reduced, "PAIR_CHUNK", chunk)
    _, prob = synthetic_sequence(
        8, 60, track_length=(2, 6), camera_model="radial", shared=False, perturb=0.02, seed=5
    )
    model = intrinsics.get_model("radial")
    spec = _adjust._spec(prob, model, False, ("cx", "cy", "k2"), "squared", "drop")
    base = _adjust._base_intrinsics(jnp.asarray(prob.intrinsics), spec, prob.num_cameras)
    free = spec.free
    lay = analyze(prob)
    if chunk is not None:  # some bucket is looped over in chunks, with a remainder
        rows = [(ti.shape[0], max(1, chunk // ti.shape[1])) for ti, _, _ in lay.pair_tabs]
        assert any(r < n and n % r for n, r in rows), rows
    kc = base[:, jnp.asarray(free)]
    ks = jnp.zeros((0,), kc.dtype)
    obs = prob.observations[lay.order]
    scale = jnp.asarray(1.0)
    b = ln.linearize(prob.rotations, prob.translations, kc, ks, prob.points, base, obs, spec, lay, scale)
    ne = ln.normal_equations(b, lay)
    diag = ln.damping(ne)
    mu = jnp.asarray(0.3)
    Binv = _reduced.point_inverse(ne, mu, diag[1])
    S = _reduced.reduced_matrix(b, ne, lay, mu, diag, Binv)
    C, P, N, dc = prob.num_cameras, prob.num_points, b.Jc.shape[0], b.Jc.shape[-1]
    cam, pt = np.asarray(lay.cam), np.asarray(lay.pt)
    J = np.zeros((2 * N, C * dc + 3 * P))
    for i in range(N):
        J[2 * i : 2 * i + 2, cam[i] * dc : (cam[i] + 1) * dc] = np.asarray(b.Jc[i])
        J[2 * i : 2 * i + 2, C * dc + 3 * pt[i] : C * dc + 3 * pt[i] + 3] = np.asarray(b.Jp[i])
    H = J.T @ J
    D = np.diag(np.concatenate([np.asarray(diag[0]).ravel(), np.asarray(diag[1]).ravel()]))
    H = H + float(mu) * D
    n = C * dc
    expected = H[:n, :n] - H[:n, n:] @ np.linalg.solve(H[n:, n:], H[n:, :n])
    np.testing.assert_allclose(np.asarray(S), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


@pytest.mark.parametrize("bound", [1, 7, 2401, 1 << 16, (1 << 16) + 1, 10**6, 1 << 33])
def test_layout_radix_argsort_is_numpys_stable_argsort(bound):
    from sfm_jax.solve._observation_layout import _argsort_stable

    keys = np.random.default_rng(bound % 1000).integers(0, bound, 20_000)
    np.testing.assert_array_equal(_argsort_stable(keys, bound), np.argsort(keys, kind="stable"))


def test_bundle_adjust_leaves_the_blas_threads_as_it_found_them():
    """The OpenBLAS threads are limited for the call and restored after; the result does not depend on
    the process's setting."""
    from sfm_jax import runtime

    _, init = synthetic_sequence(6, 40, camera_model="normalized", noise_px=1e-3, perturb=0.02, seed=3)
    before = runtime.blas_threads()
    a = bundle_adjust(init, throw=False)
    assert runtime.blas_threads() == before
    if before:
        runtime.limit_blas_threads(2)
        try:
            b = bundle_adjust(init, throw=False)
            assert runtime.blas_threads() == (2,) * len(before)
        finally:
            runtime.limit_blas_threads(before[0])
        np.testing.assert_array_equal(np.asarray(a.problem.points), np.asarray(b.problem.points))
    assert runtime.blas_threads() == before


@pytest.mark.parametrize("solver", ["pcg", "cholesky"])
def test_quickly_compiled_small_solve_reaches_the_same_optimum(solver, monkeypatch):
    """A small problem's solve compiles with the quick options (LLVM -O0, classic emitters), a larger one
    with the tuned options: the same algorithm, so both stop at the same optimum, to the stopping rule's
    resolution (``rtol``: the last accepted step decreased the cost by less than that fraction)."""
    from sfm_jax.bundle import _adjust

    _, init = synthetic_sequence(8, 60, camera_model="bal", perturb=0.01, seed=5)
    used = []
    for quick, program in list(_adjust._solve_programs.items()):
        monkeypatch.setitem(
            _adjust._solve_programs,
            quick,
            lambda *a, p=program, q=quick, **k: (used.append(q), p(*a, **k))[1],
        )
    opts = LMOptions(linear_solver=solver, rtol=1e-10)
    small = bundle_adjust(init, options=opts)
    monkeypatch.setattr(_adjust, "QUICK_COMPILE_MAX_ELEMENTS", 0)
    large = bundle_adjust(init, options=opts)
    assert used == [(True, solver == "cholesky"), (False, solver == "cholesky")]
    assert small.result == large.result == RESULTS.successful
    np.testing.assert_allclose(small.stats.final_cost, large.stats.final_cost, rtol=1e-10)
    np.testing.assert_allclose(small.stats.final_cost, cost(small.problem), rtol=1e-10)
