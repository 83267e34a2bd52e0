"""The grid system: observations on ``(F, P)`` grids, normal equations and their Schur-complement solution.

:class:`GridSystem` is the linear-system backend of :class:`~sfm_jax.solve.LevenbergMarquardt` for the
perspective problem of :mod:`._grid_problem` (``sj.refine``'s dense layout), with unit focal length and
weights on ``(F, P)`` arrays: time and memory ``O(F P)`` per pass whatever the number of observations.


The Gauss-Newton matrix of eq. (43) with parameters ordered cameras (6 per frame) then points (3 per point)
is ``[[U, W], [W^T, V]]`` with ``U`` block diagonal ``(F, 6, 6)``, ``V`` block diagonal ``(P, 3, 3)`` and
``W`` made of the ``(6, 3)`` blocks ``W_fp = Jc_fp^T Jp_fp``. Eliminating the points leaves the reduced
camera system ``S dc = b`` with ``S = U - W V^{-1} W^T`` (dense ``6F x 6F`` when every point is seen in every
frame), solved either

* by Cholesky after forming ``S`` (``"cholesky"``: small F), or
* by preconditioned conjugate gradients with ``S`` applied implicitly (``W`` is never stored) and a
  block-Jacobi preconditioner (``"pcg"``: large F).

The point increments follow by back-substitution, ``dp = V^{-1} (-g_p - W^T dc)``.

**Factored Jacobian blocks.** Each residual pair depends on its frame and point only through the camera
coordinates ``X_fp = R_f s_p + T_f``, so its Jacobian factors as ``J_fp = A_fp [G_fp | R_f]`` with
``A_fp = d r_fp / d X_fp`` (2 x 3, from three forward-mode products of the per-observation residual,
robust loss included) and the rigid-motion part ``dX/d(delta, T) = G_fp = [-[q_fp]_x | I]``,
``q_fp = R_f s_p`` (rotation increments ``R <- (I + [delta]_x) R``), ``dX/ds_p = R_f``. Every product of
the normal equations then goes through the 3 x 3 symmetric ``N_fp = A_fp^T A_fp`` and the 3-vector
``g_fp = A_fp^T r_fp``: the linearisation stores 6 numbers per observation (not the 18 of ``J``), and
``G_fp = sum_a qt_a G[a]`` is affine in ``qt = (1, q)`` which is linear in ``(1, s_p)``, so the sums over
points are small matrix products with the point "features" ``(1, s, s s^T)`` followed by per-frame
algebra, and the sums over frames are matrix products with per-frame coefficients. The passes over the
``(F, P)`` arrays are few and read little memory, which is what bounds this computation on a CPU.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _grid_problem as pb
from ._blockops import inv_sym3
from ._cg import conjugate_gradients
from ._levenberg_marquardt import AbstractSystem, max_abs

SYM3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
"""Order of the 6 stored entries of a symmetric 3 x 3 matrix."""
_SYM4 = [(a, b) for a in range(4) for b in range(a, 4)]


def _generators():
    """``G`` ``(4, 3, 6)``: ``dX/d(delta, T) = sum_a qt_a G[a]`` with ``qt = (1, q)``."""
    G = np.zeros((4, 3, 6))
    G[0, :, 3:] = np.eye(3)
    for a in range(3):
        e = np.zeros(3)
        e[a] = 1.0
        # -[e_a]_x
        G[1 + a, :, :3] = -np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    return G


_G = _generators()


class Linearization(eqx.Module):
    """The Gauss-Newton blocks at one linearisation point, in factored form (see the module docstring)."""

    N: jax.Array
    """``(6, F, P)`` the entries :data:`SYM3` of ``N_fp = A_fp^T A_fp`` (0 for missing observations)."""
    R: jax.Array
    """``(F, 3, 3)`` rotations at the linearisation point."""
    S: jax.Array
    """``(P, 3)`` points at the linearisation point."""
    U: jax.Array
    """``(F, 6, 6)`` camera blocks ``sum_p Jc^T Jc``."""
    V: jax.Array
    """``(P, 3, 3)`` point blocks ``sum_f Jp^T Jp``."""
    gc: jax.Array
    """``(F, 6)`` camera gradient ``sum_p Jc^T r``."""
    gp: jax.Array
    """``(P, 3)`` point gradient ``sum_f Jp^T r``."""


def _sym_full(entries):
    """``(..., 3, 3)`` from the 6 entries :data:`SYM3` along the first axis of ``entries``."""
    idx = {k: i for i, k in enumerate(SYM3)}
    rows = [jnp.stack([entries[idx[(min(a, b), max(a, b))]] for b in range(3)], axis=-1) for a in range(3)]
    return jnp.stack(rows, axis=-2)


def _t4(R):
    """``(F, 4, 4)`` ``[[1, 0], [0, R_f]]``: ``qt = (1, R_f s) = T4_f (1, s)``."""
    F = R.shape[0]
    top = jnp.zeros((F, 1, 4), R.dtype).at[:, 0, 0].set(1.0)
    bottom = jnp.concatenate([jnp.zeros((F, 3, 1), R.dtype), R], axis=2)
    return jnp.concatenate([top, bottom], axis=1)


def _features(S, degree):
    """``(P, K)`` point features: ``(1, s)`` (degree 1) or ``(1, s, s_a s_b)`` (degree 2, K = 10)."""
    one = jnp.ones_like(S[:, :1])
    st = jnp.concatenate([one, S], axis=1)
    if degree == 1:
        return st
    return jnp.stack([st[:, a] * st[:, b] for a, b in _SYM4], axis=1)


def _camera_sums(M, R, S):
    """``sum_p G_fp^T M_fp G_fp`` ``(F, 6, 6)`` for symmetric ``M`` ``(6, F, P)`` (entries :data:`SYM3`)."""
    F, P = M.shape[1:]
    mom = jnp.dot(M.reshape(6 * F, P), _features(S, 2)).reshape(6, F, 10)  # sum_p st_mu st_nu M_ij
    mom = _sym_full(mom)  # (F, 10, 3, 3)
    idx = {k: i for i, k in enumerate(_SYM4)}
    full = jnp.stack(
        [jnp.stack([mom[:, idx[(min(a, b), max(a, b))]] for b in range(4)], axis=1) for a in range(4)], axis=1
    )  # (F, 4, 4, 3, 3) over (mu, nu)
    T4 = _t4(R)
    Mq = jnp.einsum("fam,fbn,fmnij->fabij", T4, T4, full)  # sum_p qt_a qt_b M_ij
    G = jnp.asarray(_G, M.dtype)
    return jnp.einsum("aix,fabij,bjy->fxy", G, Mq, G)


def linearize(R, T, S, prob: pb.Problem) -> Linearization:
    """:class:`Linearization` at ``(R, T, S)``: one pass over the observations, then matrix products."""
    F, P = prob.u.shape
    X = pb.camera_coords(R, T, S)

    def res(X, Y, Z):
        ru, rv, _ = pb.residuals_from_camera(X, Y, Z, prob)
        return ru, rv

    one, zero = jnp.ones_like(X[0]), jnp.zeros_like(X[0])
    r, A = [], []
    for k in range(3):
        tangent = tuple(one if j == k else zero for j in range(3))
        r, a = jax.jvp(res, tuple(X), tangent)
        A.append(a)  # A[k] = (d ru / d X_k, d rv / d X_k)
    ru, rv = r
    N = jnp.stack([A[i][0] * A[j][0] + A[i][1] * A[j][1] for i, j in SYM3])
    g = jnp.stack([A[i][0] * ru + A[i][1] * rv for i in range(3)])
    U = _camera_sums(N, R, S)
    # gc: sum_p G_fp^T g_fp, G affine in qt = T4 (1, s)
    mg = jnp.dot(g.reshape(3 * F, P), _features(S, 1)).reshape(3, F, 4)
    mgq = jnp.einsum("fam,ifm->fai", _t4(R), mg)
    gc = jnp.einsum("aix,fai->fx", jnp.asarray(_G, S.dtype), mgq)
    # V_p = sum_f R_f^T N_fp R_f, gp = sum_f R_f^T g_fp: per-frame coefficients times the (F, P) arrays
    coef = []
    for k, l in SYM3:
        row = []
        for i, j in SYM3:
            c = R[:, i, k] * R[:, j, l]
            if i != j:
                c = c + R[:, j, k] * R[:, i, l]
            row.append(c)
        coef.append(jnp.stack(row))
    coef = jnp.stack(coef).reshape(6, 6 * F)
    V = _sym_full(jnp.dot(coef, N.reshape(6 * F, P)))  # (P, 3, 3)
    gp = jnp.dot(jnp.transpose(R, (2, 1, 0)).reshape(3, 3 * F), g.reshape(3 * F, P)).T
    return Linearization(N=N, R=R, S=S, U=U, V=V, gc=gc, gp=gp)


def _Nfull(lin: Linearization):
    """The ``(F, P)`` entries of ``N_fp`` as a nested 3 x 3 list (shared symmetric entries)."""
    n = {k: lin.N[i] for i, k in enumerate(SYM3)}
    return [[n[(min(a, b), max(a, b))] for b in range(3)] for a in range(3)]


def _matvec3(M, v):
    """``M v`` per observation for a nested 3 x 3 list ``M`` and a 3-list ``v`` of ``(F, P)`` arrays."""
    return [M[i][0] * v[0] + M[i][1] * v[1] + M[i][2] * v[2] for i in range(3)]


def _camera_velocity(R, S, x):
    """``G_fp x_f`` ``(3 x (F, P))``: the change of camera coordinates under camera increments ``x``."""
    c = jnp.einsum("aix,fx->fai", jnp.asarray(_G, x.dtype), x)  # (F, 4, 3): G[a] x_f
    d = jnp.einsum("fam,fai->fmi", _t4(R), c)  # (F, 4, 3): coefficients of (1, s)
    return [
        d[:, 0, i][:, None]
        + d[:, 1, i][:, None] * S[None, :, 0]
        + d[:, 2, i][:, None] * S[None, :, 1]
        + d[:, 3, i][:, None] * S[None, :, 2]
        for i in range(3)
    ]


def _point_velocity(R, y):
    """``R_f y_p`` ``(3 x (F, P))``."""
    return [sum(R[:, i, k][:, None] * y[None, :, k] for k in range(3)) for i in range(3)]


def wt_x(lin: Linearization, x):
    """``sum_f W_fp^T x_f = sum_f R_f^T N_fp G_fp x_f``: ``(P, 3)``."""
    F, P = lin.N.shape[1:]
    h = jnp.stack(_matvec3(_Nfull(lin), _camera_velocity(lin.R, lin.S, x)))  # (3, F, P)
    return jnp.dot(jnp.transpose(lin.R, (2, 1, 0)).reshape(3, 3 * F), h.reshape(3 * F, P)).T


def _camera_reduce(h, R, S):
    """``sum_p G_fp^T h_fp`` ``(F, 6)`` for ``h`` ``(3, F, P)``."""
    F, P = h.shape[1:]
    m = jnp.dot(h.reshape(3 * F, P), _features(S, 1)).reshape(3, F, 4)
    mq = jnp.einsum("fam,ifm->fai", _t4(R), m)
    return jnp.einsum("aix,fai->fx", jnp.asarray(_G, h.dtype), mq)


def w_y(lin: Linearization, y):
    """``sum_p W_fp y_p = sum_p G_fp^T N_fp R_f y_p``: ``(F, 6)``."""
    h = jnp.stack(_matvec3(_Nfull(lin), _point_velocity(lin.R, y)))
    return _camera_reduce(h, lin.R, lin.S)


def quadratic_form(lin: Linearization, dc, dp):
    """``d^T H d = sum_fp |J_fp d|^2`` for the undamped Gauss-Newton matrix, in one pass."""
    v = [a + b for a, b in zip(_camera_velocity(lin.R, lin.S, dc), _point_velocity(lin.R, dp), strict=True)]
    Nv = _matvec3(_Nfull(lin), v)
    return jnp.sum(v[0] * Nv[0] + v[1] * Nv[1] + v[2] * Nv[2])


def damping_diagonals(lin: Linearization, lo=1e-6, hi=1e32):
    """Ceres' scaling: the diagonals of ``U`` and ``V`` clamped to ``[lo, hi]``."""
    dc = jnp.clip(jnp.diagonal(lin.U, axis1=1, axis2=2), lo, hi)
    dp = jnp.clip(jnp.diagonal(lin.V, axis1=1, axis2=2), lo, hi)
    return dc, dp


