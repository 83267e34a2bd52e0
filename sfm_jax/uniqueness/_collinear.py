"""The collinear case (Hu & Ahuja 1994 section 5): the 2-D problem with Psi (5.3) and d (5.6)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ._matrices import _frames, d_matrix
from ._rank import _motion_test, _svals
from ._solutions import _family, _fit_points, _gauge_first, _p_from_e, _psd_factor, _solutions, _with_mirrors


def _line_frames(w, ref, e_fixed=None):
    """Per-frame line directions e_f (F, 2) (top left singular vectors) and Psi (F, P) (eq. 5.3)."""
    U, _, _ = np.linalg.svd(w, full_matrices=False)
    e = U[:, :, 0]  # (F, 2)
    if e_fixed is None:
        x = np.einsum("fi,fip->fp", e, w)
        sign = np.where(x @ x[ref] < 0, -1.0, 1.0)
    else:
        sign = np.where(np.sum(e * e_fixed, -1) < 0, -1.0, 1.0)
    e = e * sign[:, None]
    return e, np.einsum("fi,fip->fp", e, w)


def _collinear_rotations(e, theta):
    """R_f = blockdiag(G_f, 1) R_y(theta_f) with G_f = [e_f, e_f_perp] (rows of R_y: i, j, k)."""
    Rs = []
    for ef, th in zip(e, theta, strict=True):
        G = np.array([[ef[0], -ef[1], 0.0], [ef[1], ef[0], 0.0], [0.0, 0.0, 1.0]])
        c, s = math.cos(th), math.sin(th)
        Ry = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
        Rs.append(G @ Ry)
    return np.stack(Rs)


def _collinear_case(ctx, w, ref, extra):
    F = ctx.F
    ej, Psij = _line_frames(w, ref)
    e, Psi = np.asarray(ej), np.asarray(Psij)

    def fn_Psi(Wx):
        return _line_frames(_frames(Wx), ref, ej)[1]

    sP = _svals(Psi)
    rank_Psi, tau_P = ctx.tol.rank(sP, fn=fn_Psi, W=ctx.Wj)
    extra.update(rank_Psi=rank_Psi, singular_values_Psi=jnp.asarray(sP), threshold_Psi=tau_P)
    xz = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])  # the X-Z plane of the aligned frame

    def finish(theta, basis):
        R = _collinear_rotations(e, theta)
        X = _fit_points(R, ctx.W, basis=basis)
        return _gauge_first(R, X)

    if rank_Psi >= 2:
        U2, s2, Vt2 = np.linalg.svd(Psi, full_matrices=False)
        V2 = Vt2[:2]
        sc = s2[:2]

        def fn_d(Wx):
            return d_matrix((fn_Psi(Wx) @ V2.T) / sc[None, :] * math.sqrt(F / 2.0))

        l = d_matrix(U2[:, :2] * math.sqrt(F / 2.0))
        lf = U2[:, :2] * math.sqrt(F / 2.0)
        sd = _svals(l)
        rank_d, tau_d = ctx.tol.rank(sd, fn=fn_d, W=ctx.Wj)
        extra.update(rank_d=rank_d, singular_values_d=jnp.asarray(sd), threshold_d=tau_d)
        _, _, Vd = np.linalg.svd(l)
        k = max(rank_d, 1)
        ones = np.ones(F)
        e_p = Vd[:k].T @ (np.linalg.pinv(l @ Vd[:k].T) @ ones)

        def solve(ev):
            a = _psd_factor(_p_from_e(ev))
            m = lf @ a  # rows (cos theta, -sin theta) up to the gauge u of eq. (5.13)
            ang = np.arctan2(-m[:, 1], m[:, 0])
            theta = np.angle(np.exp(1j * (ang - ang[0])))
            return theta, finish(theta, xz)

        if rank_d >= 3:
            theta, (R, X) = solve(e_p)
            Rs, Xs, _ = _with_mirrors([R], [X])
            return "collinear", 2, None, _solutions(ctx, Rs, Xs, angles=[theta, -theta]), extra
        es = _family(e_p, Vd[k], _p_from_e) if k < 3 else [e_p]
        outs = [solve(ev) for ev in es]
        extra["notes"] = [
            f"rank d = {rank_d} < 3: only two distinct angles; the motion and shape are not "
            "determined (the listed solutions sample the family)"
        ]
        return (
            "collinear",
            math.inf,
            None,
            _solutions(ctx, [o[1][0] for o in outs], [o[1][1] for o in outs], angles=[o[0] for o in outs]),
            extra,
        )

    def fn_rows(Wx):
        Px = fn_Psi(Wx)
        return Px - Px[ref][None]

    value, same, tau = _motion_test(ctx, fn_rows, float(np.linalg.norm(Psi[ref])))
    extra.update(motion=value, threshold_motion=tau)
    if rank_Psi == 0:
        return "undetermined", math.inf, None, None, extra
    if same:
        theta = np.zeros(F)
        R, X = finish(theta, xz[:, :1])
        extra["notes"] = [
            "the rows of Psi are identical: zero motion if the points are not collinear in space; "
            "the depths are not determined (listed with zero depths)"
        ]
        return "no_motion", math.inf, None, _solutions(ctx, [R], [X], angles=[theta]), extra
    # Columns of Psi proportional (points on a line in the X-Z plane): Psi = c alpha^T.
    U1, s1, Vt1 = np.linalg.svd(Psi, full_matrices=False)
    c = U1[:, 0] * s1[0]
    cref = int(np.argmax(np.abs(c)))
    sgn = 1.0 if c[cref] > 0 else -1.0
    theta = np.arccos(np.clip(c * sgn / abs(c[cref]), -1.0, 1.0))
    theta = theta - theta[0]
    R, X = finish(theta, None)
    extra["notes"] = [
        "Psi has rank 1 with rows that differ: the points lie on a line and the motion is not "
        "determined (one representative listed)"
    ]
    return "undetermined", math.inf, None, _solutions(ctx, [R], [X], angles=[theta]), extra
