"""Shared pieces of the metric step: quadratic-form rows, the least-squares solve for Q, the PSD factor.

The metric constraints of every model are linear in the six distinct entries of the symmetric 3 x 3
matrix Q = A A^T (Poelman & Kanade 1997, section 4.3, with M = M̂ A): for two rows a, b of M̂,
``a Q b^T = r(a, b) . q`` with ``q = [Q11, Q12, Q13, Q22, Q23, Q33]`` and
``r(a, b) = [a1 b1, a1 b2 + a2 b1, a1 b3 + a3 b1, a2 b2, a2 b3 + a3 b2, a3 b3]`` (the rows of Hu & Ahuja's
D matrix, eq. 3.2, as corrected in errata.md).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..._numeric import ArrayT, array_module
from ..._results import RESULTS

__all__ = [
    "MetricSolution",
    "quadratic_rows",
    "sym_from_vec",
    "vec_from_sym",
    "solve_least_squares",
    "psd_factor",
    "D_matrix",
    "safe_norm",
]


class MetricSolution(eqx.Module):
    """The metric matrix Q and its factor A solved from a model's metric constraints."""

    Q: jax.Array
    """``(3, 3)`` the metric matrix Q = A A^T actually used (after the nearest positive semi-definite
    correction, eigenvalues clipped at ``psd_floor``, when it was needed)."""
    Q_raw: jax.Array
    """``(3, 3)`` the least-squares solution of the metric constraints before any correction."""
    A: jax.Array
    """``(3, 3)`` ``A = L Lambda^{1/2}`` from the eigendecomposition ``Q = L Lambda L^T``: M = M̂ A and
    S = A^{-1} Ŝ. Determined up to ``A -> A U`` with U orthogonal (the gauge rotation and the mirror)."""
    eigenvalues: jax.Array
    """``(3,)`` eigenvalues of ``Q_raw`` in ascending order (a non-positive one means the data could
    not be explained by the model; section 4.3)."""
    residual: jax.Array
    """RMS residual of the metric constraints at ``Q_raw``."""
    result: RESULTS
    """``successful``, or ``not_positive_definite`` when ``Q_raw`` had an eigenvalue at or below
    ``psd_rtol`` times its largest."""


def quadratic_rows(a: Float[ArrayT, "*batch 3"], b: Float[ArrayT, "*batch 3"]) -> Float[ArrayT, "*batch 6"]:
    """Rows ``r(a, b)`` with ``a Q b^T = r(a, b) . vec_from_sym(Q)``; ``(..., 3), (..., 3) -> (..., 6)``.

    Also the coefficients of ``a^T P b`` in Hu & Ahuja's e(P) (eq. 3.9). NumPy in, NumPy out.
    """
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    return array_module(a).stack(
        [a1 * b1, a1 * b2 + a2 * b1, a1 * b3 + a3 * b1, a2 * b2, a2 * b3 + a3 * b2, a3 * b3], axis=-1
    )


def vec_from_sym(Q: Float[Array, "3 3"]) -> Float[Array, " 6"]:
    """``[Q11, Q12, Q13, Q22, Q23, Q33]`` of a symmetric ``(3, 3)`` matrix."""
    return jnp.stack([Q[0, 0], Q[0, 1], Q[0, 2], Q[1, 1], Q[1, 2], Q[2, 2]])


def sym_from_vec(q: Float[Array, " 6"]) -> Float[Array, "3 3"]:
    """The symmetric ``(3, 3)`` matrix of ``q = [Q11, Q12, Q13, Q22, Q23, Q33]``."""
    return jnp.stack(
        [jnp.stack([q[0], q[1], q[2]]), jnp.stack([q[1], q[3], q[4]]), jnp.stack([q[2], q[4], q[5]])]
    )


def D_matrix(L: Float[Array, "2*F 3"]) -> Float[Array, "3*F 6"]:
    """Hu & Ahuja's ``(3F, 6)`` matrix D (eq. 3.2, errata.md) of an affine motion matrix ``L`` ``(2F, 3)``.

    Rows ``r(u_f, u_f)``, ``r(v_f, v_f)``, ``r(u_f, v_f)`` for every frame (u_f = L[f], v_f = L[F + f]);
    these are the left-hand sides of the orthographic metric constraints (10)-(11). Shape and motion
    are determined up to the mirror pair iff rank W = 3 and rank D = 6 (their Theorem 3.1).
    """
    F = L.shape[0] // 2
    u, v = L[:F], L[F:]
    return jnp.concatenate([quadratic_rows(u, u), quadratic_rows(v, v), quadratic_rows(u, v)], axis=0)


