"""Preconditioned conjugate gradients with the Nash-Sofer stopping test (the linear solver of both systems).

Ceres' Levenberg-Marquardt strategy solves the damped system inexactly, and stops CG with the
quadratic-model test of Nash and Sofer (1990) alone (its residual test disabled): with
``Q(x) = x^T A x - 2 b^T x = -x^T (b + r)``, CG stops after iteration ``i`` when
``i (Q(x_i) - Q(x_{i-1})) / Q(x_i) < eta``, or when the residual is exactly 0, or after ``max_iter``
iterations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["conjugate_gradients"]


def _dot(a, c):
    return sum(jnp.sum(x * y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(c), strict=True))


def _axpy(al, x, y):
    return jax.tree.map(lambda u, v: v + al * u, x, y)


def conjugate_gradients(matvec, precond, b, eta, max_iter):
    """Preconditioned CG from 0 on a pytree of arrays ``b``, stopped by the Nash-Sofer test.

    Args:
        matvec: ``x -> A x`` (``A`` symmetric positive definite), on pytrees shaped as ``b``.
        precond: ``r -> M^-1 r``.
        b: the right-hand side.
        eta: Ceres' forcing term: the relative decrease of the quadratic model in one iteration, times
            the iteration count, below which CG stops.
        max_iter: the iteration limit.

    Returns:
        ``(x, iterations)``.
    """
    z0 = precond(b)

    def cond(c):
        k, _, r, _, _, _, _, done = c
        return (k < max_iter) & ~done & (_dot(r, r) > 0)

    def body(c):
        k, x, r, z, p, rz, q0, _ = c
        Ap = matvec(p)
        pAp = _dot(p, Ap)
        alpha = jnp.where(pAp > 0, rz / jnp.where(pAp > 0, pAp, 1.0), 0.0)
        x = _axpy(alpha, p, x)
        r = _axpy(-alpha, Ap, r)
        z = precond(r)
        rz_new = _dot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = _axpy(beta, p, z)
        q1 = -_dot(x, _axpy(1.0, b, r))
        zeta = (k + 1) * (q1 - q0) / jnp.where(q1 != 0, q1, 1.0)
        done = (q1 == 0) | (zeta < eta) | (pAp <= 0)
        return k + 1, x, r, z, p, rz_new, q1, done

    zeros = jax.tree.map(jnp.zeros_like, b)
    q = jnp.zeros((), jax.tree.leaves(b)[0].dtype)
    init = (jnp.array(0), zeros, b, z0, z0, _dot(b, z0), q, jnp.array(False))
    k, x, *_ = jax.lax.while_loop(cond, body, init)
    return x, k
