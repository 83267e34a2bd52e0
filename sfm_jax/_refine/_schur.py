"""Normal equations of the bundle structure and their solution by the Schur complement.

The Gauss-Newton matrix of eq. (43) with parameters ordered cameras (6 per frame) then points (3 per point)
is ``[[U, W], [W^T, V]]`` with ``U`` block diagonal ``(F, 6, 6)``, ``V`` block diagonal ``(P, 3, 3)`` and
``W`` made of the ``(6, 3)`` blocks ``W_fp = Jc_fp^T Jp_fp``. Eliminating the points leaves the reduced
camera system ``S dc = b`` with ``S = U - W V^{-1} W^T`` (dense ``6F x 6F`` when every point is seen in every
frame), solved either

* by Cholesky after forming ``S`` (``"cholesky"``: small F), or
* by preconditioned conjugate gradients with ``S`` applied implicitly, straight from the per-observation
  Jacobian blocks (``W`` is never stored), and the block-Jacobi preconditioner made of ``S``'s own
  ``6 x 6`` diagonal blocks (``"pcg"``: large F).

The point increments follow by back-substitution, ``dp = V^{-1} (-g_p - W^T dc)``.

Products are written component-wise over ``(F, P)`` arrays (sums of products, reductions along one axis)
rather than as ``einsum``: on XLA:CPU these fuse into single passes over the Jacobians and run 2-4x faster
than the equivalent ``dot_general`` with its transposes.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


class Blocks(eqx.Module):
    """The per-observation Jacobian blocks, Gauss-Newton blocks and gradient at one linearisation point."""

    J: jax.Array
    """``(2, 9, F, P)`` d(ru, rv) / d(camera parameters: rotation increment (3), then (x_f, y_f, z_f);
    then point coordinates s_p)."""
    U: jax.Array
    """``(F, 6, 6)`` camera blocks ``sum_p Jc^T Jc``."""
    V: jax.Array
    """``(P, 3, 3)`` point blocks ``sum_f Jp^T Jp``."""
    gc: jax.Array
    """``(F, 6)`` camera gradient ``sum_p Jc^T r``."""
    gp: jax.Array
    """``(P, 3)`` point gradient ``sum_f Jp^T r``."""

    @property
    def Jc(self):
        """``(2, 6, F, P)`` camera part of :attr:`J`."""
        return self.J[:, :6]

    @property
    def Jp(self):
        """``(2, 3, F, P)`` point part of :attr:`J`."""
        return self.J[:, 6:]


def _sym(entries, n, batch):
    """Assemble symmetric ``(batch, n, n)`` matrices from a dict of upper-triangle entries."""
    rows = [jnp.stack([entries[(min(a, b), max(a, b))] for b in range(n)], axis=-1) for a in range(n)]
    out = jnp.stack(rows, axis=-2)
    assert out.shape == (batch, n, n)
    return out


def blocks_from_jacobians(r, J) -> Blocks:
    """Assemble :class:`Blocks` from residuals ``(2, F, P)`` and Jacobians ``(2, 9, F, P)``."""
    Jc, Jp = J[:, :6], J[:, 6:]
    # V, gp: reductions over frames written out (5-7x faster than the einsums' transposes on XLA:CPU);
    # U and gc as einsums (reductions along the contiguous point axis: fast either way, cheaper to compile).
    U = jnp.einsum("cafp,cbfp->fab", Jc, Jc)
    V = _sym(
        {
            (a, b): jnp.sum(Jp[0, a] * Jp[0, b] + Jp[1, a] * Jp[1, b], axis=0)
            for a in range(3)
            for b in range(a, 3)
        },
        3,
        r.shape[2],
    )
    gc = jnp.einsum("cafp,cfp->fa", Jc, r)
    gp = jnp.stack([jnp.sum(Jp[0, a] * r[0] + Jp[1, a] * r[1], axis=0) for a in range(3)], axis=-1)
    return Blocks(J, U, V, gc, gp)


def damping_diagonals(blocks: Blocks, lo=1e-6, hi=1e32):
    """Ceres' scaling: the diagonals of ``U`` and ``V`` clamped to ``[lo, hi]``."""
    dc = jnp.clip(jnp.diagonal(blocks.U, axis1=1, axis2=2), lo, hi)
    dp = jnp.clip(jnp.diagonal(blocks.V, axis1=1, axis2=2), lo, hi)
    return dc, dp


