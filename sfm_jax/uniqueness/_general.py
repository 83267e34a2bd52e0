"""The general case (Hu & Ahuja 1994 section 3): rank W = 3; rank D = 6 (Theorem 3.1) or less (two views)."""

from __future__ import annotations

import math
from typing import Any

import jax.numpy as jnp
import numpy as np

from ._matrices import D_from_factor, _factor3
from ._rank import _svals
from ._solutions import (
    _family,
    _fit_points,
    _gauge_first,
    _P_from_e,
    _psd_factor,
    _rotations_from_M,
    _solutions,
    _with_mirrors,
)


def _general_case(ctx):
    F = ctx.F
    Lj, V3, sW = _factor3(ctx.Wj)
    s3 = sW[:3]

    def fn_D(W):
        return D_from_factor((W @ V3.T) / s3[None, :] * math.sqrt(2.0 * F / 3.0))

    D = np.asarray(D_from_factor(Lj))
    sD = _svals(D)
    rank_D, tau_D = ctx.tol.rank(sD, fn=fn_D, W=ctx.Wj)
    extra: dict[str, Any] = dict(rank_D=rank_D, singular_values_D=jnp.asarray(sD), threshold_D=tau_D)
    B = np.tile(np.array([1.0, 1.0, 0.0]), F)
    L = np.asarray(Lj)
    _, _, Vt = np.linalg.svd(D)
    k = max(rank_D, 1)
    e_p = Vt[:k].T @ (np.linalg.pinv(D @ Vt[:k].T) @ B)  # least squares within the numerical row space

    def solve(e):
        A = _psd_factor(_P_from_e(e))
        R = _rotations_from_M(L @ A)
        X = _fit_points(R, ctx.W)
        return _gauge_first(R, X)

    if rank_D >= 6:
        R, X = solve(e_p)
        Rs, Xs, _ = _with_mirrors([R], [X])
        return "general", 2, None, _solutions(ctx, Rs, Xs), extra
    es = _family(e_p, Vt[k], _P_from_e) if k < 6 else [e_p]
    Rs, Xs = zip(*[solve(e) for e in es], strict=True)
    extra["notes"] = [
        f"rank D = {rank_D} < 6: a {6 - rank_D}-parameter family of metric matrices fits (only "
        "two distinct views); the listed solutions sample it"
    ]
    return "two_distinct_views", math.inf, None, _solutions(ctx, list(Rs), list(Xs)), extra
