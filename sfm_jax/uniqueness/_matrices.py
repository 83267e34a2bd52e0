"""Hu & Ahuja 1994's matrices from the measurements: registered W, D (3.2), A^f (4.21), C (4.33), d (5.6).

Each is a pure function of arrays, jittable with JAX inputs and evaluated in NumPy for NumPy inputs (the
host-level analysis keeps the input's precision).
"""

from __future__ import annotations

import math

from jaxtyping import Float

from .._numeric import ArrayT
from .._numeric import array_module as _xp
from ..factorization.metric import quadratic_rows

__all__ = [
    "C_matrix",
    "D_from_factor",
    "D_from_measurements",
    "d_matrix",
    "registered_matrix",
]


def registered_matrix(W: Float[ArrayT, "2*F P"]) -> Float[ArrayT, "2*F P"]:
    """Registered (normalized) measurement matrix: subtract each row's mean (Hu & Ahuja eq. 2.2).

    The ``W*`` of :func:`sfm_jax.factorization.register`, which also returns the row means T; NumPy in,
    NumPy out (host-level analysis).
    """
    return W - _xp(W).mean(W, axis=-1, keepdims=True)


def D_from_factor(L: Float[ArrayT, "2*F 3"]) -> Float[ArrayT, "3*F 6"]:
    """The matrix D ``(3F, 6)`` of Hu & Ahuja eq. (3.2) (rows as in the errata) from a factor L ``(2F, 3)``.

    ``L`` is in the package layout (u rows of all frames, then v rows). For each frame f the rows are
    ``[u1^2, 2u1u2, 2u1u3, u2^2, 2u2u3, u3^2]``, ``[v1^2, ...]`` and ``[u1v1, u1v2+u2v1, ...]`` so that
    ``D e(P) = B`` with B = [1, 1, 0, ...] expresses eq. (3.8), ``u^T P u = v^T P v = 1``, ``u^T P v = 0``.
    The rows are :func:`sfm_jax.factorization.metric.quadratic_rows`, those of
    :func:`sfm_jax.factorization.metric.D_matrix` (the orthographic metric constraints) ordered frame by
    frame instead of block by block.
    """
    F = L.shape[0] // 2
    u, v = L[:F], L[F:]
    rows = (quadratic_rows(u, u), quadratic_rows(v, v), quadratic_rows(u, v))
    return _xp(L).stack(rows, axis=1).reshape(3 * F, 6)


def _factor3(W: ArrayT) -> tuple[ArrayT, ArrayT, ArrayT]:
    """Rank-3 factor of W: ``L = U_3 sqrt(2F / 3)`` (rows of unit norm on average), and V_3, s."""
    U, s, Vt = _xp(W).linalg.svd(W, full_matrices=False)
    F = W.shape[0] // 2
    return U[:, :3] * math.sqrt(2.0 * F / 3.0), Vt[:3], s


def D_from_measurements(W_registered: Float[ArrayT, "2*F P"]) -> Float[ArrayT, "3*F 6"]:
    """D ``(3F, 6)`` of eq. (3.2) for a registered measurement matrix ``(2F, P)`` (jittable).

    W is factorized as ``W = L Y`` (eq. 3.1) with ``L = U_3 sqrt(2F/3)`` from its SVD; rank D is invariant to
    that choice (``L -> L G`` maps D to ``D K(G)`` with K invertible). Requires ``min(2F, P) >= 3``.
    """
    L, _, _ = _factor3(W_registered)
    return D_from_factor(L)


def _frames(W: ArrayT) -> ArrayT:
    """Per-frame 2 x P blocks w_f (eq. 2.4), shape ``(F, 2, P)``."""
    F = W.shape[0] // 2
    return _xp(W).stack([W[:F], W[F:]], axis=1)


def _A_matrices(W: ArrayT, ref: int) -> ArrayT:
    """A^f ``(F, 2, 2)`` with ``w_f = A^f w_ref`` in least squares (eq. 4.21)."""
    xp = _xp(W)
    w = _frames(W)
    wr = w[ref]
    G = wr @ wr.T
    return xp.linalg.solve(G[None], xp.einsum("fip,jp->fij", w, wr).transpose(0, 2, 1)).transpose(0, 2, 1)


def C_matrix(A: Float[ArrayT, "n 2 2"]) -> tuple[Float[ArrayT, "n 3"], Float[ArrayT, " n"]]:
    """C ``(n, 3)`` and Delta ``(n,)`` of eqs. (4.32)-(4.33) from matrices A^f ``(n, 2, 2)`` (jittable).

    Row f is ``[alpha_f, beta_f, gamma_f]`` with ``alpha = 1 - |a2|^2``, ``beta = 2 a1.a2``,
    ``gamma = 1 - |a1|^2`` and ``delta = (a1.a2)^2 - alpha gamma``, a_i the columns of A^f, so that
    ``C [l1^2, l1 l2, l2^2]^T = Delta`` (eq. 4.34).
    """
    xp = _xp(A)
    a1, a2 = A[:, :, 0], A[:, :, 1]
    n11, n22, n12 = xp.sum(a1 * a1, -1), xp.sum(a2 * a2, -1), xp.sum(a1 * a2, -1)
    alpha, beta, gamma = 1.0 - n22, 2.0 * n12, 1.0 - n11
    delta = n12 * n12 - alpha * gamma
    return xp.stack([alpha, beta, gamma], -1), delta


def d_matrix(l: Float[ArrayT, "F 2"]) -> Float[ArrayT, "F 3"]:
    """The matrix d ``(F, 3)`` of eq. (5.6) from the 2-D factor l ``(F, 2)`` (jittable).

    Rows ``[l1^2, 2 l1 l2, l2^2]``.

    The factor 2 in the middle column makes ``d e(p) = 1`` with e(p) = [p1, p2, p3] of eq. (5.8); the paper
    omits it (which rescales p2 and leaves the rank unchanged).
    """
    return _xp(l).stack([l[:, 0] ** 2, 2.0 * l[:, 0] * l[:, 1], l[:, 1] ** 2], -1)