def inv_sym3(B):
    """Inverse of symmetric ``(..., 3, 3)`` matrices by the adjugate, written component-wise."""
    a, b, c = B[..., 0, 0], B[..., 0, 1], B[..., 0, 2]
    d, e = B[..., 1, 1], B[..., 1, 2]
    f = B[..., 2, 2]
    A00 = d * f - e * e
    A01 = c * e - b * f
    A02 = b * e - c * d
    A11 = a * f - c * c
    A12 = b * c - a * e
    A22 = a * d - b * b
    det = a * A00 + b * A01 + c * A02
    r = 1.0 / det
    row0 = jnp.stack([A00, A01, A02], axis=-1)
    row1 = jnp.stack([A01, A11, A12], axis=-1)
    row2 = jnp.stack([A02, A12, A22], axis=-1)
    return jnp.stack([row0, row1, row2], axis=-2) * r[..., None, None]


def camera_response(Jc, x):
    """``Jc_fp x_f`` for every observation: ``(2, F, P)``."""
    return jnp.stack([sum(Jc[c, k] * x[:, k][:, None] for k in range(6)) for c in range(2)])


def point_response(Jp, y):
    """``Jp_fp y_p`` for every observation: ``(2, F, P)``."""
    return jnp.stack([sum(Jp[c, j] * y[:, j][None, :] for j in range(3)) for c in range(2)])


def wt_x(blocks: Blocks, x):
    """``sum_f W_fp^T x_f = sum_f Jp^T (Jc x_f)``: ``(P, 3)``."""
    a = camera_response(blocks.Jc, x)
    Jp = blocks.Jp
    return jnp.stack([jnp.sum(Jp[0, j] * a[0] + Jp[1, j] * a[1], axis=0) for j in range(3)], axis=-1)


def w_y(blocks: Blocks, y):
    """``sum_p W_fp y_p = sum_p Jc^T (Jp y_p)``: ``(F, 6)``."""
    d = point_response(blocks.Jp, y)
    Jc = blocks.Jc
    return jnp.einsum("kfp,fp->fk", Jc[0], d[0]) + jnp.einsum("kfp,fp->fk", Jc[1], d[1])


def _bmv(A, x):
    return jnp.einsum("nab,nb->na", A, x)