def _inv_spd(A):
    """Inverses of symmetric positive definite ``(n, k, k)`` blocks by Cholesky (compiles faster than LU)."""
    L = jnp.linalg.cholesky(A)
    eye = jnp.broadcast_to(jnp.eye(A.shape[-1], dtype=A.dtype), A.shape)
    return jax.scipy.linalg.cho_solve((L, True), eye)


def _bmv(A, x):
    return jnp.einsum("nab,nb->na", A, x)


def _schur_diagonal(lin: Linearization, A, Binv):
    """The ``(F, 6, 6)`` diagonal blocks ``A_f - sum_p W_fp Binv_p W_fp^T`` of the reduced system.

    ``W_fp Binv_p W_fp^T = G_fp^T (N R_f Binv_p R_f^T N) G_fp``: the camera sums of a symmetric 3 x 3 per
    observation, like ``U``.
    """
    R = lin.R
    # C = R_f Binv_p R_f^T per observation, then M = N C N
    RB = [
        [sum(R[:, i, k][:, None] * Binv[None, :, k, l] for k in range(3)) for l in range(3)] for i in range(3)
    ]
    C = [[sum(RB[i][l] * R[:, j, l][:, None] for l in range(3)) for j in range(3)] for i in range(3)]
    Nf = _Nfull(lin)
    NC = [[sum(Nf[i][k] * C[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    M = jnp.stack([sum(NC[i][k] * Nf[k][j] for k in range(3)) for i, j in SYM3])
    return A - _camera_sums(M, R, lin.S)


def _form_w(lin: Linearization):
    """The ``(F, P, 6, 3)`` blocks ``W_fp = G_fp^T N_fp R_f`` (only for the explicit Schur complement)."""
    st = _features(lin.S, 1)  # (P, 4)
    qt = jnp.einsum("fam,pm->fpa", _t4(lin.R), st)
    Gfp = jnp.einsum("fpa,aix->fpix", qt, jnp.asarray(_G, st.dtype))
    NR = jnp.einsum("fpij,fjl->fpil", _sym_full(lin.N), lin.R)
    return jnp.einsum("fpix,fpil->fpxl", Gfp, NR)


def solve_damped(
    lin: Linearization,
    mu,
    dc_diag,
    dp_diag,
    method: str,
    cg_rtol=0.1,
    cg_max_iter=100,
    preconditioner="schur_jacobi",
):
    """Solve ``(H + mu D) d = -g`` by the Schur complement of the points.

    Args:
        lin: the Gauss-Newton blocks.
        mu: the Levenberg-Marquardt damping (Ceres' 1 / trust-region radius).
        dc_diag: ``(F, 6)`` camera damping diagonal ``D``.
        dp_diag: ``(P, 3)`` point damping diagonal.
        method: ``"cholesky"`` or ``"pcg"``.
        cg_rtol: Ceres' ``eta``, the forcing term of the Nash-Sofer test that stops conjugate gradients.
        cg_max_iter: conjugate-gradient iteration limit.
        preconditioner: for ``"pcg"``: ``"schur_jacobi"`` (the 6x6 diagonal blocks of S, an extra pass
            over the observations per step, fewer iterations) or ``"jacobi"`` (the damped camera blocks
            ``U_f + mu D_f``, Ceres' JACOBI for ITERATIVE_SCHUR, free to build).

    Returns:
        ``(dc (F, 6), dp (P, 3), cg_iterations)``.
    """
    F = lin.U.shape[0]
    A = lin.U + jax.vmap(jnp.diag)(mu * dc_diag)
    B = lin.V + jax.vmap(jnp.diag)(mu * dp_diag)
    Binv = inv_sym3(B)
    rhs = -lin.gc + w_y(lin, _bmv(Binv, lin.gp))
    if method == "cholesky":
        W = _form_w(lin)
        WB = jnp.einsum("fpab,pbc->fpac", W, Binv)
        S = _block_diag(A) - jnp.einsum("fpac,gpdc->fagd", WB, W).reshape(6 * F, 6 * F)
        L = jnp.linalg.cholesky(S)
        dc = jax.scipy.linalg.cho_solve((L, True), rhs.reshape(-1)).reshape(F, 6)
        iters = jnp.array(0)
    elif method == "pcg":
        Pinv = _inv_spd(_schur_diagonal(lin, A, Binv) if preconditioner == "schur_jacobi" else A)

        def matvec(x):
            return _bmv(A, x) - w_y(lin, _bmv(Binv, wt_x(lin, x)))

        dc, iters = conjugate_gradients(matvec, lambda r: _bmv(Pinv, r), rhs, cg_rtol, cg_max_iter)
    else:  # pragma: no cover - checked by the caller
        raise ValueError(method)
    dp = -_bmv(Binv, lin.gp + wt_x(lin, dc))
    return dc, dp, iters


def _block_diag(A):
    """Dense ``(6F, 6F)`` block-diagonal matrix of ``A`` ``(F, 6, 6)``."""
    F = A.shape[0]
    eye = jnp.eye(F, dtype=A.dtype)
    return jnp.einsum("fg,fab->fagb", eye, A).reshape(6 * F, 6 * F)


class GridSystem(AbstractSystem):
    """The grid backend (see the module docstring); ``args`` is a :class:`~._grid_problem.Problem`.

    ``y = (omega, T, S)``, ``x = (R, T, S)``, steps ``(dc (F, 6), dp (P, 3))``.
    """

    linear_solver: str = eqx.field(static=True, default="cholesky")
    """``"cholesky"`` or ``"pcg"``."""
    preconditioner: str = eqx.field(static=True, default="schur_jacobi")
    """PCG's block-Jacobi preconditioner: ``"schur_jacobi"`` or ``"jacobi"``."""
    cg_rtol: float = eqx.field(static=True, default=0.1)
    """Ceres' ``eta`` of the Nash-Sofer test."""
    cg_max_iter: int = eqx.field(static=True, default=100)
    """CG's iteration limit per LM step."""

    def residuals(self, y, args):  # noqa: D102 (AbstractSystem)
        return pb.residuals(y, args)

    def half_cost(self, x, args):  # noqa: D102
        R, T, S = x
        return pb.half_cost(R, T, S, args)

    def linearize(self, x, args, low_precision: bool = True):  # noqa: D102
        del low_precision  # one precision
        R, T, S = x
        lin = linearize(R, T, S, args)
        return lin, damping_diagonals(lin)

    def gradient_max(self, lin):  # noqa: D102
        return max_abs(lin[0].gc, lin[0].gp)

    def solve(self, lin, mu, args):  # noqa: D102
        blocks, (dcd, dpd) = lin
        dc, dp, iters = solve_damped(
            blocks, mu, dcd, dpd, self.linear_solver, self.cg_rtol, self.cg_max_iter, self.preconditioner
        )
        return (dc, dp), iters, ()

    def predicted_decrease(self, lin, step, aux, args):  # noqa: D102
        blocks, dc, dp = lin[0], step[0], step[1]
        gd = jnp.sum(blocks.gc * dc) + jnp.sum(blocks.gp * dp)
        return -gd - 0.5 * quadratic_form(blocks, dc, dp)

    def apply(self, x, step):  # noqa: D102
        (R, T, S), (dc, dp) = x, step
        return pb.apply_step(R, T, S, dc, dp)
