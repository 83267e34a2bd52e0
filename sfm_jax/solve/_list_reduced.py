"""The Schur complement of the point blocks: the reduced camera system, its direct solve, the point steps."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._blockops import (
    add_diag,
    apply,
    apply_t,
    bmv,
    camera_gram,
    chol_inv,
    inv_sym3,
    mat_mul,
    mat_mul_t,
    outer,
    pad_rows,
    seg,
)
from ._cg import conjugate_gradients
from ._list_linearize import Blocks, Normal
from ._observation_layout import Layout

#: ``reduced_matrix`` forms the camera-pair blocks of a bucket in one batched product when the bucket has at
#: most this many observation-pair slots, and in a loop over chunks of about this many beyond: each gathered
#: pair table then holds at most ~1.2 MB in float64. The program's scratch memory, allocated and first
#: touched afresh in every call, then stays below the 32 MiB up to which glibc's malloc reuses freed memory
#: instead of mapping new pages (templeRing 29 MB, problem-49 30 MB; with ``1 << 14``, 32 and 34 MB:
#: problem-49 then took 8k page faults per call). One product per small bucket is faster than small
#: chunks (these paid a transposed copy and a small product per camera pair; benchmarks/bundle.py).
PAIR_CHUNK = 1 << 13


def point_inverse(ne: Normal, mu, dpd):
    """``(P, 3, 3)`` inverses of the damped point blocks ``V_p + mu diag(dpd_p)`` (closed form)."""
    return inv_sym3(add_diag(ne.V, mu * dpd))


def reduced_rhs(b: Blocks, ne: Normal, lay: Layout, Binv):
    """Right-hand side of the reduced system: ``-g_c + W V^-1 g_p`` (cameras) and the shared block's."""
    t = bmv(Binv, ne.gp)
    f = apply(b.Jp, t[lay.pt])
    rhs_c = -ne.gc + seg(apply_t(b.Jc, f), lay.cam, lay.num_cameras)
    rhs_s = -ne.gs + jnp.sum(apply_t(b.Js, f), axis=0)
    return rhs_c, rhs_s