def safe_norm(x: Float[Array, ...], axis: int = -1) -> Float[Array, ...]:
    """Euclidean norm along ``axis`` with a finite gradient at zero (double ``where``)."""
    n2 = jnp.sum(x * x, axis=axis)
    zero = n2 <= 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, n2)))


def solve_least_squares(C: Float[Array, "n 6"], b: Float[Array, " n"]) -> Float[Array, " 6"]:
    """Minimum-norm least-squares solution of ``C q = b`` through the pseudo-inverse.

    ``jnp.linalg.pinv`` has a custom JVP that does not divide by gaps between singular values, so the
    gradient stays finite when those repeat; columns are equilibrated first (the metric constraints mix
    entries of different scales).
    """
    scale = safe_norm(C, axis=0)
    tiny = jnp.finfo(C.dtype).tiny
    scale = jnp.where(scale > tiny, scale, 1.0)
    y = jnp.linalg.pinv(C / scale[None, :]) @ b
    return y / scale


@jax.custom_jvp
def _psd_factor_core(Q: jax.Array, floor: jax.Array):
    lam, V = jnp.linalg.eigh(Q)
    lam_c = jnp.maximum(lam, floor)
    A = V * jnp.sqrt(lam_c)[None, :]
    return A, lam


@_psd_factor_core.defjvp
def _psd_factor_jvp(primals, tangents):
    # Q_c = V f(Lambda) V^T with f = max(., floor) is a matrix function of Q; its derivative is the
    # Daleckii-Krein formula dQ_c = V (Phi o (V^T dQ V)) V^T with divided differences Phi (f' where the
    # eigenvalues coincide), which never divides by a vanishing gap. Any dA with dA A^T + A dA^T = dQ_c
    # is a valid tangent because everything downstream depends on A only through Q_c = A A^T (A -> A U is
    # the gauge): dA = dQ_c A^{-T} / 2.
    Q, floor = primals
    dQ, _ = tangents
    floor = jax.lax.stop_gradient(floor)
    lam, V = jnp.linalg.eigh(Q)
    lam_c = jnp.maximum(lam, floor)
    fprime = (lam > floor).astype(Q.dtype)
    diff = lam[:, None] - lam[None, :]
    fdiff = lam_c[:, None] - lam_c[None, :]
    scale = jnp.maximum(jnp.max(jnp.abs(lam)), jnp.finfo(Q.dtype).tiny)
    close = jnp.abs(diff) <= 1e-9 * scale
    safe_diff = jnp.where(close, 1.0, diff)
    avg_fprime = 0.5 * (fprime[:, None] + fprime[None, :])
    Phi = jnp.where(close, avg_fprime, fdiff / safe_diff)
    dQs = 0.5 * (dQ + dQ.T)
    Vt_dQ_V = V.T @ dQs @ V
    dQ_c = V @ (Phi * Vt_dQ_V) @ V.T
    A = V * jnp.sqrt(lam_c)[None, :]
    A_inv_T = V / jnp.sqrt(lam_c)[None, :]
    dA = 0.5 * dQ_c @ A_inv_T
    dlam = jnp.diagonal(Vt_dQ_V)
    return (A, lam), (dA, dlam)


def psd_factor(
    Q: Float[Array, "3 3"], floor: Float[ArrayLike, ""]
) -> tuple[Float[Array, "3 3"], Float[Array, " 3"]]:
    """``A = L max(Lambda, floor)^{1/2}`` from the eigendecomposition ``Q = L Lambda L^T`` (section 4.3).

    Clipping the eigenvalues at ``floor`` is the nearest positive semi-definite matrix (the Frobenius
    projection) lifted to a small positive floor so that A stays invertible. The JVP is written so that
    ``jax.grad`` is finite when eigenvalues repeat (see the comment in the source).

    Returns:
        ``(A, eigenvalues)``: ``(3, 3)`` with ``A A^T = Q_c`` and the ascending eigenvalues of Q.
    """
    return _psd_factor_core(Q, jnp.asarray(floor, Q.dtype))
