"""Tests of the result codes' public helpers (sfm_jax._results): code <-> name round trips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj


def test_name_of_scalar_and_batched():
    assert sj.result_name(sj.RESULTS.successful) == "successful"
    assert sj.result_name(sj.RESULTS.not_converged) == "not_converged"
    batched = jax.vmap(lambda b: sj.RESULTS.where(b, sj.RESULTS.successful, sj.RESULTS.degenerate))(
        jnp.array([True, False, True])
    )
    np.testing.assert_array_equal(sj.result_name(batched), ["successful", "degenerate", "successful"])


def test_round_trips():
    names = ["successful", "rank_deficient", "not_rigid"]
    r = sj.result_from_name(names)
    np.testing.assert_array_equal(sj.result_name(r), names)
    assert bool(sj.result_from_name("not_unique") == sj.RESULTS.not_unique)
    code = int(sj.RESULTS.nonfinite._value)
    assert bool(sj.result_from_code(code) == sj.RESULTS.nonfinite)
    assert sj.result_name(code) == "nonfinite"
    # every member, in code order
    all_names = [sj.result_name(i) for i in range(len(sj.RESULTS))]
    assert len(set(all_names)) == len(sj.RESULTS)
    for n in all_names:
        assert sj.result_name(getattr(sj.RESULTS, n)) == n


def test_bad_codes_and_names():
    with pytest.raises(ValueError, match="result_from_name"):
        sj.result_from_name("no_such_code")
    with pytest.raises(ValueError, match="result_from_code"):
        sj.result_from_code(len(sj.RESULTS))
    with pytest.raises(ValueError, match="result_name"):
        sj.result_name(-1)


def test_studies_result_names_unchanged():
    np.testing.assert_array_equal(sj.studies.result_names([0, 0]), ["successful", "successful"])


def test_refine_and_bundle_adjust_share_one_stats_type():
    from sfm_jax.solve import AbstractStats

    assert issubclass(sj.SolverStats, AbstractStats)
    assert sj.SolverStats is sj.solve.SolverStats
    assert not hasattr(sj, "RefineStats") and not hasattr(sj.bundle, "BundleStats")


def test_from_optimistix_keeps_the_solver_failure():
    import optimistix as optx

    from sfm_jax._results import from_optimistix

    expected = {
        "successful": "successful",
        "nonlinear_max_steps_reached": "not_converged",
        "max_steps_reached": "not_converged",
        "nonlinear_divergence": "stagnated",
        "singular": "degenerate",
        "nonfinite": "nonfinite",
    }
    for theirs, ours in expected.items():
        assert sj.result_name(from_optimistix(getattr(optx.RESULTS, theirs))) == ours
    # jit- and vmap-able: a batch of optimistix codes maps element by element
    batch = jax.vmap(lambda i: optx.RESULTS.where(i == 0, optx.RESULTS.successful, optx.RESULTS.nonfinite))(
        jnp.arange(2)
    )
    names = sj.result_name(jax.jit(jax.vmap(from_optimistix))(batch))
    np.testing.assert_array_equal(names, ["successful", "nonfinite"])
