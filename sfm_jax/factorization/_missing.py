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
from ..lowrank import NUM_STARTS
from ..lowrank._rowvp import LARGE_COMPILE_OPTIONS
from ..reconstruction import Reconstruction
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
    from ..lowrank._api import _affine_setup, _slots

    vmap_starts = bool(lowrank_kwargs.pop("vmap_starts", False))
    num_starts = lowrank_kwargs.get("num_starts", NUM_STARTS)
    xp = np if isinstance(mask, np.ndarray) else jnp
    vals = np.asarray(tracks) if xp is np else tracks
    obs_tracks = xp.where(mask[..., None], vals, 0)
    W = xp.concatenate([obs_tracks[..., 0], obs_tracks[..., 1]], axis=0)  # eq. (5) layout, (2F, P)
    mask2 = xp.concatenate([mask, mask], axis=0)
    weights2 = None if weights is None else xp.concatenate([weights, weights], axis=0)
    prob, obs, W, key, opts, start = _affine_setup("factorize", W, mask2, weights2, **lowrank_kwargs)
    args = (tracks, mask, weights, prob, obs, W, key, opts, start)
    static = dict(
        slots=_slots(num_starts),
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
    tracks, mask, weights, prob, obs, W, key, opts, start, slots, vmap_starts, model, rank_rtol, unique_rtol,
    psd_rtol,
):  # fmt: skip
    """The low-rank fit (:func:`sfm_jax.lowrank.affine_low_rank`), the metric step and the polish."""
    from ..lowrank._api import _affine_fit

    F, P = tracks.shape[:2]
    dtype = tracks.dtype
    fit = _affine_fit(prob, obs, W, key, opts, start, slots, vmap_starts)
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
    """Each camera's projection as an affine map about the origin: ``(J (..., 2, 3), c (..., 2))``.

    With the reference point of paraperspective at the origin (the points' centroid), every affine model
    projects ``s`` to ``J_f s + c_f``: J's rows are m_f, n_f of eq. (22) and c_f = (x_f, y_f), the image
    of the origin. ``rotations`` ``(..., 3, 3)``, ``positions`` ``(..., 3)``.
    """
    return _affine_maps_at(rotations, _origin(rotations, positions), model)


def _affine_maps_at(R, O, model: Model):
    """:func:`_affine_maps` of cameras ``R`` ``(..., 3, 3)`` with the world origin at ``O`` ``(..., 3)``.

    With ``z = O_2`` the depth of the centroid and ``X = R s + O`` a point's camera-frame position:
    orthographic ``u = X_0`` (eq. 1), scaled orthographic ``u = X_0 / z`` (eq. 50), paraperspective
    ``u = (X_0 - (O_0 / z)(X_2 - z)) / z`` (eq. 15 with unit focal length), v likewise with index 1; these
    are :func:`sfm_jax.camera.project`'s models with the reference point at the origin. So ``c = O_{0,1}``,
    ``O_{0,1} / z`` and ``O_{0,1} / z``, and ``J = R_{0,1}``, ``R_{0,1} / z`` and ``(R_{0,1} - c R_2) / z``.
    """
    R01, O01 = R[..., :2, :], O[..., :2]
    if model == "orthographic":
        return R01, O01
    inv_z = 1.0 / O[..., 2:]  # (..., 1)
    c = O01 * inv_z
    if model == "scaled_orthographic":
        return R01 * inv_z[..., None], c
    return (R01 - c[..., None] * R[..., 2:, :]) * inv_z[..., None], c


def _rotation_terms(w):
    """Rodrigues' formula for axis-angle ``w`` ``(..., 3)``: ``R`` and the terms its derivative uses."""
    dtype = w.dtype
    theta2 = jnp.sum(w * w, axis=-1)[..., None, None]
    small = theta2 < 1e-8
    safe = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(safe)
    sin, cos = jnp.sin(theta), jnp.cos(theta)
    a = jnp.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, sin / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - cos) / safe)
    batch = w.shape[:-1]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), batch + (3, 3))
    E = np.stack([np.cross(np.eye(3)[k], -np.eye(3)) for k in range(3)]).astype(dtype)
    E = jnp.broadcast_to(E, batch + (3, 3, 3))  # E[..., k, :, :] = [e_k]_x: row i is e_i x e_k
    K = jnp.einsum("...kij,...k->...ij", E, w)
    K2 = w[..., :, None] * w[..., None, :] - theta2 * eye
    return eye + a * K + b * K2, (theta2, small, safe, cos, a, b, E, K, K2)