def reduced_matrix(b: Blocks, ne: Normal, lay: Layout, mu, diag, Binv, precision=None):
    """The damped reduced camera system ``S`` ``(C dc + ns, C dc + ns)``, formed explicitly.

    With ``W_i = Jc_i^T Jp_i`` and ``Y_i = W_i V_p^-1`` per observation, the camera-pair block
    ``(c, c')`` of ``W V^-1 W^T`` is ``sum Y_i W_j^T`` over the pairs of observations ``(i, j)`` of a
    common point with ``cam[i] = c``, ``cam[j] = c'``. Diagonal blocks come from :func:`schur_diagonal`
    (camera Gram products per bucket of cameras, ``cam_tabs``); off-diagonal blocks one batched product per
    bucket of the pair tables (``pair_tabs``; chunks of about ``PAIR_CHUNK`` pair slots in larger buckets),
    gathered from ``Y`` and ``W`` materialised first (an optimisation barrier keeps XLA from fusing their
    computation into every gathered pair slot). ``precision``: a dtype (e.g. ``"float32"``) for the
    off-diagonal camera-pair products (their gathers and sums; nothing is added to them, so their rounding
    is relative to their own size); the diagonal blocks, where ``U`` and ``W V^-1 W^T`` cancel, stay in the
    input dtype.
    """
    C, P = lay.num_cameras, lay.num_points
    dcd, _, dsd = diag
    dc_, ns = ne.dU.shape[-1], ne.Uss.shape[0]
    N = b.Jc.shape[0]
    D = schur_diagonal(b, ne, lay, mu, dcd, Binv)
    # the off-diagonal products' factors W_i = Jc_i^T Jp_i and Y_i = W_i V_p^-1, formed in the blocks' dtype
    # and then rounded to ``precision`` (forming them in float32 loses too much of V^-1 for weakly
    # constrained points), materialised once (an optimisation barrier) so that the gathers below read Y and
    # W rather than XLA fusing their computation into every gathered pair slot
    pdt = D.dtype if precision is None else jnp.dtype(precision)
    W = outer(b.Jc, b.Jp)  # (N, dc, 3)
    Y = mat_mul(W, Binv[lay.pt])
    Yt, Wt = jnp.swapaxes(Y, 1, 2), jnp.swapaxes(W, 1, 2)  # (N, 3, dc)
    Yk, Wk = jax.lax.optimization_barrier(
        (pad_rows(Yt.reshape(N, 3 * dc_)).astype(pdt), pad_rows(Wt.reshape(N, 3 * dc_)).astype(pdt))
    )
    parts, blocks = [], []
    for ti, tj, blk in lay.pair_tabs or ():
        Bn, m = ti.shape

        def block(t, m=m):  # camera-pair blocks ``(B, dc, dc)``: sums over their m pair slots of Y_i W_j^T
            a, c = t
            B = a.shape[0]
            ya, wc = Yk[a].reshape(B, 3 * m, dc_), Wk[c].reshape(B, 3 * m, dc_)
            return jax.lax.dot_general(ya, wc, (((1,), (1,)), ((0,), (0,))))

        rows = max(1, PAIR_CHUNK // m)
        if rows >= Bn:  # one batched product (contracting the gathered axis: no transposed copy)
            parts.append(block((ti, tj)))
        else:  # a loop over chunks of about PAIR_CHUNK pair slots: the gathered tables stay small
            full = (Bn // rows) * rows
            chunks = jax.lax.map(block, (ti[:full].reshape(-1, rows, m), tj[:full].reshape(-1, rows, m)))
            parts.append(chunks.reshape(full, dc_, dc_))
            if full < Bn:
                parts.append(block((ti[full:], tj[full:])))
        blocks.append(blk)
    Toff = jnp.zeros((C * C, dc_, dc_), D.dtype)
    if parts:
        Toff = Toff.at[jnp.concatenate(blocks)].set(
            jnp.concatenate(parts).astype(D.dtype), unique_indices=True
        )
    if lay.same_camera_pairs is not None and lay.same_camera_pairs[0].shape[0]:
        si, sj = lay.same_camera_pairs
        Tsame = seg(mat_mul_t(Y[si], W[sj]), lay.cam[si], C)
        D = D - Tsame - jnp.swapaxes(Tsame, 1, 2)
    Toff = Toff.reshape(C, C, dc_, dc_)
    eye = jnp.eye(C, dtype=D.dtype)
    full = eye[:, :, None, None] * D[:, None] - Toff - jnp.transpose(Toff, (1, 0, 3, 2))
    Scc = jnp.transpose(full, (0, 2, 1, 3)).reshape(C * dc_, C * dc_)
    if not ns:
        return Scc
    Ass = add_diag(ne.Uss, mu * dsd)
    Wsp = seg(outer(b.Js, b.Jp), lay.pt, P, True)  # (P, ns, 3)
    Scs = ne.Ucs - seg(mat_mul_t(Y, Wsp[lay.pt]), lay.cam, C)
    WB = jnp.sum(Wsp[:, :, :, None] * Binv[:, None, :, :], axis=2)
    Sss = Ass - jnp.sum(WB[:, :, None, :] * Wsp[:, None, :, :], axis=(0, -1))
    Scs = Scs.reshape(C * dc_, ns)
    return jnp.block([[Scc, Scs], [Scs.T, Sss]])


def dense_solve(Sfull, rhs_c, rhs_s):
    """Cholesky solve of the formed reduced system: ``(xc (C, dc), xs (ns,))``."""
    C, dc_ = rhs_c.shape
    rhs = jnp.concatenate([rhs_c.reshape(-1), rhs_s])
    x = jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(Sfull), True), rhs)
    return x[: C * dc_].reshape(C, dc_), x[C * dc_ :]


def camera_step_residual(b: Blocks, lay: Layout, xc, xs):
    """``(N, 2)`` ``Jc_i xc_c + Js_i xs``: the cameras' and shared block's part of ``J d``."""
    ns = b.Js.shape[-1]
    return apply(b.Jc, xc[lay.cam]) + apply(b.Js, jnp.broadcast_to(xs, (b.Js.shape[0], ns)))


def back_substitute(b: Blocks, ne: Normal, lay: Layout, Binv, e):
    """Point steps ``dp_p = -V_p^-1 (g_p + sum_i Jp_i^T e_i)`` from ``e = camera_step_residual(...)``."""
    return -bmv(Binv, ne.gp + seg(apply_t(b.Jp, e), lay.pt, lay.num_points, True))


def reduced_system(b: Blocks, ne: Normal, lay: Layout, mu, diag):
    """The damped reduced system ``(S, rhs)`` over cameras and shared intrinsics, formed explicitly."""
    Binv = point_inverse(ne, mu, diag[1])
    rhs_c, rhs_s = reduced_rhs(b, ne, lay, Binv)
    return reduced_matrix(b, ne, lay, mu, diag, Binv), jnp.concatenate([rhs_c.reshape(-1), rhs_s])


