"""Paraperspective metric constraints and motion recovery (Poelman & Kanade 1997, sections 4.3-4.4)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..rotations import nearest_orthonormal_pair, rotation_from_axis_angle
from ._common import quadratic_rows, safe_norm

__all__ = ["constraints", "recover_motion", "depths", "GAUSS_NEWTON_STEPS"]

GAUSS_NEWTON_STEPS = 8
"""Fixed number of Gauss-Newton steps of the non-linear fit of i_f, j_f, z_f to eq. (33)."""


def _split(T):
    F = T.shape[0] // 2
    return T[:F], T[F:]


def constraints(Mhat: jax.Array, T: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eqs. (29), (31), (32) as ``C q = b`` with ``C`` of shape ``(2F + 1, 6)``.

    (29): ``|m_f|^2 / (1 + x_f^2) - |n_f|^2 / (1 + y_f^2) = 0``;
    (31): ``m_f . n_f - x_f y_f / 2 (|m_f|^2 / (1 + x_f^2) + |n_f|^2 / (1 + y_f^2)) = 0``;
    (32): ``|m_1|^2 = 1``. x_f, y_f are the registration T (eq. 25).
    """
    F = Mhat.shape[0] // 2
    x, y = _split(T)
    m, n = Mhat[:F], Mhat[F:]
    rmm = quadratic_rows(m, m) / (1.0 + x * x)[:, None]
    rnn = quadratic_rows(n, n) / (1.0 + y * y)[:, None]
    rmn = quadratic_rows(m, n)
    C = jnp.concatenate(
        [rmm - rnn, rmn - 0.5 * (x * y)[:, None] * (rmm + rnn), quadratic_rows(m[:1], m[:1])], axis=0
    )
    dtype = Mhat.dtype
    b = jnp.concatenate([jnp.zeros((2 * F,), dtype), jnp.ones((1,), dtype)])
    return C, b


def depths(M: jax.Array, T: jax.Array) -> jax.Array:
    """Eq. (29): ``1 / z_f^2`` as the mean of ``|m_f|^2 / (1 + x_f^2)`` and ``|n_f|^2 / (1 + y_f^2)``."""
    F = M.shape[0] // 2
    x, y = _split(T)
    inv_z2 = 0.5 * (
        jnp.sum(M[:F] ** 2, axis=-1) / (1.0 + x * x) + jnp.sum(M[F:] ** 2, axis=-1) / (1.0 + y * y)
    )
    ok = inv_z2 > 0
    return jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, inv_z2, 1.0)), 1.0)


def _cross_rows_solve(g1, g2, g3, h):
    """``G^{-1} h`` for ``G = [g1; g2; g3]`` by the adjugate, finite when G is singular."""
    c23, c31, c12 = jnp.cross(g2, g3), jnp.cross(g3, g1), jnp.cross(g1, g2)
    det = jnp.dot(g1, c23)
    tiny = jnp.finfo(g1.dtype).tiny
    ok = jnp.abs(det) > tiny
    safe_det = jnp.where(ok, det, 1.0)
    return jnp.where(ok, (h[0] * c23 + h[1] * c31 + h[2] * c12) / safe_det, jnp.zeros_like(g1))


def _frame(m, n, x, y, z0):
    """Motion recovery of one frame: eqs. (35)-(39), closest orthonormals, Gauss-Newton fit to (33)."""
    dtype = m.dtype
    tiny = jnp.finfo(dtype).tiny
    nm, nn = safe_norm(m), safe_norm(n)
    mt = jnp.sqrt(1.0 + x * x) * m / jnp.where(nm > tiny, nm, 1.0)  # eq. (37)
    nt = jnp.sqrt(1.0 + y * y) * n / jnp.where(nn > tiny, nn, 1.0)
    H = jnp.stack([jnp.ones((), dtype), -x, -y])  # eq. (36)
    k = _cross_rows_solve(jnp.cross(mt, nt), mt, nt, H)  # eq. (38)
    i, j = nearest_orthonormal_pair(jnp.cross(nt, k), jnp.cross(k, mt))  # eq. (39) + closest orthonormals
    R0 = jnp.stack([i, j, jnp.cross(i, j)])

    def residual(params, R):
        E = rotation_from_axis_angle(params[:3])
        Rn = E @ R  # rows rotated about camera-frame axes: a left perturbation
        zz = params[3]
        return jnp.concatenate([Rn[0] - zz * m - x * Rn[2], Rn[1] - zz * n - y * Rn[2]])  # eq. (33)

    def step(_, carry):
        R, z = carry
        p0 = jnp.concatenate([jnp.zeros((3,), dtype), z[None]])
        r = residual(p0, R)
        J = jax.jacfwd(residual)(p0, R)
        JtJ = J.T @ J
        mu = 1e-12 * (jnp.trace(JtJ) + 1.0)
        delta = jnp.linalg.solve(JtJ + mu * jnp.eye(4, dtype=dtype), -(J.T @ r))
        R = rotation_from_axis_angle(delta[:3]) @ R
        return R, z + delta[3]

    R, _ = jax.lax.fori_loop(0, GAUSS_NEWTON_STEPS, step, (R0, z0))
    return R


def recover_motion(M: jax.Array, T: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Section 4.4's motion recovery for every frame (vmapped).

    k_f from ``G_f k_f = H_f`` (35)-(38), i_f, j_f from (39), the closest orthonormal pair, then a
    fixed-step Gauss-Newton fit of the orthonormal i_f, j_f and z_f to eq. (33).

    Returns:
        ``(rotations (F, 3, 3), depths (F,))``; the depths come from eq. (29) as in the paper.
    """
    F = M.shape[0] // 2
    x, y = _split(T)
    z = depths(M, T)
    R = jax.vmap(_frame)(M[:F], M[F:], x, y, z)
    return R, z