def _rotation(w):
    """``exp([w]_x)`` ``(..., 3, 3)`` for axis-angle ``w`` ``(..., 3)`` (:func:`_rodrigues` without dR)."""
    return _rotation_terms(w)[0]


def _rodrigues(w):
    """Rodrigues' formula and its derivative for axis-angle vectors ``w`` ``(..., 3)``, in array operations.

    ``exp([w]_x) = I + a K + b K^2`` with ``K = [w]_x``, ``a = sin(theta) / theta``, ``b = (1 - cos(theta)) /
    theta^2`` (the Taylor series below theta^2 = 1e-8, as :func:`sfm_jax.rotations.rotation_from_axis_angle`),
    and ``d exp / d w_k = a' 2 w_k K + a E_k + b' 2 w_k K^2 + b (E_k K + K E_k)`` with ``E_k = [e_k]_x`` and
    ``'`` the derivative with respect to theta^2. Returns ``(R (..., 3, 3), dR (..., 3, 3, 3))``,
    ``dR[..., k]`` the derivative along ``w_k``.
    """
    R, (theta2, small, safe, cos, a, b, E, K, K2) = _rotation_terms(w)
    da = jnp.where(small, -1.0 / 6.0 + theta2 / 60.0, (cos - a) / (2 * safe))
    db = jnp.where(small, -1.0 / 24.0 + theta2 / 360.0, (a / 2 - b) / safe)
    EK = jnp.einsum("...kij,...jl->...kil", E, K)
    KE = jnp.einsum("...ij,...kjl->...kil", K, E)
    wk = w[..., :, None, None]
    dR = 2 * wk * (da[..., None] * K[..., None, :, :] + db[..., None] * K2[..., None, :, :])
    dR = dR + a[..., None] * E + b[..., None] * (EK + KE)  # (..., k, 3, 3)
    return R, jnp.moveaxis(dR, -3, -1)


def _origin(R, t):
    """The world origin in the camera frame, ``-R t`` ``(..., 3)``, for ``R (..., 3, 3)``, ``t (..., 3)``."""
    return -(R[..., 0] * t[..., 0, None] + R[..., 1] * t[..., 1, None] + R[..., 2] * t[..., 2, None])


def _homogeneous(pts):
    """``[s, 1]`` ``(..., 4)`` for points ``s`` ``(..., 3)``."""
    return jnp.concatenate([pts, jnp.ones_like(pts[..., :1])], axis=-1)


def _camera_maps(th, R0, t0, model: Model):
    """Each camera ``exp([a]_x) R0``, ``t0 + dt`` as its affine projection ``H`` ``(..., 2, 4)``.

    ``th`` ``(..., 6)`` is ``(a, dt)``; ``R0`` ``(..., 3, 3)``, ``t0`` ``(..., 3)``. Every affine model
    projects a point s by ``H [s, 1]`` (:func:`_affine_maps`), exactly.
    """
    R = _rotation(th[..., :3]) @ R0
    J, c = _affine_maps(R, t0 + th[..., 3:], model)
    return jnp.concatenate([J, c[..., None]], axis=-1)


def _camera_normal_equations(th, R0, t0, M2, X, model: Model):
    """Gauss-Newton normal equations ``(JᵀJ (B, F, 6, 6), Jᵀr (B, F, 6))`` of every camera's re-fit.

    The residual of point p in frame f is ``r = H_f(th) [s_p, 1] - x_fp`` (weighted by ``w_fp``), affine
    in ``[s_p, 1]``, so its Jacobian is ``(dH_f / dth) [s_p, 1]`` and the sums over the points only need
    each frame's weighted moments ``M2 = Σ_p w [s, 1][s, 1]ᵀ`` ``(B, F, 4, 4)`` and
    ``X = Σ_p w [s, 1] xᵀ`` ``(B, F, 4, 2)``: ``JᵀJ = Σ_c D_cᵀ M2 D_c`` and ``Jᵀr = Σ_c D_cᵀ (M2 H_cᵀ - X_c)``
    with ``D = dH / dth`` ``(2, 4, 6)`` (forward mode on the 6 parameters of one camera). The points'
    dense ``(F, P)`` arrays are summed once per round, not in every step. D is the derivative of the
    affine map (:func:`_affine_maps_at`) along the tangents of ``(R, O)`` that Rodrigues' derivative
    (:func:`_rodrigues`) gives.
    """
    Ea, dEa = _rodrigues(th[..., :3])
    R = Ea @ R0
    t = t0 + th[..., 3:]
    dR = jnp.einsum("...ijk,...jl->...ilk", dEa, R0)  # (..., 3, 3, 3): along a_k
    # tangents of (R, O = -R t) along the 6 parameters (a, dt): dO = -dR t along a, -R e_k along dt
    dR6 = jnp.concatenate([dR, jnp.zeros_like(dR)], axis=-1)  # (..., 3, 3, 6)
    dO6 = jnp.concatenate([-jnp.einsum("...ijk,...j->...ik", dR, t), -R], axis=-1)  # (..., 3, 6)

    def maps(R, O):
        J, c = _affine_maps_at(R, O, model)
        return jnp.concatenate([J, c[..., None]], axis=-1)

    O = _origin(R, t)
    H = maps(R, O)  # (..., 2, 4)
    D = jax.vmap(lambda r, o: jax.jvp(maps, (R, O), (r, o))[1], in_axes=-1, out_axes=-1)(dR6, dO6)
    E = jnp.einsum("...kl,...cl->...kc", M2, H) - X  # Σ_p w [s, 1] rᵀ  (..., 4, 2)
    JtJ = jnp.einsum("...ckl,...km,...cmn->...ln", D, M2, D)
    Jtr = jnp.einsum("...ckl,...kc->...l", D, E)
    return JtJ, Jtr


