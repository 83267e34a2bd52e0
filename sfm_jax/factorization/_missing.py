"""Factorization with missing data (``factorize(..., mask=)``): the low-rank fit, then the polish.

The weighted low-rank fit of :func:`sfm_jax.lowrank.affine_low_rank` replaces the SVD of W*; the metric
step is that of complete data; then the points and cameras are re-fitted to the observed entries
(:func:`_polish`, :data:`POLISH_ROUNDS` rounds of block-coordinate descent on the model's reprojection
error). The small normal equations are solved in array operations (:func:`sfm_jax._numeric.spd_solve`),
not by batched LAPACK calls: with the mirror solution polished beside the first, two such calls could run
at once and stall XLA:CPU's thread pool.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import Model
from .._numeric import spd_inverse, spd_solve
from ..camera import _project_one
from ..lowrank import NUM_STARTS
from ..reconstruction import Reconstruction
from ..rotations import rotation_from_axis_angle
from ..runtime import jit_quick_when_small, scoped_blas_threads
from ._metric_step import _all_finite, _from_affine_factors

__all__ = ["POLISH_ROUNDS"]


def _factorize_missing(tracks, mask, weights, model, rank_rtol, unique_rtol, psd_rtol, lowrank_kwargs):
    """``factorize(..., mask=)`` after its checks: host-side preparation, then one compiled program.

    ``mask`` is the checked ``(F, P)`` observation mask (observed and finite), ``weights`` None or the
    checked ``(F, P)`` weights. With concrete input the measurement matrix and the observed pattern are
    formed in NumPy and everything else (the low-rank fit's starts, the metric step, the polish) is one
    program, compiled once per shape and option set; under a user's transformation it is traced inline.
    """
    from ..lowrank._api import _affine_setup

    vmap_starts = bool(lowrank_kwargs.pop("vmap_starts", False))
    num_starts = lowrank_kwargs.get("num_starts", NUM_STARTS)
    xp = np if isinstance(mask, np.ndarray) else jnp
    vals = np.asarray(tracks) if xp is np else tracks
    obs_tracks = xp.where(mask[..., None], vals, 0)
    W = xp.concatenate([obs_tracks[..., 0], obs_tracks[..., 1]], axis=0)  # eq. (5) layout, (2F, P)
    mask2 = xp.concatenate([mask, mask], axis=0)
    weights2 = None if weights is None else xp.concatenate([weights, weights], axis=0)
    prob, obs, W, key, opts = _affine_setup("affine_low_rank", W, mask2, weights2, **lowrank_kwargs)
    args = (tracks, mask, weights, prob, obs, W, key, opts)
    static = dict(
        num_starts=num_starts,
        vmap_starts=vmap_starts,
        model=model,
        rank_rtol=rank_rtol,
        unique_rtol=unique_rtol,
        psd_rtol=psd_rtol,
    )
    if xp is np:
        with scoped_blas_threads():  # one OpenBLAS thread for the Cholesky solves, restored after
            return jax.block_until_ready(_missing_jit(*args, **static))
    return _missing_program(*args, **static)


def _missing_program(
    tracks, mask, weights, prob, obs, W, key, opts, num_starts, vmap_starts, model, rank_rtol, unique_rtol,
    psd_rtol,
):  # fmt: skip
    """The low-rank fit (:func:`sfm_jax.lowrank.affine_low_rank`), the metric step and the polish."""
    from ..lowrank._api import _affine_fit

    F, P = tracks.shape[:2]
    dtype = tracks.dtype
    fit = _affine_fit(prob, obs, W, key, opts, num_starts, vmap_starts)
    r = min(2 * F, P)
    s = jnp.concatenate([fit.singular_values.astype(dtype), jnp.zeros((r - 3,), dtype)])
    res0 = jax.tree_util.tree_map(lambda v: v[fit.best] if jnp.ndim(v) else v, fit.result)
    rec = _from_affine_factors(
        fit.Mhat, fit.Shat, fit.T, s, W, mask, model, res0, rank_rtol, unique_rtol, psd_rtol
    )
    return _polish(rec, tracks, mask, weights, POLISH_ROUNDS)


POLISH_ROUNDS = 5
"""Rounds of camera re-fit and point re-fit after the metric step of ``factorize(..., mask=)``."""


def _affine_maps(rotations, positions, model: Model):
    """Each camera's projection as an affine map about the origin: ``(J (F, 2, 3), c (F, 2))``.

    With the reference point of paraperspective at the origin (the points' centroid), every affine model
    projects ``s`` to ``J_f s + c_f``: J's rows are m_f, n_f of eq. (22) and c_f = (x_f, y_f).
    """
    dtype = rotations.dtype
    basis = jnp.concatenate([jnp.zeros((1, 3), dtype), jnp.eye(3, dtype=dtype)])
    origin = jnp.zeros(3, dtype)
    maps = jax.vmap(lambda R, t: _project_one(basis, R, t, origin, model))(rotations, positions)  # (F, 4, 2)
    return jnp.swapaxes(maps[:, 1:] - maps[:, :1], 1, 2), maps[:, 0]


def _refit_cameras(rec: Reconstruction, tracks, w, steps: int = 3) -> Reconstruction:
    """Re-fit every camera (rotation and position, 6 parameters) to the points by damped Gauss-Newton.

    Each frame is a separate 6-parameter least-squares problem over its observed points (weights ``w``
    ``(F, P)``); a frame whose fit does not improve keeps its camera.
    """
    dtype = rec.points.dtype
    origin = jnp.zeros(3, dtype)
    pts = rec.points
    eye6 = jnp.eye(6, dtype=dtype)

    def one(R, t, x, wf):
        sw = jnp.sqrt(wf)[:, None]

        def res(th):
            pr = _project_one(pts, rotation_from_axis_angle(th[:3]) @ R, t + th[3:], origin, rec.model)
            return (sw * (pr - x)).reshape(-1)

        def res_twice(th):
            r = res(th)
            return r, r

        def step(_, th):
            Jt, r = jax.jacfwd(res_twice, has_aux=True)(th)  # the residual traced once, with its Jacobian
            H = Jt.T @ Jt
            H = H + (1e-6 * jnp.trace(H) / 6 + jnp.finfo(dtype).tiny) * eye6
            return th - spd_solve(H, (Jt.T @ r)[:, None])[:, 0]

        zero = jnp.zeros(6, dtype)
        th = jax.lax.fori_loop(0, steps, step, zero)
        cost0, cost1 = jnp.sum(jax.vmap(res)(jnp.stack([zero, th])) ** 2, axis=1)
        th = jnp.where(jnp.isfinite(cost1) & (cost1 < cost0), th, zero)
        return rotation_from_axis_angle(th[:3]) @ R, t + th[3:]

    x = jnp.where(w[..., None] > 0, tracks, 0)
    R, t = jax.vmap(one)(rec.rotations, rec.positions, x, w)
    if rec.model == "orthographic":  # keep the undetermined depth at 1 (see Reconstruction.positions)
        k = R[:, 2]
        t = t - (jnp.sum(t * k, axis=1) + 1)[:, None] * k
    return dataclasses.replace(rec, rotations=R, positions=t)


def _polish(rec: Reconstruction, tracks, mask, weights, rounds: int) -> Reconstruction:
    """:func:`_polish_one` of ``rec`` and of its mirror, vmapped over the pair (one copy of the code)."""
    if rec.mirror is None:
        return _polish_one(rec, tracks, mask, weights, rounds)
    main = dataclasses.replace(rec, mirror=None)
    pair = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), main, rec.mirror)
    out = jax.vmap(lambda r: _polish_one(r, tracks, mask, weights, rounds))(pair)
    first = jax.tree_util.tree_map(lambda x: x[0], out)
    second = jax.tree_util.tree_map(lambda x: x[1], out)
    return dataclasses.replace(first, mirror=second)


def _polish_one(rec: Reconstruction, tracks, mask, weights, rounds: int) -> Reconstruction:
    """Fit the metric reconstruction to the observed entries: points, then ``rounds`` x (cameras, points).

    The metric step turns the affine motion M̂A into cameras of the model (orthonormal rows, eqs. 33-34 /
    47-48), which do not reproduce M̂A, and the affine points Ŝ were fitted to M̂A, not to them: on the
    dinosaur (77% missing) the paraperspective reprojection RMS was 2.08 px against the affine optimum's
    1.27 px. With the cameras fixed every affine model projects a point by an affine map, so the best
    points are a ``3 x 3`` weighted linear least-squares solve per point (exactly right for these
    cameras: :func:`_refit_points`); with the points fixed every camera is a 6-parameter fit. Alternating
    the two (block-coordinate descent on the model's own reprojection error; each block never increases
    it) brings the dinosaur to 1.36 px after one round and 1.31 px after five. M, T and the depths are then
    recomputed from the cameras (the paraperspective linearisation, as for refined reconstructions).
    """
    dtype = rec.points.dtype
    w = mask.astype(dtype) if weights is None else jnp.where(mask, weights, 0).astype(dtype)

    def sweep(i, r):  # sweep 0 re-fits the points only (each block is in the program once)
        r = jax.lax.cond(i > 0, lambda q: _refit_cameras(q, tracks, w), lambda q: q, r)
        return _refit_points(r, tracks, mask, weights)

    out = jax.lax.fori_loop(0, rounds + 1, sweep, rec)
    J, c = _affine_maps(out.rotations, out.positions, rec.model)
    F = J.shape[0]
    M = jnp.concatenate([J[:, 0], J[:, 1]], axis=0)
    T = jnp.concatenate([c[:, 0], c[:, 1]])
    depths = (
        rec.depths if rec.model == "orthographic" else -jnp.sum(out.positions * out.rotations[:, 2], axis=1)
    )
    out = dataclasses.replace(out, M=M.reshape(2 * F, 3), T=T, depths=depths)
    ok = _all_finite((out.rotations, out.positions, out.points, out.M, out.T, out.depths))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), out, rec)


def _refit_points(rec: Reconstruction, tracks, mask, weights) -> Reconstruction:
    """``rec`` with the points re-fitted to its cameras on the observed entries (its mirror untouched).

    The metric step turns the affine motion M̂A into cameras of the model (orthonormal rows, eqs. 33-34 /
    47-48), which do not reproduce M̂A exactly; the affine points Ŝ were fitted to M̂A, not to them. With
    the cameras fixed, every one of the four affine models projects a point by an affine map (about the
    points' centroid, the origin), so the best points for those cameras are a ``3 x 3`` weighted linear
    least-squares solve per point, here under the constraint that their centroid stays at the origin (the
    gauge, and the reference point of the paraperspective projection). Points seen in fewer than two
    frames, which this does not determine, keep their values. On the dinosaur (77% missing) this alone
    lowers the paraperspective reprojection RMS from 2.08 px to 1.70 px.
    """
    dtype = rec.points.dtype
    J, c = _affine_maps(rec.rotations, rec.positions, rec.model)
    w = mask.astype(dtype) if weights is None else jnp.where(mask, weights, 0).astype(dtype)
    obs = jnp.where(mask[..., None], tracks, 0) - c[:, None, :]
    A = jnp.einsum("fp,fik,fil->pkl", w, J, J)  # (P, 3, 3)
    b = jnp.einsum("fp,fik,fpi->pk", w, J, obs)  # (P, 3)
    seen = jnp.sum(w > 0, axis=0) >= 2
    eye = jnp.eye(3, dtype=dtype)
    Ainv = spd_inverse(jnp.where(seen[:, None, None], A, eye))
    Ainv = jnp.where(seen[:, None, None], Ainv, 0)
    # Lagrange multiplier mu of sum_p s_p = 0 (the points not re-fitted count with their old values).
    fixed = jnp.sum(jnp.where(seen[:, None], 0, rec.points), axis=0)
    rhs = jnp.einsum("pkl,pl->k", Ainv, b) + fixed
    mu = spd_solve(_ridge3(jnp.sum(Ainv, axis=0)), rhs[:, None])[:, 0]
    pts = jnp.where(seen[:, None], jnp.einsum("pkl,pl->pk", Ainv, b - mu[None]), rec.points)
    ok = jnp.all(jnp.isfinite(pts))
    return dataclasses.replace(rec, points=jnp.where(ok, pts, rec.points))


def _ridge3(S):
    """``S + 1e-12 * trace(S) / 3 * I``: keeps the (positive semi-definite) 3 x 3 sum invertible."""
    return S + (1e-12 * jnp.trace(S) / 3 + jnp.finfo(S.dtype).tiny) * jnp.eye(3, dtype=S.dtype)


# One program per shape and option set (small ones compiled quickly: sfm_jax.runtime.jit_quick_when_small).
_missing_jit = jit_quick_when_small(
    _missing_program,
    static_argnames=("num_starts", "vmap_starts", "model", "rank_rtol", "unique_rtol", "psd_rtol"),
)
