"""Orthographic (Tomasi-Kanade) metric constraints and motion recovery (Poelman & Kanade 1997, section 3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ...rotations import nearest_orthonormal_pair
from ._common import D_matrix

__all__ = ["constraints", "recover_motion"]


def constraints(
    Mhat: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]
) -> tuple[Float[Array, "3*F 6"], Float[Array, " 3*F"]]:
    """Eqs. (10)-(11): ``|m_f|^2 = 1``, ``|n_f|^2 = 1``, ``m_f . n_f = 0`` as ``C q = b``, ``(3F, 6)``.

    ``C`` is exactly Hu & Ahuja's D matrix of M̂; ``T`` is not used (kept for a uniform signature).
    """
    del T
    F = Mhat.shape[0] // 2
    C = D_matrix(Mhat)
    dtype = Mhat.dtype
    b = jnp.concatenate([jnp.ones((2 * F,), dtype), jnp.zeros((F,), dtype)])
    return C, b


def recover_motion(
    M: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]
) -> tuple[Float[Array, "F 3 3"], Float[Array, " F"]]:
    """Camera rotations from the metric motion matrix: i_f, j_f = m_f, n_f (eq. 4), orthonormalized.

    Tomasi and Kanade read i_f = m_f and j_f = n_f; with noise these are not exactly orthonormal, so the
    closest orthonormal pair is taken (as the paper does for the other two models) and k_f = i_f x j_f.

    Returns:
        ``(rotations (F, 3, 3), depths (F,))``; the depths are ones (orthography has no depth).
    """
    del T
    F = M.shape[0] // 2
    i, j = jax.vmap(nearest_orthonormal_pair)(M[:F], M[F:])
    k = jnp.cross(i, j)
    return jnp.stack([i, j, k], axis=1), jnp.ones((F,), M.dtype)
