"""The planar case of Hu & Ahuja 1994 (section 4): rank W = 2, also rotation about the optical axis."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .._numeric import array_module as _xp
from ._matrices import C_matrix, _A_matrices, _frames
from ._rank import _motion_test, _spectral_norms, _svals
from ._solutions import _fit_points, _gauge_first, _kabsch, _solutions, _with_mirrors


def _planar_case(ctx, w, ref, extra):
    F, P, W = ctx.F, ctx.P, ctx.W

    def fn_motion(Wx):
        wx = _frames(Wx)
        return (wx - wx[ref][None]).reshape(2 * F, P)

    value, still, tau = _motion_test(ctx, fn_motion, float(np.linalg.norm(w[ref], ord=2)))
    extra.update(motion=value, threshold_motion=tau)

    def fn_orth(Wx):
        A = _A_matrices(Wx, ref)
        return (A @ A.transpose(0, 2, 1) - np.eye(2)[None]).reshape(2 * F, 2)

    A = np.asarray(_A_matrices(ctx.Wj, ref))
    dev = float(_spectral_norms(np.asarray(fn_orth(ctx.Wj))[None])[0])
    orth, tau_o = ctx.tol.zero(dev, 1.0, fn=fn_orth, W=ctx.Wj)
    extra.update(orthonormality=dev, threshold_orthonormality=tau_o)
    if still or orth:
        # Eq. (4.47): R_f = [[A^f, 0], [0, |A^f|]] with A^f the nearest orthonormal matrix; depths free.
        Rs = []
        for f in range(F):
            U, _, Vt = np.linalg.svd(A[f])
            Ao = U @ Vt
            R = np.zeros((3, 3))
            R[:2, :2] = Ao
            R[2, 2] = np.linalg.det(Ao)
            Rs.append(R)
        R = np.stack(Rs)
        X = _fit_points(R, W, basis=np.eye(3)[:, :2])
        R, X = _gauge_first(R, X)
        extra["notes"] = [
            "depths are not determined: adding any depths to the points' third coordinate gives "
            "another solution (the listed one has zero depths)"
        ]
        case = "no_motion" if still else "rotation_about_optical_axis"
        return case, math.inf, 1, _solutions(ctx, [R], [X]), extra
    return _planar(ctx, A, ref, extra)


def _plane_rotations(A, l, ref):
    """Rotations (F,3,3) of eq. (4.27) for plane (l1, l2): b^f with b1 >= 0, and the alternative -b^f."""
    l1, l2 = l
    d = np.array([[1.0, 0.0], [0.0, 1.0], [l1, l2]])
    Rs, Ralt, nb = [], [], 0
    for f in range(A.shape[0]):
        if f == ref:
            Rs.append(np.eye(3))
            Ralt.append(np.eye(3))
            continue
        a1, a2 = A[f][:, 0], A[f][:, 1]
        b1 = math.sqrt(max(1.0 + l1 * l1 - a1 @ a1, 0.0))
        b2 = math.sqrt(max(1.0 + l2 * l2 - a2 @ a2, 0.0))
        b2 *= 1.0 if (l1 * l2 - a1 @ a2) >= 0 else -1.0  # eq. (4.30): sign(b1 b2) = sign(l1 l2 - a1.a2)
        nb = max(nb, abs(b1), abs(b2))
        for sgn, out in ((1.0, Rs), (-1.0, Ralt)):
            c = np.concatenate([A[f], sgn * np.array([[b1, b2]])], axis=0)  # eq. (4.24)
            out.append(_kabsch(c, d))
    return np.stack(Rs), np.stack(Ralt), nb


def _phi_search(Cm, delta):
    """Optimal phi of eqs. (4.40)-(4.45): maximize (sum delta h)^2 / sum h^2 subject to rho^2 > 0.

    A grid over [0, pi) brackets the maximum, then bisection on the sign of the derivative of eq. (4.45)
    locates it to rounding accuracy. Returns ``(phi, rho^2)`` with rho^2 from eq. (4.43).
    """
    al, be, ga = Cm[:, 0:1], Cm[:, 1:2], Cm[:, 2:3]
    dl = delta[:, None]

    def parts(phi):
        s, c = np.sin(phi)[None], np.cos(phi)[None]
        h = al * s * s + be * s * c + ga * c * c  # eq. (4.40)
        dh = (al - ga) * 2.0 * s * c + be * (c * c - s * s)
        num, den = (dl * h).sum(0), np.maximum((h * h).sum(0), 1e-300)
        dnum, dden = (dl * dh).sum(0), 2.0 * (h * dh).sum(0)
        val = np.where(num > 0, num * num / den, -np.inf)  # eq. (4.45), rho^2 > 0 only
        grad = (2.0 * num * dnum * den - num * num * dden) / (den * den)
        return val, grad, num / den

    n = 3600
    grid = np.arange(n) * (np.pi / n)
    val, _, _ = parts(grid)
    i = int(np.argmax(val))
    lo, hi = grid[i] - np.pi / n, grid[i] + np.pi / n
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if parts(np.array([mid]))[1][0] > 0:
            lo = mid
        else:
            hi = mid
    phi = 0.5 * (lo + hi)
    return phi, float(parts(np.array([phi]))[2][0])


def _quadratic_form(a, b, c):
    """Q = [[a, b/2], [b/2, c]] of eq. (4.37) in (sin phi, cos phi), with the sign making trace Q >= 0."""
    Q = np.array([[a, b / 2.0], [b / 2.0, c]])
    return Q if a + c >= 0 else -Q


def _root_separation(a, b, c):
    """Angle between the two zero directions of eq. (4.37) in [0, pi/2]; 0 for double or complex roots."""
    mu = np.linalg.eigvalsh(_quadratic_form(a, b, c))  # mu[1] >= |mu[0]|
    return 2.0 * math.atan2(math.sqrt(max(-mu[0], 0.0)), math.sqrt(max(mu[1], 0.0)))


def _zero_directions(a, b, c):
    """The two unit (sin phi, cos phi) with a s^2 + b s c + c c^2 = 0 (eq. 4.37, not divided by cos^2)."""
    mu, V = np.linalg.eigh(_quadratic_form(a, b, c))
    if mu[0] > 0:
        return []
    x1 = math.sqrt(mu[1]) * V[:, 0] + math.sqrt(-mu[0]) * V[:, 1]
    x2 = math.sqrt(mu[1]) * V[:, 0] - math.sqrt(-mu[0]) * V[:, 1]
    return [x1 / np.linalg.norm(x1), x2 / np.linalg.norm(x2)]


def _disc_from_C(Cm, delta):
    """(a, b, c) of eqs. (4.37)-(4.38) for the two equations spanning the rank-2 system (jittable)."""
    xp = _xp(Cm)
    U, _, _ = xp.linalg.svd(Cm, full_matrices=False)
    E = U[:, :2].T @ xp.concatenate([Cm, delta[:, None]], axis=1)  # two combined equations of form (4.31)
    (ai, bi, gi, di), (aj, bj, gj, dj) = E[0], E[1]
    a, b, c = ai * dj - aj * di, bi * dj - bj * di, gi * dj - gj * di  # eq. (4.38), errata for c
    return a, b, c


def _planar(ctx, A, ref, extra):
    F = ctx.F
    others = np.array([f for f in range(F) if f != ref])

    def fn_C(Wx):
        Ax = _A_matrices(Wx, ref)[others]
        Cx, dx = C_matrix(Ax)
        return Cx

    Cj, dj = C_matrix(A[others])
    Cm, delta = np.asarray(Cj), np.asarray(dj)
    sC = _svals(Cm)
    rank_C, tau_C = ctx.tol.rank(sC, fn=fn_C, W=ctx.Wj)
    extra.update(rank_C=rank_C, singular_values_C=jnp.asarray(sC), threshold_C=tau_C)
    notes = []
    planes = []
    if rank_C >= 3:
        phi, rho2 = _phi_search(Cm, delta)
        if rho2 > 0:
            planes.append(math.sqrt(rho2) * np.array([math.sin(phi), math.cos(phi)]))
        nsol = 2
    elif rank_C == 2:

        def fn_sep(Wx):
            Ax = _A_matrices(Wx, ref)[others]
            return np.array(_root_separation(*_disc_from_C(*C_matrix(Ax))))

        a, b, c = (float(x) for x in _disc_from_C(Cj, dj))
        if a + c < 0:
            a, b, c = -a, -b, -c
        sep = _root_separation(a, b, c)
        double, tau_s = ctx.tol.zero(sep, 1.0, fn=fn_sep, W=ctx.Wj)
        extra.update(discriminant=b * b - 4.0 * a * c, root_separation=sep, threshold_root_separation=tau_s)
        if double:
            # Eq. (4.39) holds within the noise: one direction, located by the optimal phi search (4.40-4.45).
            phi, rho2 = _phi_search(Cm, delta)
            dirs = [np.array([math.sin(phi), math.cos(phi)])]
        else:
            dirs = _zero_directions(a, b, c)
        for x in dirs:
            s, co = x
            h = Cm[:, 0] * s * s + Cm[:, 1] * s * co + Cm[:, 2] * co * co  # eq. (4.40)
            rho2 = float((delta * h).sum() / max((h * h).sum(), 1e-300))  # eq. (4.43)
            if rho2 > 0:
                planes.append(math.sqrt(rho2) * np.array([s, co]))
        if not planes:
            notes.append("eq. (4.37) has no real root with rho^2 > 0; using the optimal phi search")
            phi, rho2 = _phi_search(Cm, delta)
            planes.append(math.sqrt(max(rho2, 0.0)) * np.array([math.sin(phi), math.cos(phi)]))
        nsol = 2 * len(planes)
        if nsol == 2 and not double:
            notes.append("one root of eq. (4.37) gives rho^2 < 0 (no real plane): two real plane solutions")
        if double:
            notes.append("eq. (4.39) holds within the noise (double root of eq. 4.37): two plane solutions")
    else:
        # rank C <= 1: a conic of planes (eq. 4.31 once); sample it.
        if rank_C == 1:
            U, _, _ = np.linalg.svd(Cm, full_matrices=False)
            row = U[:, 0] @ np.concatenate([Cm, delta[:, None]], axis=1)
        else:
            row = np.array([0.0, 0.0, 0.0, 0.0])
        for phi in np.linspace(0.0, np.pi, 8, endpoint=False):
            s, co = math.sin(phi), math.cos(phi)
            h = row[0] * s * s + row[1] * s * co + row[2] * co * co
            rho2 = row[3] / h if abs(h) > 1e-12 else (1.0 if abs(row[3]) < 1e-12 else -1.0)
            if rho2 > 0 and math.isfinite(rho2):
                l = math.sqrt(rho2) * np.array([s, co])
                ok = all(1 + l[i] ** 2 - A[f][:, i] @ A[f][:, i] >= 0.0 for f in range(F) for i in (0, 1))
                if ok:
                    planes.append(l)
            if len(planes) >= 4:
                break
        nsol = math.inf
        notes.append(f"rank C = {rank_C}: infinitely many planes fit; the listed solutions sample them")
    Rs, Xs, Ralts, pl = [], [], [], []
    nb = 0.0
    for l in planes:
        R, Ralt, nbl = _plane_rotations(A, l, ref)
        nb = max(nb, nbl)
        basis = np.array([[1.0, 0.0], [0.0, 1.0], [l[0], l[1]]])
        X = _fit_points(R, ctx.W, basis=basis)
        R, X, Ralt = _gauge_first(R, X, Ralt)
        mR, mX, mA = _with_mirrors([R], [X], [Ralt])
        Rs += mR
        Xs += mX
        Ralts += mA
        pl += [l, -l]
    nrot = 2 if nb > 0 else 1
    extra["notes"] = notes
    sols = _solutions(ctx, Rs, Xs, Ralts, plane=pl) if Rs else None
    return "planar", nsol, nrot, sols, extra
