"""reconstruct_robust's re-factorizations: warm-started from the previous fit, one compiled program."""

import jax.numpy as jnp
import numpy as np
from helpers import count_compilations, is_success

import sfm_jax as sj


def reprojection_rms(rec, tracks, mask):
    proj = np.asarray(sj.project(rec.points, rec.rotations, rec.positions, rec.model))
    res = np.where(mask[..., None], proj - tracks, 0.0)
    return float(np.sqrt(np.sum(res**2) / (2 * mask.sum())))


def test_warm_started_rounds_reach_the_cold_started_result():
    """Warm start (one start from the previous fit) and five random starts: the same features and fit."""
    ex = sj.data.load_example()
    tracks, mask = np.asarray(ex.normalized(fill=0.0)), np.asarray(ex.mask)
    cold = sj.reconstruct_robust(tracks, "paraperspective", mask=mask, warm_start=False)
    warm = sj.reconstruct_robust(tracks, "paraperspective", mask=mask)
    np.testing.assert_array_equal(np.asarray(warm.keep), np.asarray(cold.keep))
    assert is_success(warm.reconstruction.result) and is_success(warm.factorization.result)
    m = np.asarray(warm.mask)
    for a, b in ((warm.factorization, cold.factorization), (warm.reconstruction, cold.reconstruction)):
        ra, rb = reprojection_rms(a, tracks, m), reprojection_rms(b, tracks, m)
        # both are the optimum of the same problem to the low-rank fit's stopping test (1e-10 in cost)
        assert abs(ra - rb) <= 1e-4 * rb


def test_one_factorize_program_serves_every_round():
    """The cold first fit (five starts) and the warm re-fits (one start) share one compiled program."""
    ex = sj.data.load_example()
    tracks, mask = np.asarray(ex.normalized(fill=0.0))[:, :37], np.asarray(ex.mask)[:, :37]  # own shape
    with count_compilations() as compiled:
        out = sj.reconstruct_robust(tracks, "paraperspective", mask=mask)
        jnp.asarray(out.reconstruction.points).block_until_ready()
    # at most one (none when the persistent cache already holds it)
    assert len([n for n in compiled.names if "missing" in n]) <= 1, compiled.names
