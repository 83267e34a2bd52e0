"""Tests of ``sj.refine(..., layout=...)``: the list layout (ListSystem) against the grid.

One small low-density sequence, (F, P) = (20, 80) with tracks of 3 to 6 frames (31 % of the entries
observed; sparser ones with tracks this short converge too slowly for a cheap test), so that each layout
compiles once for most of the file. ``layout="sparse"`` is given explicitly; what ``"auto"`` picks is checked
on a sparser mask of the same tracks.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax._results import RESULTS, ResultError
from sfm_jax.bundle import synthetic_sequence
from sfm_jax.reconstruction import Reconstruction
from sfm_jax.refinement import AUTO_SPARSE_MAX_DENSITY
from sfm_jax.solve import LMOptions, SolverStats

F, P = 20, 80
KW: dict[str, Any] = dict(options=LMOptions(rtol=1e-14, atol=1e-16, xtol=1e-14), max_steps=200, throw=False)
PCG = dict(KW, options=LMOptions(rtol=1e-14, atol=1e-16, xtol=1e-14, linear_solver="pcg"))


def _recon(R, t, S, mirror=None, result=RESULTS.successful):
    return Reconstruction(
        rotations=jnp.asarray(R),
        positions=jnp.asarray(t),
        points=jnp.asarray(S),
        depths=jnp.ones(F),
        M=jnp.zeros((2 * F, 3)),
        T=jnp.zeros(2 * F),
        singular_values=jnp.zeros(min(2 * F, P)),
        Q=jnp.eye(3),
        result=result,
        model="perspective",
        mirror=mirror,
    )


def _sequence(seed=0):
    """Tracks ``(F, P, 2)`` with NaN where missing, and the perturbed start as a Reconstruction."""
    _, init = synthetic_sequence(
        F, P, track_length=(3, 6), camera_model="normalized", noise_px=1e-3, perturb=0.01, seed=seed
    )
    tracks = np.full((F, P, 2), np.nan)
    tracks[np.asarray(init.camera_index), np.asarray(init.point_index)] = np.asarray(init.observations)
    return tracks, _recon(init.rotations, init.positions, init.points)


def _mirror_of(rec):
    """The affine mirror start (the tie of affine factorization), reflected in depth about the centroid.

    With the origin at the points' centroid ``c``: rotations ``D R D``, the same translations, points
    ``D (s - c)``, ``D = diag(1, 1, -1)``: the same image-plane projections to first order.
    """
    D = jnp.diag(jnp.array([1.0, 1.0, -1.0]))
    c = jnp.mean(rec.points, axis=0)
    T = -jnp.einsum("fij,fj->fi", rec.rotations, rec.positions) + jnp.einsum("fij,j->fi", rec.rotations, c)
    R = jnp.einsum("ij,fjk,kl->fil", D, rec.rotations, D)
    t = -jnp.einsum("fji,fj->fi", R, T)
    return _recon(R, t, (rec.points - c[None]) @ D)


def _st(rec) -> SolverStats:
    assert isinstance(rec.stats, SolverStats)
    return rec.stats


def _close(a, b, rtol):
    a, b = float(a), float(b)
    assert (np.isinf(a) and np.isinf(b)) or abs(a - b) <= rtol * abs(b), (a, b)


def test_auto_picks_by_the_observed_fraction():
    tracks, rec0 = _sequence()
    mask = np.all(np.isfinite(tracks), axis=-1)
    assert 0.2 < mask.mean() < 0.4

    def layout(m):
        return _st(
            jax.eval_shape(lambda: sj.refine(tracks, rec0, mask=m, try_mirror=False, throw=False))
        ).layout

    assert layout(mask) == "dense"
    sparser = mask & (np.arange(P)[None, :] % 3 == 0)  # a third of the points
    assert sparser.mean() <= AUTO_SPARSE_MAX_DENSITY
    assert layout(sparser) == "sparse"
    assert layout(None) == "dense"  # the NaN entries alone decide: 31 %


def test_weights_keep_the_dense_layout():
    tracks, rec0 = _sequence()
    mask = np.all(np.isfinite(tracks), axis=-1)
    sparser = mask & (np.arange(P)[None, :] % 3 == 0)
    weights = np.where(sparser, 2.0, 0.0)
    out = jax.eval_shape(
        lambda: sj.refine(tracks, rec0, mask=sparser, weights=weights, try_mirror=False, throw=False)
    )
    assert _st(out).layout == "dense"  # the sparse engine has no per-observation weights
    with pytest.raises(ValueError, match=r"layout='sparse'.*weights"):
        sj.refine(tracks, rec0, mask=sparser, weights=weights, layout="sparse")


def test_sparse_agrees_with_dense_at_low_density():
    tracks, rec0 = _sequence()
    dense = sj.refine(tracks, rec0, layout="dense", try_mirror=False, **KW)
    auto = sj.refine(tracks, rec0, layout="sparse", try_mirror=False, **KW)
    assert _st(dense).layout == "dense" and _st(auto).layout == "sparse"
    assert "sparse layout" in _st(auto).summary()
    assert dense.result == RESULTS.successful and auto.result == RESULTS.successful
    np.testing.assert_allclose(_st(auto).final_cost, _st(dense).final_cost, rtol=1e-9)
    np.testing.assert_allclose(_st(auto).initial_cost, _st(dense).initial_cost, rtol=1e-12)
    np.testing.assert_allclose(_st(auto).initial_rms, _st(dense).initial_rms, rtol=1e-12)
    np.testing.assert_allclose(_st(auto).rms, _st(dense).rms, rtol=1e-9)
    assert int(_st(auto).num_observations) == int(_st(dense).num_observations)
    # the same optimum in the same gauge (section 5.2), to the rounding of the two layouts' reduced systems
    # (summed in different orders) along the weakly determined depths: a few 1e-7
    np.testing.assert_allclose(auto.points, dense.points, atol=1e-6)
    np.testing.assert_allclose(auto.rotations, dense.rotations, atol=1e-6)
    np.testing.assert_allclose(auto.M, dense.M, atol=1e-6)
    # a layout from an earlier call is reused: the same call
    lay = sj.solve.observation_layout(*np.nonzero(np.all(np.isfinite(tracks), axis=-1)), F, P)
    again = sj.refine(tracks, rec0, layout=lay, try_mirror=False, **KW)
    np.testing.assert_array_equal(again.points, auto.points)


def test_mask_and_nan_select_the_same_entries_in_both_layouts():
    tracks, rec0 = _sequence()
    mask = np.all(np.isfinite(tracks), axis=-1)
    filled = np.where(mask[..., None], tracks, 123.0)  # masked-out values must be ignored
    a = sj.refine(filled, rec0, mask=mask, layout="sparse", try_mirror=False, **KW)
    b = sj.refine(tracks, rec0, layout="sparse", try_mirror=False, **KW)
    np.testing.assert_array_equal(a.points, b.points)
    assert int(_st(a).num_observations) == int(mask.sum())


def test_mirror_pair_is_refined_and_the_better_kept_as_dense_does():
    tracks, rec0 = _sequence()
    init = _recon(rec0.rotations, rec0.positions, rec0.points, mirror=_mirror_of(rec0))
    out = {lay: sj.refine(tracks, init, layout=lay, **KW) for lay in ("dense", "sparse")}
    for rec in out.values():
        assert rec.mirror is not None and rec.mirror.mirror is None
        best = float(_st(rec).final_cost)
        assert rec.result == RESULTS.successful
        assert best <= float(_st(rec.mirror).final_cost) or rec.mirror.result != RESULTS.successful
    d, s = out["dense"], out["sparse"]
    assert d.mirror is not None and s.mirror is not None
    _close(_st(s).final_cost, _st(d).final_cost, 1e-9)
    _close(_st(s.mirror).final_cost, _st(d.mirror).final_cost, 1e-9)
    assert s.mirror.result == d.mirror.result
    np.testing.assert_allclose(s.points, d.points, atol=1e-6)  # as in test_sparse_agrees_with_dense...
    # swapped starts: the better one is still picked, the other still on .mirror
    swapped = _recon(*(getattr(init.mirror, k) for k in ("rotations", "positions", "points")), mirror=rec0)
    sw = sj.refine(tracks, swapped, layout="sparse", **KW)
    _close(_st(sw).final_cost, _st(s).final_cost, 1e-9)
    _close(_st(sw.mirror).final_cost, _st(s.mirror).final_cost, 1e-9)


def _behind_start(rec0, tracks):
    """``rec0`` with one point observed by frame 0 moved behind camera 0."""
    p = int(np.nonzero(np.all(np.isfinite(tracks[0]), axis=-1))[0][0])
    centre, axis = rec0.positions[0], rec0.rotations[0, 2]
    S = rec0.points.at[p].set(centre - 2.0 * axis)
    return _recon(rec0.rotations, rec0.positions, S)


@pytest.mark.parametrize("case", ["behind", "nonfinite", "bad_init", "forced"])
def test_result_codes_match_dense(case):
    tracks, rec0 = _sequence()
    kw = dict(KW, try_mirror=False)
    if case == "behind":
        init, want = _behind_start(rec0, tracks), RESULTS.behind_camera
    elif case == "nonfinite":
        init, want = (
            _recon(rec0.rotations, rec0.positions, rec0.points.at[3, 1].set(jnp.nan)),
            RESULTS.nonfinite,
        )
    else:
        init = _recon(rec0.rotations, rec0.positions, rec0.points, result=RESULTS.rank_deficient)
        want = RESULTS.bad_init if case == "bad_init" else RESULTS.successful
        kw["force"] = case == "forced"
    d = sj.refine(tracks, init, layout="dense", **kw)
    s = sj.refine(tracks, init, layout="sparse", **kw)
    assert d.result == want, sj.result_name(d.result)
    assert s.result == want, sj.result_name(s.result)
    assert _st(s).init_result == init.result
    _close(_st(s).final_cost, _st(d).final_cost, 1e-9)
    _close(_st(s).initial_cost, _st(d).initial_cost, 1e-12)
    if case == "behind":
        assert np.isinf(float(_st(s).final_cost))
        assert int(_st(s).num_steps) == int(_st(d).num_steps) == 0


def test_insufficient_data_and_throw():
    tracks, rec0 = _sequence()
    mask = np.all(np.isfinite(tracks), axis=-1)
    p = int(np.argmax(mask.sum(axis=0)))
    keep = np.nonzero(mask[:, p])[0][0]
    mask[:, p] = False
    mask[keep, p] = True  # point p seen once: set by the damping alone
    d = sj.refine(tracks, rec0, mask=mask, layout="dense", try_mirror=False, **KW)
    s = sj.refine(tracks, rec0, mask=mask, layout="sparse", try_mirror=False, **KW)
    assert d.result == RESULTS.insufficient_data and s.result == RESULTS.insufficient_data
    _close(_st(s).final_cost, _st(d).final_cost, 1e-9)
    with pytest.raises(ResultError, match="refine"):
        sj.refine(tracks, rec0, mask=mask, layout="sparse", try_mirror=False, **dict(KW, throw=True))


def _shapes(jaxpr):
    """Every intermediate's shape in a jaxpr, sub-jaxprs (loops, conds, pjit) included."""
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            yield tuple(getattr(v.aval, "shape", ()))
        for param in eqn.params.values():
            for sub in param if isinstance(param, (tuple, list)) else (param,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    for v in inner.invars:
                        yield tuple(getattr(v.aval, "shape", ()))
                    yield from _shapes(inner)


def _has_fp(shape):
    return (F in shape and P in shape) or any(d >= F * P for d in shape)


def test_sparse_program_has_no_frame_by_point_array():
    tracks, rec0 = _sequence()
    mask = np.all(np.isfinite(tracks), axis=-1)
    filled = jnp.asarray(np.where(mask[..., None], tracks, 0.0))

    def run(layout):
        def f(t):
            rec = sj.refine(t, rec0, mask=mask, layout=layout, try_mirror=False, **KW)
            return rec.points, _st(rec).final_cost

        return jax.make_jaxpr(f)(filled).jaxpr

    sparse_shapes = set(_shapes(run("sparse")))
    assert not [s for s in sparse_shapes if _has_fp(s)], "an (F, P) intermediate in the sparse program"
    assert (int(mask.sum()), 2) in sparse_shapes  # the observation list
    # the check has teeth: the dense program is full of them
    assert [s for s in _shapes(run("dense")) if _has_fp(s)]


def test_auto_stays_dense_when_the_pattern_is_traced():
    tracks, rec0 = _sequence()
    mask = np.all(np.isfinite(tracks), axis=-1)
    filled = jnp.asarray(np.where(mask[..., None], tracks, 0.0))
    opts: dict[str, Any] = dict(try_mirror=False, throw=False)
    out = jax.eval_shape(lambda t: sj.refine(t, rec0, mask=mask, **opts), filled)
    assert _st(out).layout == "dense"
    out = jax.eval_shape(lambda t: sj.refine(t, rec0, mask=mask, layout="sparse", **opts), filled)
    assert _st(out).layout == "sparse"
    with pytest.raises(ValueError, match="concrete `mask`"):
        jax.eval_shape(lambda t, m: sj.refine(t, rec0, mask=m, layout="sparse", **opts), filled, mask)
    with pytest.raises(ValueError, match="layout"):
        sj.refine(tracks, rec0, layout="csr")
    with pytest.raises(ValueError, match="method='joint'"):
        sj.refine(tracks, rec0, layout="sparse", method="alternating")


def test_dense_data_keeps_the_dense_layout():
    tracks, rec0 = _sequence()
    full = np.where(np.isfinite(tracks), tracks, 0.0)  # every entry "observed"
    out = jax.eval_shape(lambda: sj.refine(full, rec0, try_mirror=False, throw=False))
    assert _st(out).layout == "dense"


@pytest.mark.slow
def test_sparse_pcg_agrees_with_dense():
    tracks, rec0 = _sequence()
    d = sj.refine(tracks, rec0, layout="dense", try_mirror=False, **PCG)
    s = sj.refine(tracks, rec0, layout="sparse", try_mirror=False, **PCG)
    assert _st(s).linear_solver == "pcg" and s.result == RESULTS.successful
    np.testing.assert_allclose(_st(s).final_cost, _st(d).final_cost, rtol=1e-9)


@pytest.mark.slow
def test_sparse_under_vmap_and_grad():
    tracks, rec0 = _sequence()
    mask = np.all(np.isfinite(tracks), axis=-1)
    filled = jnp.asarray(np.where(mask[..., None], tracks, 0.0))
    noise = 1e-4 * jax.random.normal(jax.random.PRNGKey(0), (2,) + filled.shape)
    batch = filled[None] + noise

    def cost(t, layout):
        return _st(sj.refine(t, rec0, mask=mask, layout=layout, try_mirror=False, **KW)).final_cost

    got = jax.vmap(lambda t: cost(t, "sparse"))(batch)
    want = jnp.stack([cost(b, "dense") for b in batch])
    np.testing.assert_allclose(got, want, rtol=1e-9)
    g_sparse = jax.grad(lambda t: cost(t, "sparse"))(filled)
    g_dense = jax.grad(lambda t: cost(t, "dense"))(filled)
    np.testing.assert_allclose(g_sparse, g_dense * mask[..., None], rtol=1e-6, atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_losses_agree_with_dense(loss):
    tracks, rec0 = _sequence()
    tracks[3, np.nonzero(np.isfinite(tracks[3, :, 0]))[0][0]] += 0.05  # an outlier
    d = sj.refine(tracks, rec0, layout="dense", loss=loss, try_mirror=False, **KW)
    s = sj.refine(tracks, rec0, layout="sparse", loss=loss, try_mirror=False, **KW)
    assert d.result == RESULTS.successful and s.result == RESULTS.successful
    np.testing.assert_allclose(_st(s).initial_cost, _st(d).initial_cost, rtol=1e-12)  # same default scale
    np.testing.assert_allclose(_st(s).final_cost, _st(d).final_cost, rtol=1e-9)
