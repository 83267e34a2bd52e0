"""Preconditioned conjugate gradients on the reduced camera system, products applied implicitly."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._blockops import add_diag, apply, apply_t, bmv, camera_gram, chol_inv, mat_mul, outer, seg
from ._layout import Layout
from ._linearize import Blocks, Normal


def _cg(matvec, precond, b, eta, max_iter):
    """Preconditioned CG from 0 on a pair of arrays ``(xc, xs)``, stopped as Ceres stops it in LM.

    Ceres' Levenberg-Marquardt strategy solves the step inexactly with the quadratic-model test of Nash
    and Sofer (1990) alone (its residual test disabled): with ``Q(x) = x^T A x - 2 b^T x = -x^T (b + r)``,
    CG stops after iteration ``i`` when ``i (Q(x_i) - Q(x_{i-1})) / Q(x_i) < eta``, or when the residual
    is exactly 0, or after ``max_iter`` iterations.
    """

    def dot(a, c):
        return jnp.sum(a[0] * c[0]) + jnp.sum(a[1] * c[1])

    def axpy(al, x, y):
        return (y[0] + al * x[0], y[1] + al * x[1])

    z0 = precond(b)

    def cond(c):
        k, _, r, _, _, _, _, done = c
        return (k < max_iter) & ~done & (dot(r, r) > 0)

    def body(c):
        k, x, r, z, p, rz, q0, _ = c
        Ap = matvec(p)
        pAp = dot(p, Ap)
        alpha = jnp.where(pAp > 0, rz / jnp.where(pAp > 0, pAp, 1.0), 0.0)
        x = axpy(alpha, p, x)
        r = axpy(-alpha, Ap, r)
        z = precond(r)
        rz_new = dot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = (z[0] + beta * p[0], z[1] + beta * p[1])
        q1 = -dot(x, axpy(1.0, b, r))
        zeta = (k + 1) * (q1 - q0) / jnp.where(q1 != 0, q1, 1.0)
        done = (q1 == 0) | (zeta < eta) | (pAp <= 0)
        return k + 1, x, r, z, p, rz_new, q1, done

    zeros = (jnp.zeros_like(b[0]), jnp.zeros_like(b[1]))
    q = jnp.zeros((), b[0].dtype)
    init = (jnp.array(0), zeros, b, z0, z0, dot(b, z0), q, jnp.array(False))
    k, x, *_ = jax.lax.while_loop(cond, body, init)
    return x, k


def schur_diagonal(b: Blocks, ne: Normal, lay: Layout, mu, dcd, Binv):
    """``(C, dc, dc)`` the diagonal camera blocks of the damped reduced system, in the problem's dtype.

    ``U_c + mu diag(dcd_c) - sum_{i in c} Jc_i^T M_i Jc_i`` with ``M_i = Jp_i V_p^-1 Jp_i^T`` (2 x 2): the
    same as ``sum W_i V^-1 W_i^T``, as one camera Gram product over two rows per observation instead of
    three. Ceres' SCHUR_JACOBI preconditioner and the explicit system's diagonal.
    """
    M = mat_mul(mat_mul(b.Jp, Binv[lay.pt]), jnp.swapaxes(b.Jp, 1, 2))
    return add_diag(ne.U, mu * dcd) - camera_gram(b.Jc, mat_mul(M, b.Jc), lay)


def pcg_solve(
    b: Blocks, ne: Normal, lay: Layout, mu, diag, Binv, rhs_c, rhs_s, cg_rtol, cg_max_iter, precision=None
):
    """PCG on the reduced system with implicit products and block-Jacobi (SCHUR_JACOBI).

    ``cg_rtol`` is Ceres' ``eta`` in the quadratic-model stopping test of :func:`_cg`. ``precision``: a
    dtype (e.g. ``"float32"``) for the point-elimination part ``W V^-1 W^T x`` of each product (the
    per-observation work, memory-bound on CPU); the camera blocks ``A x``, the CG recurrences, the
    preconditioner and the step stay in the input dtype. ``None``: all in the input dtype.

    Returns ``((xc, xs), iterations)``.
    """
    C, P = lay.num_cameras, lay.num_points
    dcd, _, dsd = diag
    ns = ne.Uss.shape[0]
    A = add_diag(ne.U, mu * dcd)
    Ass = add_diag(ne.Uss, mu * dsd)
    # block-Jacobi: the diagonal camera blocks of S (Ceres' SCHUR_JACOBI) and the shared block
    D = schur_diagonal(b, ne, lay, mu, dcd, Binv)
    Dinv = chol_inv(D)
    if ns:
        Wsp = seg(outer(b.Js, b.Jp), lay.pt, P, True)
        WB = jnp.sum(Wsp[:, :, :, None] * Binv[:, None, :, :], axis=2)
        Sss = Ass - jnp.sum(WB[:, :, None, :] * Wsp[:, None, :, :], axis=(0, -1))
        Ssinv = chol_inv(Sss[None])[0]
    else:
        Ssinv = jnp.zeros((0, 0), A.dtype)

    dt = A.dtype if precision is None else jnp.dtype(precision)
    Jc, Jp, Js, Bi = (v.astype(dt) for v in (b.Jc, b.Jp, b.Js, Binv))

    def matvec(x):
        xc, xs = x
        xl, sl = xc.astype(dt), xs.astype(dt)
        e = apply(Jc, xl[lay.cam]) + apply(Js, jnp.broadcast_to(sl, (Js.shape[0], ns)))
        h = seg(apply_t(Jp, e), lay.pt, P, True)
        fo = apply(Jp, bmv(Bi, h)[lay.pt])
        red_c = seg(apply_t(Jc, fo), lay.cam, C).astype(xc.dtype)
        red_s = jnp.sum(apply_t(Js, fo), axis=0).astype(xs.dtype)
        oc = bmv(A, xc) + bmv(ne.Ucs, jnp.broadcast_to(xs, (C, ns))) - red_c
        os_ = jnp.sum(jnp.sum(ne.Ucs * xc[:, :, None], axis=1), axis=0) + Ass @ xs - red_s
        return oc, os_

    def precond(x):
        return bmv(Dinv, x[0]), Ssinv @ x[1]

    return _cg(matvec, precond, (rhs_c, rhs_s), cg_rtol, cg_max_iter)
