"""Small numerical helpers shared across layers: an input's array module, NaN-safe division, SPD solves."""

from __future__ import annotations

from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

__all__ = ["ArrayT", "array_module", "safe_div", "spd_inverse", "spd_solve"]

ArrayT = TypeVar("ArrayT", np.ndarray, jax.Array)
"""The array type of a function that computes in :func:`array_module`'s namespace: NumPy in, NumPy out;
JAX in, JAX out."""


def array_module(x) -> Any:
    """The array module for ``x``: numpy for NumPy inputs, else ``jax.numpy``.

    Host-level analyses keep NumPy inputs in NumPy (in their own precision, also without x64). Typed
    ``Any``: the two modules share the array API but no static type.
    """
    return np if isinstance(x, np.ndarray | np.generic) else jnp


def safe_div(
    num: ArrayLike, den: ArrayLike, small: ArrayLike | None = None, *, tol: ArrayLike = 0.0
) -> jax.Array:
    """``num / den``, and 0 where ``|den| <= tol`` (or where ``small`` is true), with finite gradients.

    The double-``where`` idiom: the denominator is replaced by 1 where it is too small *before* dividing,
    so neither the value nor the gradient is NaN there. ``den`` may be complex; ``tol`` is a nonnegative
    scalar (default 0: only exact zeros are guarded).
    """
    num, den = jnp.asarray(num), jnp.asarray(den)
    if isinstance(tol, int | float) and tol == 0:
        bad = (den * jnp.conj(den)).real == 0  # also where |den|^2 underflows
    else:
        bad = jnp.abs(den) <= tol
    if small is not None:
        bad = bad | small
    q = num / jnp.where(bad, jnp.ones_like(den), den)
    return jnp.where(bad, jnp.zeros_like(q), q)


def _small_cholesky(A: jax.Array) -> list[list[jax.Array]]:
    """The lower Cholesky factor of the ``(..., n, n)`` matrices A as nested lists of ``(...)`` arrays."""
    n = A.shape[-1]
    L: list[list[jax.Array]] = [[jnp.zeros(A.shape[:-2], A.dtype)] * n for _ in range(n)]
    for j in range(n):
        d = A[..., j, j] - sum((L[j][k] ** 2 for k in range(j)), jnp.zeros((), A.dtype))
        L[j][j] = jnp.sqrt(d)  # NaN where A is not positive definite, as LAPACK's potrf under jax
        for i in range(j + 1, n):
            s = A[..., i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros((), A.dtype))
            L[i][j] = s / L[j][j]
    return L


def spd_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """Solve ``A x = b`` for batches of small SPD A ``(..., n, n)``, b ``(..., n, k)``.

    An unrolled Cholesky factorisation in array operations (n is static and small: the 3 x 3 and 6 x 6
    normal equations of the factorization's polish and the r x r column solves of the low-rank engine),
    with no LAPACK call: jaxlib 0.10's batched LAPACK kernels (``potrf``, ``getrf``) split the batch over
    XLA:CPU's intra-op thread pool and wait for it on the pool's own worker, so that as many of them
    running at once as there are workers (two independent solves of one program on a two-core machine)
    left every worker waiting and the process stalled at 0% CPU. A non-positive-definite A gives NaN.
    """
    n = A.shape[-1]
    L = _small_cholesky(A)
    cols = [b[..., i, :] for i in range(n)]
    y: list[jax.Array] = []
    for i in range(n):  # forward substitution, L y = b
        s = cols[i] - sum((L[i][k][..., None] * y[k] for k in range(i)), jnp.zeros((), A.dtype))
        y.append(s / L[i][i][..., None])
    x: list[jax.Array] = [jnp.zeros((), A.dtype)] * n
    for i in reversed(range(n)):  # back substitution, Lᵀ x = y
        s = y[i] - sum((L[k][i][..., None] * x[k] for k in range(i + 1, n)), jnp.zeros((), A.dtype))
        x[i] = s / L[i][i][..., None]
    return jnp.stack(x, axis=-2)


def spd_inverse(A: jax.Array) -> jax.Array:
    """The inverse of batches of small SPD matrices A ``(..., n, n)``; see :func:`spd_solve`."""
    n = A.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(n, dtype=A.dtype), A.shape)
    return spd_solve(A, eye)