def solve(
    b: Blocks,
    ne: Normal,
    lay: Layout,
    mu,
    diag,
    method: str,
    cg_rtol=0.1,
    cg_max_iter=100,
    schur_precision=None,
    preconditioner="schur_jacobi",
):
    """Solve ``(H + mu D) d = -g`` by the Schur complement of the points.

    The phases : :func:`point_inverse`,
    :func:`reduced_rhs`, then :func:`reduced_matrix` + :func:`dense_solve` (``"cholesky"``) or
    :func:`pcg_solve` (``"pcg"``), then :func:`back_substitute`. :func:`reduced_system` gives the formed
    reduced system itself (for covariances). ``schur_precision``: the ``precision`` of
    :func:`reduced_matrix` or :func:`pcg_solve`.

    Returns:
        ``(dc (C, dc), ds (ns,), dp (P, 3), cg_iterations, e)`` with ``e`` ``(N, 2)`` the cameras' part of
        ``J d`` (reused by :func:`model_decrease`).
    """
    _, dpd, _ = diag
    Binv = point_inverse(ne, mu, dpd)
    rhs_c, rhs_s = reduced_rhs(b, ne, lay, Binv)
    if method == "cholesky":
        xc, xs = dense_solve(reduced_matrix(b, ne, lay, mu, diag, Binv, schur_precision), rhs_c, rhs_s)
        iters = jnp.array(0)
    else:
        (xc, xs), iters = pcg_solve(
            b, ne, lay, mu, diag, Binv, rhs_c, rhs_s, cg_rtol, cg_max_iter, schur_precision, preconditioner
        )
    e = camera_step_residual(b, lay, xc, xs)
    dp = back_substitute(b, ne, lay, Binv, e)
    return xc, xs, dp, iters, e


def model_decrease(b: Blocks, ne: Normal, lay: Layout, xc, xs, dp, e=None):
    """``-(g . d) - 0.5 |J d|^2``: the decrease the Gauss-Newton model predicts for the step.

    ``e``: :func:`camera_step_residual` of ``(xc, xs)`` when already computed.
    """
    if e is None:
        e = camera_step_residual(b, lay, xc, xs)
    Jd = e + apply(b.Jp, dp[lay.pt])
    gd = jnp.sum(ne.gc * xc) + jnp.sum(ne.gp * dp) + jnp.sum(ne.gs * xs)
    return -gd - 0.5 * jnp.sum(Jd * Jd)


def schur_diagonal(b: Blocks, ne: Normal, lay: Layout, mu, dcd, Binv):
    """``(C, dc, dc)`` the diagonal camera blocks of the damped reduced system, in the problem's dtype.

    ``U_c + mu diag(dcd_c) - sum_{i in c} Jc_i^T M_i Jc_i`` with ``M_i = Jp_i V_p^-1 Jp_i^T`` (2 x 2): the
    same as ``sum W_i V^-1 W_i^T``, as one camera Gram product over two rows per observation instead of
    three. Ceres' SCHUR_JACOBI preconditioner and the explicit system's diagonal. Without ``ne.U``, one
    Gram product ``sum Jc_i^T (I - M_i) Jc_i`` gives ``U_c`` and the subtraction together.
    """
    M = mat_mul(mat_mul(b.Jp, Binv[lay.pt]), jnp.swapaxes(b.Jp, 1, 2))
    if ne.U is None:
        IM = jnp.eye(2, dtype=M.dtype)[None] - M
        return add_diag(camera_gram(b.Jc, mat_mul(IM, b.Jc), lay), mu * dcd)
    return add_diag(ne.U, mu * dcd) - camera_gram(b.Jc, mat_mul(M, b.Jc), lay)


def pcg_solve(
    b: Blocks,
    ne: Normal,
    lay: Layout,
    mu,
    diag,
    Binv,
    rhs_c,
    rhs_s,
    cg_rtol,
    cg_max_iter,
    precision=None,
    preconditioner="schur_jacobi",
):
    """PCG on the reduced system with implicit products and a block-Jacobi preconditioner.

    ``cg_rtol`` is Ceres' ``eta`` in the quadratic-model stopping test of
    :func:`~sfm_jax.solve.conjugate_gradients`. ``preconditioner``: ``"schur_jacobi"`` (the diagonal
    camera blocks of the reduced system, Ceres' SCHUR_JACOBI) or ``"jacobi"`` (the damped camera blocks
    ``U_c + mu D_c``, Ceres' JACOBI for ITERATIVE_SCHUR). ``precision``: a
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
    D = schur_diagonal(b, ne, lay, mu, dcd, Binv) if preconditioner == "schur_jacobi" else A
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

    return conjugate_gradients(matvec, precond, (rhs_c, rhs_s), cg_rtol, cg_max_iter)