def _refit_cameras(pair: Reconstruction, tracks, w, steps: int = 3) -> Reconstruction:
    """Re-fit every camera (rotation and position, 6 parameters) to the points by damped Gauss-Newton.

    ``pair`` holds reconstructions of an affine model stacked on a leading axis B (the member and its
    mirror, or the member alone); each of their frames is a separate 6-parameter least-squares problem
    over its observed points (weights ``w`` ``(F, P)``): the camera ``exp([a]_x) R``, ``t + dt`` with
    ``theta = (a, dt)`` from zero. The normal equations come from the frames' weighted point moments
    (:func:`_camera_normal_equations`), formed once; the cost before and after, which decides whether a
    frame keeps its new camera (it does not when its fit did not improve), from the residuals themselves.
    """
    dtype = pair.points.dtype
    model = pair.model
    R0, t0, pts = pair.rotations, pair.positions, pair.points
    sh = _homogeneous(pts)  # (B, P, 4)
    x = jnp.where(w[..., None] > 0, tracks, 0)  # (F, P, 2)
    M2 = jnp.einsum("fp,bpkl->bfkl", w, sh[..., :, None] * sh[..., None, :])
    X = jnp.einsum("fpc,bpk->bfkc", w[..., None] * x, sh)
    eye6 = jnp.broadcast_to(jnp.eye(6, dtype=dtype), t0.shape[:-1] + (6, 6))

    def cost(th):  # (K, B, F) for K increments: Σ_p w |H [s, 1] - x|², from the residuals (no cancellation)
        H = _camera_maps(th, R0[None], t0[None], model)
        r = jnp.einsum("kbfcl,bpl->kbfpc", H, sh) - x[None, None]
        return jnp.einsum("fp,kbfpc->kbf", w, r * r)

    def step(_, th):
        JtJ, Jtr = _camera_normal_equations(th, R0, t0, M2, X, model)
        ridge = 1e-6 * jnp.trace(JtJ, axis1=-2, axis2=-1) / 6 + jnp.finfo(dtype).tiny
        return th - spd_solve(JtJ + ridge[..., None, None] * eye6, Jtr[..., None])[..., 0]

    zero = jnp.zeros(t0.shape[:-1] + (6,), dtype)  # (B, F, 6)
    th = jax.lax.fori_loop(0, steps, step, zero)
    cost0, cost1 = cost(jnp.stack([zero, th]))  # before and after, in one trace
    th = jnp.where((jnp.isfinite(cost1) & (cost1 < cost0))[..., None], th, zero)
    R = _rotation(th[..., :3]) @ R0
    t = t0 + th[..., 3:]
    if model == "orthographic":  # keep the undetermined depth at 1 (see Reconstruction.positions)
        k = R[..., 2, :]
        t = t - (jnp.sum(t * k, axis=-1) + 1)[..., None] * k
    return dataclasses.replace(pair, rotations=R, positions=t)


