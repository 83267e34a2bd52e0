"""Normal equations of the bundle structure and their solution by the Schur complement.

The Gauss-Newton matrix of eq. (43) with parameters ordered cameras (6 per frame) then points (3 per point)
is ``[[U, W], [W^T, V]]`` with ``U`` block diagonal ``(F, 6, 6)``, ``V`` block diagonal ``(P, 3, 3)`` and
``W`` made of the ``(6, 3)`` blocks ``W_fp = Jc_fp^T Jp_fp``. Eliminating the points leaves the reduced
camera system ``S dc = b`` with ``S = U - W V^{-1} W^T`` (dense ``6F x 6F`` when every point is seen in every
frame), solved either

* by Cholesky after forming ``S`` (``"cholesky"``: small F), or
* by preconditioned conjugate gradients with ``S`` applied implicitly (two passes over ``W`` per product)
  and the block-Jacobi preconditioner made of ``S``'s own ``6 x 6`` diagonal blocks (``"pcg"``: large F).

The point increments follow by back-substitution, ``dp = V^{-1} (-g_p - W^T dc)``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


class Blocks(eqx.Module):
    """The Gauss-Newton blocks and gradient at one linearisation point."""

    U: jax.Array
    """``(F, 6, 6)`` camera blocks ``sum_p Jc^T Jc``."""
    V: jax.Array
    """``(P, 3, 3)`` point blocks ``sum_f Jp^T Jp``."""
    W: jax.Array
    """``(F, P, 6, 3)`` camera-point blocks ``Jc^T Jp``."""
    gc: jax.Array
    """``(F, 6)`` camera gradient ``sum_p Jc^T r``."""
    gp: jax.Array
    """``(P, 3)`` point gradient ``sum_f Jp^T r``."""


def blocks_from_jacobians(ru, rv, Ju, Jv) -> Blocks:
    """Assemble :class:`Blocks` from residuals ``(F, P)`` and Jacobians ``(9, F, P)``."""
    Jcu, Jcv, Jpu, Jpv = Ju[:6], Jv[:6], Ju[6:], Jv[6:]
    U = jnp.einsum("afp,bfp->fab", Jcu, Jcu) + jnp.einsum("afp,bfp->fab", Jcv, Jcv)
    V = jnp.einsum("afp,bfp->pab", Jpu, Jpu) + jnp.einsum("afp,bfp->pab", Jpv, Jpv)
    W = jnp.einsum("afp,bfp->fpab", Jcu, Jpu) + jnp.einsum("afp,bfp->fpab", Jcv, Jpv)
    gc = jnp.einsum("afp,fp->fa", Jcu, ru) + jnp.einsum("afp,fp->fa", Jcv, rv)
    gp = jnp.einsum("afp,fp->pa", Jpu, ru) + jnp.einsum("afp,fp->pa", Jpv, rv)
    return Blocks(U, V, W, gc, gp)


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


def _wt_x(W, x):
    """``sum_f W_fp^T x_f`` ``(P, 3)``."""
    return jnp.einsum("fpab,fa->pb", W, x)


def _w_y(W, y):
    """``sum_p W_fp y_p`` ``(F, 6)``."""
    return jnp.einsum("fpab,pb->fa", W, y)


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


def solve_damped(blocks: Blocks, mu, dc_diag, dp_diag, method: str, cg_rtol=0.1, cg_max_iter=100):
    """Solve ``(H + mu D) d = -g`` by the Schur complement of the points.

    Args:
        blocks: the Gauss-Newton blocks.
        mu: the Levenberg-Marquardt damping (Ceres' 1 / trust-region radius).
        dc_diag: ``(F, 6)`` camera damping diagonal ``D``.
        dp_diag: ``(P, 3)`` point damping diagonal.
        method: ``"cholesky"`` or ``"pcg"``.
        cg_rtol: relative residual at which conjugate gradients stop (Ceres' ``eta``).
        cg_max_iter: conjugate-gradient iteration limit.

    Returns:
        ``(dc (F, 6), dp (P, 3), cg_iterations)``.
    """
    F = blocks.U.shape[0]
    A = blocks.U + jax.vmap(jnp.diag)(mu * dc_diag)
    B = blocks.V + jax.vmap(jnp.diag)(mu * dp_diag)
    Binv = inv_sym3(B)
    W = blocks.W
    rhs = -blocks.gc + _w_y(W, _bmv(Binv, blocks.gp))
    if method == "cholesky":
        WB = jnp.einsum("fpab,pbc->fpac", W, Binv)
        S = -jnp.einsum("fpac,gpdc->fagd", WB, W).reshape(6 * F, 6 * F)
        S = S + _block_diag(A)
        L = jnp.linalg.cholesky(S)
        dc = jax.scipy.linalg.cho_solve((L, True), rhs.reshape(-1)).reshape(F, 6)
        iters = jnp.array(0)
    elif method == "pcg":
        Sdiag = A - jnp.einsum("fpab,pbc,fpdc->fad", W, Binv, W)
        Pinv = jnp.linalg.inv(Sdiag)

        def matvec(x):
            return _bmv(A, x) - _w_y(W, _bmv(Binv, _wt_x(W, x)))

        dc, iters = _cg(matvec, lambda r: _bmv(Pinv, r), rhs, jnp.zeros_like(rhs), cg_rtol, cg_max_iter)
    else:  # pragma: no cover - checked by the caller
        raise ValueError(method)
    dp = -_bmv(Binv, blocks.gp + _wt_x(W, dc))
    return dc, dp, iters


def _block_diag(A):
    """Dense ``(6F, 6F)`` block-diagonal matrix of ``A`` ``(F, 6, 6)``."""
    F = A.shape[0]
    eye = jnp.eye(F, dtype=A.dtype)
    return jnp.einsum("fg,fab->fagb", eye, A).reshape(6 * F, 6 * F)


def quadratic_form(blocks: Blocks, dc, dp):
    """``d^T H d`` for the undamped Gauss-Newton matrix (``= |J d|^2``)."""
    return (
        jnp.sum(dc * _bmv(blocks.U, dc))
        + 2.0 * jnp.sum(dp * _wt_x(blocks.W, dc))
        + jnp.sum(dp * _bmv(blocks.V, dp))
    )
