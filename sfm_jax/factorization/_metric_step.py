"""From affine factors to a metric reconstruction: the metric step, motion recovery, the mirror pair.

:func:`_from_affine_factors` takes ``W ≈ M̂ Ŝ + T 1^T`` from any source (the SVD of complete data, the
low-rank fit of missing data), solves the model's metric constraints
(:mod:`sfm_jax.factorization.metric`), recovers the motion of both members of the mirror pair in one
vmapped trace, scores them under full perspective and classifies the outcome (:data:`RANK_RTOL`,
:data:`UNIQUE_RTOL`, :data:`SPREAD_RTOL`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .._checks import AffineModel
from .._results import RESULTS
from ..gauge import depth_scale
from ..reconstruction import Reconstruction
from . import metric

__all__ = ["RANK_RTOL", "UNIQUE_RTOL", "SPREAD_RTOL"]


RANK_RTOL = 1e-6
"""W* counts as rank deficient (``RESULTS.rank_deficient``) when ``sigma_3 <= RANK_RTOL * sigma_1``.

Affine data of a planar or collinear scene, or of a sequence without rotation, have sigma_3 = 0 up to
rounding (about 1e-16 sigma_1), far below the threshold. The section-6.1 scenes (3-D objects, 30 degrees
of rotation) with 2 px noise on 512 px images have sigma_3 / sigma_1 of 0.16 to 0.22, far above it, at
every depth. Noise lifts sigma_3 of a noisy planar scene to the noise level (about 2e-2 sigma_1 for 2 px
on 512 px), indistinguishable by rank alone from a 3-D scene with little rotation: such data are not
called rank deficient here (pass a larger ``rank_rtol`` that matches the noise, or use
``sfm_jax.uniqueness.analyze`` with a noise level)."""


UNIQUE_RTOL = 1e-6
"""Hu & Ahuja's D matrix (of the orthonormal basis U_3 of W*'s column space) counts as rank deficient
(``RESULTS.not_unique``) when its smallest singular value is at most ``UNIQUE_RTOL`` times its largest."""


SPREAD_RTOL = 1e-8
"""The points count as coincident (``RESULTS.degenerate``) when sigma_1 of W* is at most this times the norm
of W itself, or of a W with entries 1 if that is larger (normalized coordinates are angles: a spread of
1e-8 is none), and at least 100 machine epsilons: every point at the same image position in each frame."""


def _row_sums(x):
    """Sums along the last axis as a matrix-vector product with ones.

    On XLA:CPU a reduction fused with a long element-wise producer runs several times slower than the
    producer alone; a ``dot`` is not fused, so the producer runs as a fast element-wise pass.
    """
    return x @ jnp.ones((x.shape[-1],), x.dtype)


def _recover(Mhat, Shat, T, A, model: AffineModel, motion=None):
    """Motion recovery with a given A, the first-frame gauge, depths, translations; z_1 = 1.

    ``motion``: the ``(R, z)`` of :func:`sfm_jax.factorization.metric.recover_motion` of ``M̂ A`` when the
    caller has them (default: computed here).
    """
    F = Mhat.shape[0] // 2
    M = Mhat @ A
    S = jnp.linalg.solve(A, Shat)  # S = A^{-1} Ŝ
    R, z = metric.recover_motion(M, T, model) if motion is None else motion
    # Align the world with the first camera: R_f <- R_f R_1^T, s <- R_1 s, m <- m R_1^T (products
    # with K = 3 written out: small dots are slow on XLA:CPU under vmap).
    R1 = R[0]
    R = jnp.sum(R[:, :, None, :] * R1[None, None, :, :], axis=-1)
    S = R1 @ S
    M = M @ R1.T
    if model != "orthographic":
        # Fix the scale by z_1 = 1 (the metric constraint |m_1| = 1 fixed it only up to sqrt(1 + x_1^2)
        # for paraperspective, and in the least-squares sense).
        c = depth_scale(z[0])  # the gauge's z_1 = 1 (sfm_jax.gauge)
        z = z * c
        S = S * c
        M = M / c
        A = A / c
    x, y = T[:F], T[F:]
    # Eqs. (19)-(20) / (52)-(53) / (3): t_f . i_f = -x_f z_f, t_f . j_f = -y_f z_f, t_f . k_f = -z_f.
    positions = -((x * z)[:, None] * R[:, 0] + (y * z)[:, None] * R[:, 1] + z[:, None] * R[:, 2])
    return R, positions, S.T, z, M, A @ A.T


def _perspective_rms(points, rotations, positions, W, obs):
    """RMS reprojection error under full perspective (eq. 40) over the observed entries; inf if NaN.

    ``W`` is the ``(2F, P)`` measurement matrix of the tracks and ``obs`` the ``(F, P)`` mask. Written
    component-wise on ``(F, P)`` arrays (this runs for both members of the pair in every factorization).
    """
    F = rotations.shape[0]
    R = rotations
    o = -jnp.sum(R * positions[:, None, :], axis=-1)  # (F, 3): R_f (0 - t_f)

    def cam(c):  # (F, P) camera coordinate c of every point
        return (
            R[:, c, 0][:, None] * points[None, :, 0]
            + R[:, c, 1][:, None] * points[None, :, 1]
            + R[:, c, 2][:, None] * points[None, :, 2]
            + o[:, c][:, None]
        )

    inv_z = 1.0 / cam(2)
    r2 = (cam(0) * inv_z - W[:F]) ** 2 + (cam(1) * inv_z - W[F:]) ** 2
    total = jnp.sum(_row_sums(jnp.where(obs, r2, 0.0)))
    n = jnp.maximum(jnp.sum(obs), 1)
    ok = jnp.isfinite(total)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, total, 0.0) / n), jnp.inf)


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]
    return functools.reduce(jnp.logical_and, leaves, jnp.asarray(True))


def _from_affine_factors(
    Mhat, Shat, T, singular_values, W, obs, model: AffineModel, result0, rank_rtol, unique_rtol, psd_rtol
) -> Reconstruction:
    """The metric step and motion recovery from affine factors ``W ≈ M̂ Ŝ + T 1^T`` (any source).

    ``W`` is the ``(2F, P)`` measurement matrix (entries where ``obs`` is false are ignored).
    """
    dtype = Mhat.dtype
    # Centroid at the origin (already so for the SVD of W*; the low-rank path may differ slightly).
    sbar = jnp.mean(Shat, axis=1)
    T = T + Mhat @ sbar
    Shat = Shat - sbar[:, None]

    sol = metric.solve(Mhat, T, model, psd_rtol=psd_rtol)

    # Uniqueness (Hu & Ahuja Theorem 3.1): rank of D built on an orthonormal basis of W*'s column space.
    Ub, _ = jnp.linalg.qr(jax.lax.stop_gradient(Mhat))
    dsv = jnp.linalg.svd(metric.D_matrix(Ub), compute_uv=False)
    not_unique = dsv[-1] <= unique_rtol * jnp.maximum(dsv[0], jnp.finfo(dtype).tiny)
    sv = jax.lax.stop_gradient(singular_values)
    rank_def = sv[2] <= rank_rtol * sv[0]
    # All points at one image position in every frame (W* ~ 0 against W itself): nothing to factorize.
    obs2 = jnp.concatenate([obs, obs], axis=0)
    w_norm = jnp.sqrt(jnp.sum(jnp.where(obs2, jax.lax.stop_gradient(W), 0.0) ** 2))
    w_norm = jnp.maximum(w_norm, jnp.sqrt(jnp.sum(obs2).astype(dtype)))  # RMS floor 1: normalized units
    no_spread = sv[0] <= max(SPREAD_RTOL, 100 * float(jnp.finfo(dtype).eps)) * w_norm

    result = result0
    result = RESULTS.where(result == RESULTS.successful, sol.result, result)
    result = RESULTS.where(not_unique, RESULTS.not_unique, result)
    result = RESULTS.where(rank_def, RESULTS.rank_deficient, result)
    result = RESULTS.where(no_spread & (result != RESULTS.nonfinite), RESULTS.degenerate, result)

    J = jnp.diag(jnp.array([1.0, 1.0, -1.0], dtype))

    def recover(A, motion):
        R, t, pts, z, M, Q = _recover(Mhat, Shat, T, A, model, motion)
        return R, t, pts, z, M, Q, _perspective_rms(pts, R, t, W, obs)

    # Both members of the pair in one vmapped trace (A and A J). Their motion recovery (per frame, with a
    # loop for paraperspective) runs once on the 2F frames of both, outside the vmap (a loop under vmap is
    # traced again by its batching rule).
    As = jnp.stack([sol.A, sol.A @ J])
    F = Mhat.shape[0] // 2
    Ms = jax.vmap(lambda A: Mhat @ A)(As)  # (2, 2F, 3)
    R2, z2 = metric.recover_motion(
        jnp.concatenate([Ms[:, :F].reshape(2 * F, 3), Ms[:, F:].reshape(2 * F, 3)]),
        jnp.concatenate([T[:F], T[:F], T[F:], T[F:]]),
        model,
    )
    pair = jax.vmap(recover)(As, (R2.reshape(2, F, 3, 3), z2.reshape(2, F)))
    a = jax.tree_util.tree_map(lambda x: x[0], pair)
    b = jax.tree_util.tree_map(lambda x: x[1], pair)
    first_better = ~(b[-1] < a[-1])  # NaN-safe: prefer the first unless the mirror is strictly better

    def pick(x, y):
        return jnp.where(first_better, x, y)

    best = jax.tree_util.tree_map(pick, a, b)
    other = jax.tree_util.tree_map(pick, b, a)

    def build(s, res, mirror):
        R, t, pts, z, M, Q, _ = s
        return Reconstruction(
            rotations=R,
            positions=t,
            points=pts,
            depths=z,
            M=M,
            T=T,
            singular_values=singular_values,
            Q=Q,
            result=res,
            model=model,
            mirror=mirror,
        )

    finite_best = _all_finite(best[:-1])
    finite_other = _all_finite(other[:-1])
    res_best = RESULTS.where(finite_best, result, RESULTS.nonfinite)
    res_other = RESULTS.where(finite_other, result, RESULTS.nonfinite)
    return build(best, res_best, build(other, res_other, None))