def _polish(rec: Reconstruction, tracks, mask, weights, rounds: int) -> Reconstruction:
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

    ``rec`` and its mirror are polished side by side (stacked on a leading axis; the loops run outside
    the vmaps over that axis, so each is traced once).
    """
    dtype = rec.points.dtype
    w = mask.astype(dtype) if weights is None else jnp.where(mask, weights, 0).astype(dtype)
    members = [dataclasses.replace(rec, mirror=None)] + ([] if rec.mirror is None else [rec.mirror])
    pair = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *members)

    def refit_points(p):
        return _refit_points(p, tracks, mask, weights)

    def sweep(i, p):  # the cameras from the second sweep on, then the points (each traced once)
        p = jax.lax.cond(i > 0, lambda p: _refit_cameras(p, tracks, w), lambda p: p, p)
        return refit_points(p)

    out = jax.lax.fori_loop(0, rounds + 1, sweep, pair)
    out = jax.vmap(_finish)(out, pair)
    first, *second = (jax.tree_util.tree_map(lambda x, i=i: x[i], out) for i in range(len(members)))
    return dataclasses.replace(first, mirror=second[0] if second else None)


def _finish(out: Reconstruction, rec: Reconstruction) -> Reconstruction:
    """M, T and the depths of the polished ``out`` from its cameras; ``rec`` where ``out`` is not finite."""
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


def _refit_points(pair: Reconstruction, tracks, mask, weights) -> Reconstruction:
    """``pair`` with the points re-fitted to its cameras on the observed entries (mirrors untouched).

    ``pair`` holds reconstructions stacked on a leading axis B (as in :func:`_refit_cameras`). The metric
    step turns the affine motion M̂A into cameras of the model (orthonormal rows, eqs. 33-34 / 47-48),
    which do not reproduce M̂A exactly; the affine points Ŝ were fitted to M̂A, not to them. With the
    cameras fixed, every one of the four affine models projects a point by an affine map (about the
    points' centroid, the origin), so the best points for those cameras are a ``3 x 3`` weighted linear
    least-squares solve per point, here under the constraint that their centroid stays at the origin (the
    gauge, and the reference point of the paraperspective projection). Points seen in fewer than two
    frames, which this does not determine, keep their values. On the dinosaur (77% missing) this alone
    lowers the paraperspective reprojection RMS from 2.08 px to 1.70 px.
    """
    dtype = pair.points.dtype
    B, P = pair.points.shape[:2]
    J, c = _affine_maps(pair.rotations, pair.positions, pair.model)  # (B, F, 2, 3), (B, F, 2)
    w = mask.astype(dtype) if weights is None else jnp.where(mask, weights, 0).astype(dtype)
    obs = jnp.where(mask[..., None], tracks, 0)[None] - c[:, :, None, :]  # (B, F, P, 2)
    A = jnp.einsum("fp,bfik,bfil->bpkl", w, J, J)  # (B, P, 3, 3)
    b = jnp.einsum("fp,bfik,bfpi->bpk", w, J, obs)  # (B, P, 3)
    seen = jnp.sum(w > 0, axis=0) >= 2
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (B, P, 3, 3))
    Ainv = spd_inverse(jnp.where(seen[None, :, None, None], A, eye))
    Ainv = jnp.where(seen[None, :, None, None], Ainv, 0)
    # Lagrange multiplier mu of sum_p s_p = 0 (the points not re-fitted count with their old values).
    fixed = jnp.sum(jnp.where(seen[None, :, None], 0, pair.points), axis=1)
    rhs = jnp.einsum("bpkl,bpl->bk", Ainv, b) + fixed
    mu = spd_solve(_ridge3(jnp.sum(Ainv, axis=1)), rhs[..., None])[..., 0]
    pts = jnp.where(seen[None, :, None], jnp.einsum("bpkl,bpl->bpk", Ainv, b - mu[:, None]), pair.points)
    ok = jnp.all(jnp.isfinite(pts), axis=(1, 2))
    return dataclasses.replace(pair, points=jnp.where(ok[:, None, None], pts, pair.points))


def _ridge3(S):
    """``S + 1e-12 * trace(S) / 3 * I`` for ``(B, 3, 3)`` S: keeps the (PSD) 3 x 3 sums invertible."""
    scale = 1e-12 * jnp.trace(S, axis1=-2, axis2=-1) / 3 + jnp.finfo(S.dtype).tiny
    return S + scale[:, None, None] * jnp.eye(3, dtype=S.dtype)[None]


# One program per shape and option set (small ones compiled quickly: sfm_jax.runtime.jit_quick_when_small;
# large ones with the low-rank engine's options).
_missing_jit = jit_quick_when_small(
    _missing_program,
    static_argnames=("slots", "vmap_starts", "model", "rank_rtol", "unique_rtol", "psd_rtol"),
    large_options=LARGE_COMPILE_OPTIONS,
)
