"""Paraperspective metric constraints and motion recovery (Poelman & Kanade 1997, sections 4.3-4.4)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..._numeric import safe_div
from ...rotations import nearest_orthonormal_pair
from ._common import quadratic_rows

__all__ = ["constraints", "recover_motion", "depths", "GAUSS_NEWTON_STEPS"]

GAUSS_NEWTON_STEPS = 8
"""Fixed number of Gauss-Newton steps of the non-linear fit of i_f, j_f, z_f to eq. (33)."""


def _split(T):
    F = T.shape[0] // 2
    return T[:F], T[F:]


def constraints(
    Mhat: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]
) -> tuple[Float[Array, "2*F+1 6"], Float[Array, " 2*F+1"]]:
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


def depths(M: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]) -> Float[Array, " F"]:
    """Eq. (29): ``1 / z_f^2`` as the mean of ``|m_f|^2 / (1 + x_f^2)`` and ``|n_f|^2 / (1 + y_f^2)``."""
    F = M.shape[0] // 2
    x, y = _split(T)
    inv_z2 = 0.5 * (
        jnp.sum(M[:F] ** 2, axis=-1) / (1.0 + x * x) + jnp.sum(M[F:] ** 2, axis=-1) / (1.0 + y * y)
    )
    ok = inv_z2 > 0
    return jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, inv_z2, 1.0)), 1.0)


# Motion recovery is written on scalars: 3-vectors are tuples of three scalars and a rotation a tuple of
# three such rows. Applied to the frames' (F,) arrays (and vmapped over scenes), every scalar is one
# contiguous array, so each operation is a fully vectorized element-wise pass; with (..., 3)- and
# (..., 3, 3)-shaped intermediates (and LAPACK 4 x 4 solves) the same algebra ran about 10x slower on XLA:CPU.


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _axpy(alpha, a, b):
    """``alpha a + b`` for 3-vectors."""
    return tuple(alpha * ai + bi for ai, bi in zip(a, b, strict=True))


def _scale(alpha, a):
    return tuple(alpha * ai for ai in a)


def _cross_rows_solve(g1, g2, g3, h):
    """``G^{-1} h`` for ``G = [g1; g2; g3]`` by the adjugate; zero (finite) when G is singular."""
    c23, c31, c12 = _cross(g2, g3), _cross(g3, g1), _cross(g1, g2)
    det = _dot(g1, c23)
    num = _axpy(h[0], c23, _axpy(h[1], c31, _scale(h[2], c12)))
    return tuple(safe_div(c, det, tol=jnp.finfo(jnp.result_type(det)).tiny) for c in num)


def _spd_solve(N, g):
    """``N^{-1} g`` for a small SPD ``N`` (nested lists of scalars) by an unrolled Cholesky.

    Pivots are floored at the smallest normal number (N is regularized by the caller, so this only
    guards against rounding).
    """
    n = len(g)
    tiny = jnp.finfo(jnp.result_type(g[0])).tiny
    L: list[list[Any]] = [[None] * n for _ in range(n)]  # scalars, each set before it is read
    for c in range(n):
        d = N[c][c]
        for k in range(c):
            d = d - L[c][k] * L[c][k]
        L[c][c] = jnp.sqrt(jnp.maximum(d, tiny))
        for r in range(c + 1, n):
            off = N[r][c]
            for k in range(c):
                off = off - L[r][k] * L[c][k]
            L[r][c] = off / L[c][c]
    y = []
    for r in range(n):
        acc = g[r]
        for k in range(r):
            acc = acc - L[r][k] * y[k]
        y.append(acc / L[r][r])
    x: list[Any] = [None] * n
    for r in reversed(range(n)):
        acc = y[r]
        for k in range(r + 1, n):
            acc = acc - L[k][r] * x[k]
        x[r] = acc / L[r][r]
    return x


def _rotate(w, v):
    """``cay(w) v`` for the Cayley rotation ``cay(w) = (I - [w/2]_x)^{-1} (I + [w/2]_x)``.

    ``cay(w) = I + 2 / (1 + |a|^2) ([a]_x + [a]_x^2)`` with ``a = w / 2``: an exact rotation for every w,
    equal to ``exp([w]_x)`` to second order, and rational (no trigonometric functions, no branch at
    zero), so a Gauss-Newton step in it has the same fixed points as one in the exponential map.
    """
    a = _scale(0.5, w)
    c = 2.0 / (1.0 + _dot(a, a))
    av = _cross(a, v)
    return _axpy(c, _axpy(1.0, _cross(a, av), av), v)


def _gauss_newton_step(R, z, m, n, x, y):
    """One Gauss-Newton step of the fit of eq. (33) in a left rotation increment and z (closed form).

    Residual ``r = [i - z m - x k; j - z n - y k]`` (6,) with ``R = (i, j, k)``; the increment
    ``R <- cay(w) R`` (Cayley, :func:`_rotate`) has ``d i = w x i`` at w = 0, etc., so the Jacobian
    columns are written out:
    ``d/dw_1 = [-x j; -k - y j]``, ``d/dw_2 = [k + x i; y i]``, ``d/dw_3 = [-j; i]``, ``d/dz = [-m; -n]``.
    """
    i, j, k = R
    r1 = _axpy(-x, k, _axpy(-z, m, i))
    r2 = _axpy(-y, k, _axpy(-z, n, j))
    cols = [
        (_scale(-x, j), _axpy(-y, j, _scale(-1.0, k))),
        (_axpy(x, i, k), _scale(y, i)),
        (_scale(-1.0, j), i),
        (_scale(-1.0, m), _scale(-1.0, n)),
    ]
    # the normal matrix J^T J (symmetric: the upper triangle mirrored)
    N: list[list[Any]] = [[None] * 4 for _ in range(4)]
    for a in range(4):
        for b in range(a, 4):
            N[a][b] = N[b][a] = _dot(cols[a][0], cols[b][0]) + _dot(cols[a][1], cols[b][1])
    g = [-(_dot(ta, r1) + _dot(ba, r2)) for (ta, ba) in cols]
    mu = 1e-12 * (N[0][0] + N[1][1] + N[2][2] + N[3][3] + 1.0)
    for a in range(4):
        N[a][a] = N[a][a] + mu
    delta = _spd_solve(N, g)
    w = (delta[0], delta[1], delta[2])
    # cay(w) R rotates every column of R by cay(w).
    cols_R = [_rotate(w, (i[c], j[c], k[c])) for c in range(3)]
    R = tuple(tuple(cols_R[c][r] for c in range(3)) for r in range(3))
    return R, z + delta[3]


def _frames(m0, m1, m2, n0, n1, n2, x, y, z0):
    """Motion recovery of every frame: eqs. (35)-(39), closest orthonormals, the fit to (33).

    Each argument is ``(F,)``, one scalar per frame (the scalar code is element-wise); returns the
    rotations ``(F, 3, 3)``. The Gauss-Newton loop runs on the whole ``(F,)`` arrays, outside any vmap (a
    loop under ``vmap`` is traced again by its batching rule).
    """
    m, n = (m0, m1, m2), (n0, n1, n2)
    dtype = jnp.result_type(m0)
    nm, nn = jnp.sqrt(_dot(m, m)), jnp.sqrt(_dot(n, n))
    tiny = jnp.finfo(dtype).tiny
    nm = jnp.where(nm > tiny, nm, 1.0)
    nn = jnp.where(nn > tiny, nn, 1.0)
    mt = _scale(jnp.sqrt(1.0 + x * x) / nm, m)  # eq. (37)
    nt = _scale(jnp.sqrt(1.0 + y * y) / nn, n)
    H = (jnp.ones((), dtype), -x, -y)  # eq. (36)
    k = _cross_rows_solve(_cross(mt, nt), mt, nt, H)  # eq. (38)
    # eq. (39) + the closest orthonormals (once per frame, so the shared (3,)-vector version is cheap here)
    i, j = jax.vmap(nearest_orthonormal_pair)(jnp.stack(_cross(nt, k), -1), jnp.stack(_cross(k, mt), -1))
    i, j = (i[:, 0], i[:, 1], i[:, 2]), (j[:, 0], j[:, 1], j[:, 2])
    R0 = (i, j, _cross(i, j))

    def step(_, carry):
        R, z = carry
        return _gauss_newton_step(R, z, m, n, x, y)

    R, _ = jax.lax.fori_loop(0, GAUSS_NEWTON_STEPS, step, (R0, z0))
    return jnp.stack([jnp.stack(row, -1) for row in R], -2)


def recover_motion(
    M: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]
) -> tuple[Float[Array, "F 3 3"], Float[Array, " F"]]:
    """Section 4.4's motion recovery for every frame (element-wise over the frames).

    k_f from ``G_f k_f = H_f`` (35)-(38), i_f, j_f from (39), the closest orthonormal pair, then a
    fixed-step Gauss-Newton fit of the orthonormal i_f, j_f and z_f to eq. (33).

    Returns:
        ``(rotations (F, 3, 3), depths (F,))``; the depths come from eq. (29) as in the paper.
    """
    F = M.shape[0] // 2
    x, y = _split(T)
    z = depths(M, T)
    m, n = M[:F], M[F:]
    R = _frames(m[:, 0], m[:, 1], m[:, 2], n[:, 0], n[:, 1], n[:, 2], x, y, z)
    return R, z
