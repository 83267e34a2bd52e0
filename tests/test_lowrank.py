"""Tests of sfm_jax.lowrank: weighted low-rank factorization with missing data (damped Wiberg / RW2P)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax.lowrank import affine_low_rank, low_rank


def band_mask(m, n, missing, rng, min_len):
    """Each column observed on one contiguous run of rows: features entering and leaving (a flyover)."""
    length = max(min_len, int(round((1.0 - missing) * m)))
    starts = np.sort(rng.integers(-length // 2, m - length // 2, size=n))
    starts = np.clip(starts, 0, m - length)
    rows = np.arange(m)[:, None]
    return (rows >= starts[None]) & (rows < starts[None] + length)


def low_rank_problem(m, n, r, noise, missing, seed):
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(m, r))
    V = rng.normal(size=(n, r))
    clean = U @ V.T
    W = clean + noise * rng.normal(size=(m, n))
    mask = np.ones((m, n), bool) if missing == 0 else band_mask(m, n, missing, rng, r + 2)
    return W, clean, mask


def is_ok(result):
    return np.asarray(result._value) == np.asarray(sj.RESULTS.successful._value)


def kkt(W, mask, U, V):
    """Stationarity of the masked cost in U and V, relative to the data scale."""
    R = np.where(mask, U @ V.T - W, 0.0)
    scale = np.linalg.norm(np.where(mask, W, 0.0)) * max(np.linalg.norm(U), np.linalg.norm(V))
    return max(np.abs(R @ V).max(), np.abs(R.T @ U).max()) / scale


# ---------------------------------------------------------------------------------------------
# Complete data: the SVD solution.
# ---------------------------------------------------------------------------------------------


def test_full_data_matches_truncated_svd():
    W, _, mask = low_rank_problem(20, 30, 3, 0.05, 0.0, 0)
    res = low_rank(W, mask, 3, num_starts=3)
    u, s, vt = np.linalg.svd(W)
    best = (u[:, :3] * s[:3]) @ vt[:3]
    assert res.U.shape == (20, 3) and res.V.shape == (30, 3)
    assert res.rms.shape == (3,) and res.result._value.shape == (3,)
    assert np.all(is_ok(res.result))
    np.testing.assert_allclose(res.U @ res.V.T, best, atol=1e-8)
    np.testing.assert_allclose(res.singular_values, s[:3], rtol=1e-8)
    np.testing.assert_allclose(res.rms, np.sqrt(np.sum(s[3:] ** 2) / W.size), rtol=1e-8)
    # balanced gauge: U^T U = V^T V = diag(s)
    np.testing.assert_allclose(res.U.T @ res.U, np.diag(s[:3]), atol=1e-8)
    np.testing.assert_allclose(res.V.T @ res.V, np.diag(s[:3]), atol=1e-8)


def test_affine_full_data_is_registration_plus_svd():
    W, _, mask = low_rank_problem(16, 25, 3, 0.05, 0.0, 1)
    W = W + np.random.default_rng(2).normal(size=(16, 1)) * 3.0  # a translation per row
    res = affine_low_rank(W, mask, num_starts=2)
    T = W.mean(axis=1)  # eq. 25
    u, s, vt = np.linalg.svd(W - T[:, None])
    assert np.all(is_ok(res.result))
    assert res.Mhat.shape == (16, 3) and res.Shat.shape == (3, 25) and res.T.shape == (16,)
    np.testing.assert_allclose(res.T, T, atol=1e-8)
    np.testing.assert_allclose(res.Mhat @ res.Shat, (u[:, :3] * s[:3]) @ vt[:3], atol=1e-8)
    np.testing.assert_allclose(res.singular_values, s[:3], rtol=1e-8)
    np.testing.assert_allclose(res.Shat.mean(axis=1), 0.0, atol=1e-10)
    np.testing.assert_allclose(res.rms, np.sqrt(np.sum(s[3:] ** 2) / W.size), rtol=1e-8)


def test_affine_weights_are_keyword_only():
    W, _, mask = low_rank_problem(16, 25, 3, 0.05, 0.0, 1)
    weights = np.random.default_rng(3).uniform(0.5, 2.0, W.shape)
    with pytest.raises(TypeError):
        affine_low_rank(W, mask, weights)  # pyright: ignore[reportCallIssue]


# ---------------------------------------------------------------------------------------------
# Missing data in a band: exact recovery, recovery at noise level, random starts.
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("missing", [0.5, 0.8])
def test_band_noiseless_exact_completion(missing):
    W, clean, mask = low_rank_problem(30, 60, 3, 0.0, missing, 3)
    assert abs((1 - mask.mean()) - missing) < 0.1
    res = low_rank(W, mask, 3, num_starts=4)
    b = int(res.best)
    assert is_ok(res.result)[b]
    assert res.rms[b] < 1e-9 * np.abs(W).max()
    # the missing entries are recovered too (the band overlaps determine the completion)
    np.testing.assert_allclose(res.U @ res.V.T, clean, atol=1e-7 * np.abs(clean).max())


@pytest.mark.parametrize(("missing", "m", "n"), [(0.5, 30, 60), (0.8, 40, 80)])
def test_band_noise_level_recovery(missing, m, n):
    sigma = 0.01
    W, clean, mask = low_rank_problem(m, n, 3, sigma, missing, 5)
    res = low_rank(W, mask, 3, num_starts=6)
    b = int(res.best)
    assert is_ok(res.result)[b]
    nobs = mask.sum()
    dof = 3 * (m + n - 3)
    expected = sigma * np.sqrt((nobs - dof) / nobs)  # residual RMS of a least-squares fit at the optimum
    assert 0.8 * expected < res.rms[b] < 1.1 * sigma
    # the fit is closer to the clean matrix than the noise, on the observed entries
    err = np.sqrt(np.mean(((res.U @ res.V.T) - clean)[mask] ** 2))
    assert err < sigma
    assert kkt(W, mask, np.asarray(res.U), np.asarray(res.V)) < 1e-8


def test_most_random_starts_reach_the_best_optimum():
    W, _, mask = low_rank_problem(30, 60, 3, 0.01, 0.5, 5)
    res = low_rank(W, mask, 3, num_starts=10, key=jax.random.key(7))
    rms = np.asarray(res.rms)
    at_best = rms <= rms.min() * (1 + 1e-6)
    assert at_best.mean() >= 0.8
    assert np.all(is_ok(res.result))
    assert int(res.best) == int(np.argmin(np.asarray(res.cost)))


def test_starts_are_reproducible_and_key_dependent():
    W, _, mask = low_rank_problem(20, 30, 2, 0.01, 0.5, 6)
    a = low_rank(W, mask, 2, num_starts=2, key=jax.random.key(1))
    b = low_rank(W, mask, 2, num_starts=2, key=jax.random.key(1))
    c = low_rank(W, mask, 2, num_starts=2, key=jax.random.key(2))
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_allclose(a.U @ a.V.T, b.U @ b.V.T)
    assert not np.array_equal(np.asarray(a.iterations), np.asarray(c.iterations)) or not np.allclose(
        a.rms, c.rms, rtol=0, atol=0
    )


# ---------------------------------------------------------------------------------------------
# Weights.
# ---------------------------------------------------------------------------------------------


def test_weights_scale_invariant_and_zero_weight_is_missing():
    W, _, mask = low_rank_problem(20, 30, 2, 0.02, 0.5, 8)
    rng = np.random.default_rng(9)
    w = rng.uniform(0.5, 2.0, size=W.shape)
    a = low_rank(W, mask, 2, weights=w, num_starts=2)
    b = low_rank(W, mask, 2, weights=7.0 * w, num_starts=2)
    np.testing.assert_allclose(a.U @ a.V.T, b.U @ b.V.T, atol=1e-7)
    np.testing.assert_allclose(a.rms, b.rms, rtol=1e-7)
    # zero weight on some observed entries == those entries missing
    drop = mask & (rng.uniform(size=W.shape) < 0.1)
    keep = mask & ~drop
    assert keep.sum(axis=0).min() >= 2 and keep.sum(axis=1).min() >= 2
    c = low_rank(W, mask, 2, weights=np.where(drop, 0.0, w), num_starts=2)
    d = low_rank(W, keep, 2, weights=w, num_starts=2)
    np.testing.assert_allclose(c.U @ c.V.T, d.U @ d.V.T, atol=1e-7)


def test_low_weight_on_an_outlier_downweights_it():
    W, clean, mask = low_rank_problem(20, 30, 2, 0.0, 0.0, 10)
    W = W.copy()
    W[3, 4] += 50.0
    w = np.ones_like(W)
    w[3, 4] = 1e-10
    res = low_rank(W, mask, 2, weights=w)
    np.testing.assert_allclose(res.U @ res.V.T, clean, atol=1e-5)
    plain = low_rank(W, mask, 2)
    assert np.abs(plain.U @ plain.V.T - clean).max() > 1.0


# ---------------------------------------------------------------------------------------------
# Statuses, degenerate input, dtype, jit.
# ---------------------------------------------------------------------------------------------


def test_insufficient_observations_reported_and_finite():
    W, _, mask = low_rank_problem(15, 20, 3, 0.01, 0.0, 11)
    mask = mask.copy()
    mask[2:, 5] = False  # column 5 seen twice, rank 3
    res = low_rank(W, mask, 3, num_starts=2)
    assert np.all(np.asarray(res.result._value) == sj.RESULTS.insufficient_data._value)
    assert np.all(np.isfinite(res.U)) and np.all(np.isfinite(res.V)) and np.all(np.isfinite(res.rms))
    mask2 = np.ones_like(mask)
    mask2[0, 3:] = False  # row 0 seen 3 times, rank 4
    res2 = low_rank(W, mask2, 4)
    assert np.all(np.asarray(res2.result._value) == sj.RESULTS.insufficient_data._value)
    # affine: a point seen in a single frame (two rows)
    mask3 = np.ones_like(mask)
    mask3[2:, 7] = False
    res3 = affine_low_rank(W, mask3)
    assert np.all(np.asarray(res3.result._value) == sj.RESULTS.insufficient_data._value)


def test_not_converged_when_step_cap_hit():
    W, _, mask = low_rank_problem(20, 30, 3, 0.01, 0.6, 12)
    res = low_rank(W, mask, 3, max_steps=2)
    assert np.asarray(res.result._value)[0] == sj.RESULTS.not_converged._value
    assert np.all(np.isfinite(res.U))


def test_nan_in_unobserved_entries_and_mask_none():
    W, clean, mask = low_rank_problem(20, 30, 2, 0.0, 0.5, 13)
    Wn = np.where(mask, W, np.nan)
    a = low_rank(Wn, mask, 2, num_starts=2)
    b = low_rank(Wn, None, 2, num_starts=2)  # missing = non-finite
    assert is_ok(a.result)[int(a.best)]
    np.testing.assert_allclose(a.U @ a.V.T, clean, atol=1e-7)
    np.testing.assert_allclose(b.U @ b.V.T, clean, atol=1e-7)
    # a NaN under a true mask is treated as missing, not propagated
    c = low_rank(Wn, np.ones_like(mask), 2, num_starts=2)
    np.testing.assert_allclose(c.U @ c.V.T, clean, atol=1e-7)


def test_all_zero_data_is_finite():
    res = low_rank(np.zeros((6, 8)), np.ones((6, 8), bool), 2)
    assert np.all(np.isfinite(res.U)) and np.all(np.isfinite(res.V))
    assert float(res.rms[0]) == 0.0


def test_float32_honoured():
    W, _, mask = low_rank_problem(16, 20, 2, 0.01, 0.4, 14)
    res = low_rank(W.astype(np.float32), mask, 2, num_starts=2)
    assert res.U.dtype == jnp.float32 and res.V.dtype == jnp.float32 and res.rms.dtype == jnp.float32
    b = int(res.best)
    assert np.all(np.isfinite(res.U)) and res.rms[b] < 0.02
    aff = affine_low_rank(W.astype(np.float32), mask)
    assert aff.Mhat.dtype == jnp.float32 and aff.T.dtype == jnp.float32


def test_under_jit_matches_eager():
    W, _, mask = low_rank_problem(16, 24, 2, 0.01, 0.5, 15)
    eager = low_rank(W, mask, 2)
    jitted = jax.jit(lambda W, mask: low_rank(W, mask, 2))(jnp.asarray(W), jnp.asarray(mask))
    np.testing.assert_allclose(jitted.U @ jitted.V.T, eager.U @ eager.V.T, atol=1e-7)
    np.testing.assert_allclose(jitted.rms, eager.rms, rtol=1e-7)


def test_affine_missing_noiseless_recovers_registration():
    rng = np.random.default_rng(16)
    F, P = 12, 40
    M = rng.normal(size=(2 * F, 3))
    S = rng.normal(size=(3, P))
    T = rng.normal(size=(2 * F,)) * 5
    full = M @ S + T[:, None]
    vis = band_mask(F, P, 0.5, rng, 3)
    mask = np.concatenate([vis, vis], axis=0)
    res = affine_low_rank(np.where(mask, full, np.nan), mask, num_starts=3)
    b = int(res.best)
    assert is_ok(res.result)[b]
    fit = res.Mhat @ res.Shat + res.T[:, None]
    np.testing.assert_allclose(fit, full, atol=1e-7)
    # gauge: centroid of all points at the origin -> T = row means of the complete W (eq. 25)
    np.testing.assert_allclose(res.Shat.mean(axis=1), 0.0, atol=1e-9)
    np.testing.assert_allclose(res.T, full.mean(axis=1), atol=1e-7)
    np.testing.assert_allclose(
        res.singular_values, np.linalg.svd(full - full.mean(1, keepdims=True))[1][:3], rtol=1e-7
    )


def test_affine_translation_is_a_fixed_ones_column():
    """The affine fit is rank-4 low_rank with V's last column fixed to ones: its cost is at least the
    unconstrained rank-4 cost, and it is stationary in T (the residual rows sum to zero), Shat and Mhat."""
    rng = np.random.default_rng(17)
    W, _, mask = low_rank_problem(16, 30, 3, 0.05, 0.5, 18)
    W = W + rng.normal(size=(16, 1)) * 4.0
    aff = affine_low_rank(W, mask, num_starts=3)
    free = low_rank(W, mask, 4, num_starts=3)
    assert float(free.rms[int(free.best)]) <= float(aff.rms[int(aff.best)]) + 1e-10
    fit = aff.Mhat @ aff.Shat + aff.T[:, None]
    R = np.where(mask, fit - W, 0.0)
    # stationarity with respect to T (the ones column) and to Shat and Mhat
    assert np.abs(R.sum(axis=1)).max() < 1e-6 * np.abs(W).max()
    assert np.abs(R @ aff.Shat.T).max() < 1e-6 * np.abs(W).max() ** 2
    assert np.abs(aff.Mhat.T @ R).max() < 1e-6 * np.abs(W).max() ** 2


# ---------------------------------------------------------------------------------------------
# Bad input.
# ---------------------------------------------------------------------------------------------


def test_value_errors():
    W = np.zeros((6, 8))
    m = np.ones((6, 8), bool)
    with pytest.raises(ValueError, match=r"low_rank\(W=\.\.\.\)"):
        low_rank(np.zeros(6), m, 2)
    with pytest.raises(ValueError, match=r"low_rank\(mask=\.\.\.\).*\(6, 8\)"):
        low_rank(W, np.ones((6, 7), bool), 2)
    with pytest.raises(ValueError, match=r"low_rank\(weights=\.\.\.\)"):
        low_rank(W, m, 2, weights=np.ones((8, 6)))
    with pytest.raises(ValueError, match=r"low_rank\(weights=\.\.\.\).*>= 0"):
        low_rank(W, m, 2, weights=-np.ones((6, 8)))
    for rank in (0, 7, 2.0, True):
        with pytest.raises(ValueError, match=r"low_rank\(rank=\.\.\.\)"):
            low_rank(W, m, rank)  # pyright: ignore[reportArgumentType]  (wrong types on purpose)
    with pytest.raises(ValueError, match=r"low_rank\(num_starts=\.\.\.\)"):
        low_rank(W, m, 2, num_starts=0)
    with pytest.raises(ValueError, match=r"affine_low_rank\(W=\.\.\.\).*m >= 4"):
        affine_low_rank(np.zeros((3, 8)), np.ones((3, 8), bool))
    with pytest.raises(ValueError, match=r"affine_low_rank\(mask=\.\.\.\)"):
        affine_low_rank(W, np.ones((3, 8), bool))


# ---------------------------------------------------------------------------------------------
# The real benchmark: the Oxford dinosaur (72 x 319, 23% observed), best rank-4 RMS 1.084673.
# ---------------------------------------------------------------------------------------------


def dino_success(res):
    from sfm_jax.data import DINO_RANK4_RMS

    return np.abs(np.asarray(res.rms) - DINO_RANK4_RMS) <= 1e-4 * DINO_RANK4_RMS


def test_dino_twenty_starts_nearly_all_reach_the_optimum():
    """20 random starts on the real benchmark: at least 19 reach the known optimum, each certified.

    (99 of 100 starts reached it in ``benchmarks/results/lowrank.json``; the issue asks for 95.)
    """
    from sfm_jax.data import dino_matrix

    W, mask = dino_matrix()
    assert W.shape == (72, 319) and mask.sum() == 5302
    res = low_rank(W, mask, 4, num_starts=20, key=1)
    ok = dino_success(res)
    assert ok.sum() >= 19
    b = int(res.best)
    assert ok[b] and is_ok(res.result)[b]
    # `agree` counts the starts at the best cost; each of them stopped on the relative-decrease test
    cost = np.asarray(res.cost)
    at_best = cost <= cost[b] * (1 + 1e-6)
    assert int(res.agree) == at_best.sum() == ok.sum()
    assert np.all(is_ok(res.result)[at_best])
    # a start that did not reach the optimum is at a different (higher) cost, which `agree` exposes
    assert np.all(cost[~ok] > cost[b] * (1 + 1e-6))


def test_status_says_what_stopped_each_start():
    W, _, mask = low_rank_problem(40, 80, 3, 0.01, 0.8, 5)
    values = lambda r: np.asarray(r.result._value)  # noqa: E731
    # one rejected trial ends a start: `stagnated`, never `successful`
    res = low_rank(W, mask, 3, num_starts=6, max_trials=1, key=3)
    codes = values(res)
    stagnated = codes == sj.RESULTS.stagnated._value
    assert stagnated.any()
    assert np.all(stagnated | (codes == sj.RESULTS.successful._value))
    full = low_rank(W, mask, 3, num_starts=6, key=3)
    assert np.all(is_ok(full.result))
    # a stagnated start has not reached the optimum of the full run, or it would have converged
    assert np.all(np.asarray(res.cost)[stagnated] >= np.asarray(full.cost).min() * (1 - 1e-9))
    # the step cap
    capped = low_rank(W, mask, 3, num_starts=2, max_steps=2)
    assert np.all(values(capped) == sj.RESULTS.not_converged._value)
    np.testing.assert_array_equal(capped.iterations, 2)
    assert np.all(np.asarray(capped.evaluations) >= 2)


def test_separable_weights_reach_the_weighted_svd_optimum():
    """Complete data, weights a_i b_j: the weighted optimum is the SVD of diag(√a) W diag(√b), rescaled."""
    rng = np.random.default_rng(21)
    m, n, r = 14, 25, 3
    W = rng.normal(size=(m, r)) @ rng.normal(size=(n, r)).T + 0.3 * rng.normal(size=(m, n))
    a = rng.uniform(0.2, 5.0, size=m)
    b = rng.uniform(0.2, 5.0, size=n)
    X = np.sqrt(a)[:, None] * W * np.sqrt(b)[None, :]
    u, s, vt = np.linalg.svd(X)
    best = ((u[:, :r] * s[:r]) @ vt[:r]) / np.sqrt(a)[:, None] / np.sqrt(b)[None, :]
    res = low_rank(W, None, r, weights=np.outer(a, b), num_starts=3)
    assert np.all(is_ok(res.result))
    np.testing.assert_allclose(res.U @ res.V.T, best, atol=1e-8)
    np.testing.assert_allclose(res.cost, 0.5 * np.sum(s[r:] ** 2), rtol=1e-9)
    assert int(res.agree) == 3
    # the unweighted fit is a different matrix: the weights matter
    plain = low_rank(W, None, r, num_starts=3)
    assert np.abs(plain.U @ plain.V.T - best).max() > 1e-3


def test_side_rows_is_the_transpose():
    W, _, mask = low_rank_problem(20, 30, 2, 0.01, 0.5, 6)
    a = low_rank(W, mask, 2, num_starts=3, side="rows")
    b = low_rank(W.T, mask.T, 2, num_starts=3)  # "auto" iterates the shorter side: the same start
    assert a.U.shape == (20, 2) and a.V.shape == (30, 2)
    np.testing.assert_allclose(a.U @ a.V.T, (b.U @ b.V.T).T, atol=1e-10)
    # iterating the other factor is a different path to the same optimum
    c = low_rank(W, mask, 2, num_starts=3, side="columns")
    assert c.U.shape == (20, 2) and c.V.shape == (30, 2)
    np.testing.assert_allclose(c.cost.min(), a.cost.min(), rtol=1e-8)
    np.testing.assert_allclose(c.U @ c.V.T, a.U @ a.V.T, atol=1e-6)
    with pytest.raises(ValueError, match=r"low_rank\(side=\.\.\.\)"):
        low_rank(W, mask, 2, side="both")  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match=r"low_rank\(damping=\.\.\.\)"):
        low_rank(W, mask, 2, damping=0.0)
    with pytest.raises(ValueError, match=r"low_rank\(max_trials=\.\.\.\)"):
        low_rank(W, mask, 2, max_trials=0)


@pytest.mark.parametrize("low", [False, True])
def test_rw2_matrix_over_row_pairs_matches_its_definition(low):
    """K from the row pairs (host-analysed) equals blockdiag(Σ d v vᵀ) − Σ_j P_j ⊗ ṽ_j ṽ_jᵀ + s U Uᵀ ⊗ I.

    The independent computation forms every column's ``P_j = D_j U (Uᵀ D_j U)⁻¹ Uᵀ D_j`` densely in NumPy;
    the float32 products (``low``) agree to float32 rounding of the cross term.
    """
    from sfm_jax.lowrank._api import _affine_setup
    from sfm_jax.lowrank._rowvp import _eliminate, _linearize, _pair_weights, _retract

    rng = np.random.default_rng(3)
    m, n = 12, 40
    W = rng.normal(size=(m, n))
    mask = band_mask(m, n, 0.6, rng, 4) & (rng.random((m, n)) > 0.1)
    mask[:, rng.integers(0, n, 3)] = False  # columns never observed
    weights = rng.uniform(0.5, 2.0, size=(m, n))
    prob = _affine_setup("affine_low_rank", W, mask, weights)[0]
    assert prob.pairs.shape[1] < m * (m + 1) // 2 + 64  # padded to a multiple of 64 at most that
    Ut = _retract(prob, jnp.asarray(rng.normal(size=(m, 4))))
    V, R, _, Cinv = _eliminate(prob, Ut, jnp.asarray(0.0))
    w = _pair_weights(prob, jnp.float32 if low else jnp.float64)
    grad, K = _linearize(prob, Ut, V, R, Cinv, jnp.asarray(0.5), w)
    U, Vt = np.asarray(Ut[:, :3]), np.concatenate([np.asarray(V), np.ones((n, 1))], axis=1)
    D = np.where(mask, weights, 0.0)
    ref = np.zeros((m, 4, m, 4))
    for j in range(n):
        if not D[:, j].any():
            continue
        DU = D[:, j, None] * U
        P = DU @ np.linalg.inv(U.T @ DU) @ DU.T
        vv = np.outer(Vt[j], Vt[j])
        ref -= P[:, None, :, None] * vv[None, :, None, :]
        ref[np.arange(m), :, np.arange(m), :] += D[:, j, None, None] * vv[None]
    ref += 0.5 * (U @ U.T)[:, None, :, None] * np.eye(4)[None, :, None, :]
    ref = ref.reshape(4 * m, 4 * m)
    scale = np.abs(ref).max()
    tol = 1e-5 if low else 1e-10
    np.testing.assert_allclose(np.asarray(K), ref, atol=tol * scale)
    np.testing.assert_allclose(np.asarray(grad), (D * np.asarray(R)) @ Vt, atol=1e-12 * np.abs(W).max() * n)


# ---------------------------------------------------------------------------------------------
# Warm starts (init=).
# ---------------------------------------------------------------------------------------------


def test_init_value_errors_name_the_argument():
    W, _, mask = low_rank_problem(10, 30, 3, 0.01, 0.4, 11)
    for bad in ((np.zeros((10, 4)), np.zeros(10)), (np.zeros((10, 3)), np.zeros(9)), np.zeros((10, 4))):
        with pytest.raises(ValueError, match=r"affine_low_rank\(init=\.\.\.\).*\(10, 3\)"):
            affine_low_rank(W, mask, init=bad)  # pyright: ignore[reportArgumentType]  (wrong on purpose)
    M = np.ones((10, 3))
    M[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"affine_low_rank\(init=\.\.\.\)` must be finite"):
        affine_low_rank(W, mask, init=(M, np.zeros(10)))
    tracks = np.zeros((5, 30, 2))
    with pytest.raises(ValueError, match=r"factorize\(init=\.\.\.\).*\(10, 3\)"):
        sj.factorize(tracks + 0.1, mask=np.ones((5, 30), bool), init=(np.zeros((9, 3)), np.zeros(10)))


def test_warm_start_from_the_optimum_stays_there_and_shares_the_program():
    """One start from a five-start optimum: the same cost (to the stopping test's 1e-10) in a few steps."""
    from helpers import count_compilations

    W, _, mask = low_rank_problem(24, 80, 4, 0.01, 0.5, 12)
    cold = affine_low_rank(W, mask)
    best = int(cold.best)
    assert is_ok(cold.result)[best]
    with count_compilations() as compiled:
        warm = affine_low_rank(W, mask, init=cold, num_starts=1)
        jax.block_until_ready(warm.cost)
    assert compiled.names == []  # up to NUM_STARTS starts, warm or cold: one program
    assert warm.cost.shape == (1,) and is_ok(warm.result)[0]
    c0, c1 = float(cold.cost[best]), float(warm.cost[0])
    # the fit stops when a step lowers the cost by less than rtol = 1e-10 relative: both are at the
    # optimum to a few such steps
    assert abs(c1 - c0) <= 1e-8 * c0
    assert int(warm.iterations[0]) < int(np.min(np.asarray(cold.iterations)))
    fit0 = np.asarray(cold.Mhat @ cold.Shat + cold.T[:, None])
    fit1 = np.asarray(warm.Mhat @ warm.Shat + warm.T[:, None])
    # a strict minimum: a cost difference d moves the fit by about sqrt(d / curvature) at most
    np.testing.assert_allclose(fit1[mask], fit0[mask], atol=1e-4 * np.abs(W).max())
    # a warm start plus a random one: the random one also reaches it, and agree counts both
    both = affine_low_rank(W, mask, init=(cold.Mhat, cold.T), num_starts=2)
    assert both.cost.shape == (2,) and int(both.agree) == 2


def test_warm_start_after_removing_observations_reaches_the_cold_optimum():
    """The robust loop's case: the previous fit on a superset of the observations starts the re-fit."""
    W, _, mask = low_rank_problem(24, 80, 4, 0.01, 0.5, 13)
    W = W.copy()
    W[3, 5] += 0.5  # an outlier, then masked out
    first = affine_low_rank(W, mask)
    fewer = mask.copy()
    fewer[:, 5] = False
    fewer[:, 17] = False
    cold = affine_low_rank(W, fewer)
    warm = affine_low_rank(W, fewer, init=first, num_starts=1)
    c0, c1 = float(cold.cost[int(cold.best)]), float(warm.cost[0])
    assert is_ok(warm.result)[0]
    assert abs(c1 - c0) <= 1e-8 * c0


def test_warm_start_under_jit_matches_eager():
    W, _, mask = low_rank_problem(12, 40, 3, 0.01, 0.4, 14)
    cold = affine_low_rank(W, mask, num_starts=2)

    def cost(M, T):
        return affine_low_rank(W, mask, init=(M, T), num_starts=1).cost[0]

    eager = float(cost(cold.Mhat, cold.T))
    traced = float(jax.jit(cost)(cold.Mhat, cold.T))
    assert np.isfinite(traced)
    assert abs(traced - eager) <= 1e-8 * eager