def _cg(matvec, precond, b, x0, rtol, max_iter):
    """Preconditioned conjugate gradients on ``(F, 6)`` arrays, stopping at ``|r| <= rtol |b|``."""
    bnorm2 = jnp.sum(b * b)
    r0 = b - matvec(x0)
    z0 = precond(r0)
    rz0 = jnp.sum(r0 * z0)
    tol2 = (rtol * rtol) * bnorm2

    def cond(c):
        k, _, r, _, _, _ = c
        return (k < max_iter) & (jnp.sum(r * r) > tol2)

    def body(c):
        k, x, r, z, p, rz = c
        Ap = matvec(p)
        pAp = jnp.sum(p * Ap)
        alpha = jnp.where(pAp > 0, rz / jnp.where(pAp > 0, pAp, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * Ap
        z = precond(r)
        rz_new = jnp.sum(r * z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = z + beta * p
        return k + 1, x, r, z, p, rz_new

    k, x, *_ = jax.lax.while_loop(cond, body, (jnp.array(0), x0, r0, z0, z0, rz0))
    return x, k


def _form_w(blocks: Blocks):
    """The ``(F, P, 6, 3)`` blocks ``W_fp`` (only for the explicit Schur complement, small F)."""
    return jnp.einsum("cafp,cbfp->fpab", blocks.Jc, blocks.Jp)


def _schur_diagonal(blocks: Blocks, A, Binv):
    """The ``(F, 6, 6)`` diagonal blocks ``A_f - sum_p W_fp Binv_p W_fp^T`` of the reduced system.

    With ``G_fp = Jp_fp Binv_p Jp_fp^T`` (2 x 2 per observation), ``W_fp Binv_p W_fp^T = Jc_fp^T G_fp Jc_fp``.
    """
    Jc, Jp = blocks.Jc, blocks.Jp
    G = {}
    for c in range(2):
        for e in range(c, 2):
            G[(c, e)] = sum(Jp[c, j] * Binv[:, j, l][None, :] * Jp[e, l] for j in range(3) for l in range(3))
    K0 = G[(0, 0)][None] * Jc[0] + G[(0, 1)][None] * Jc[1]
    K1 = G[(0, 1)][None] * Jc[0] + G[(1, 1)][None] * Jc[1]
    return A - (jnp.einsum("afp,bfp->fab", Jc[0], K0) + jnp.einsum("afp,bfp->fab", Jc[1], K1))


def solve_damped(
    blocks: Blocks,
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
        blocks: the Gauss-Newton blocks.
        mu: the Levenberg-Marquardt damping (Ceres' 1 / trust-region radius).
        dc_diag: ``(F, 6)`` camera damping diagonal ``D``.
        dp_diag: ``(P, 3)`` point damping diagonal.
        method: ``"cholesky"`` or ``"pcg"``.
        cg_rtol: relative residual at which conjugate gradients stop (Ceres' ``eta``).
        cg_max_iter: conjugate-gradient iteration limit.
        preconditioner: for ``"pcg"``: ``"schur_jacobi"`` (the 6x6 diagonal blocks of S, an extra pass
            over the Jacobians per step, fewer iterations) or ``"jacobi"`` (the damped camera blocks
            ``U_f + mu D_f``, Ceres' JACOBI for ITERATIVE_SCHUR, free to build).

    Returns:
        ``(dc (F, 6), dp (P, 3), cg_iterations)``.
    """
    F = blocks.U.shape[0]
    A = blocks.U + jax.vmap(jnp.diag)(mu * dc_diag)
    B = blocks.V + jax.vmap(jnp.diag)(mu * dp_diag)
    Binv = inv_sym3(B)
    rhs = -blocks.gc + w_y(blocks, _bmv(Binv, blocks.gp))
    if method == "cholesky":
        W = _form_w(blocks)
        WB = jnp.einsum("fpab,pbc->fpac", W, Binv)
        S = _block_diag(A) - jnp.einsum("fpac,gpdc->fagd", WB, W).reshape(6 * F, 6 * F)
        L = jnp.linalg.cholesky(S)
        dc = jax.scipy.linalg.cho_solve((L, True), rhs.reshape(-1)).reshape(F, 6)
        iters = jnp.array(0)
    elif method == "pcg":
        Pinv = jnp.linalg.inv(_schur_diagonal(blocks, A, Binv) if preconditioner == "schur_jacobi" else A)

        def matvec(x):
            return _bmv(A, x) - w_y(blocks, _bmv(Binv, wt_x(blocks, x)))

        dc, iters = _cg(matvec, lambda r: _bmv(Pinv, r), rhs, jnp.zeros_like(rhs), cg_rtol, cg_max_iter)
    else:  # pragma: no cover - checked by the caller
        raise ValueError(method)
    dp = -_bmv(Binv, blocks.gp + wt_x(blocks, dc))
    return dc, dp, iters


def _block_diag(A):
    """Dense ``(6F, 6F)`` block-diagonal matrix of ``A`` ``(F, 6, 6)``."""
    F = A.shape[0]
    eye = jnp.eye(F, dtype=A.dtype)
    return jnp.einsum("fg,fab->fagb", eye, A).reshape(6 * F, 6 * F)


def quadratic_form(blocks: Blocks, dc, dp):
    """``d^T H d = |J d|^2`` for the undamped Gauss-Newton matrix, in one pass over the Jacobians."""
    a = camera_response(blocks.Jc, dc) + point_response(blocks.Jp, dp)
    return jnp.sum(a * a)
