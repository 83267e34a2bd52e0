"""Scaled-orthographic ("weak perspective") metric constraints and motion recovery (appendix B)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ...rotations import nearest_orthonormal_pair
from ._common import quadratic_rows, safe_norm

__all__ = ["constraints", "recover_motion", "depths"]


def constraints(
    Mhat: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]
) -> tuple[Float[Array, "2*F+1 6"], Float[Array, " 2*F+1"]]:
    """Eqs. (56)-(58): ``|m_f|^2 = |n_f|^2``, ``m_f . n_f = 0`` and ``|m_1| = 1``; ``(2F + 1, 6)``.

    ``T`` is not used (kept for a uniform signature).
    """
    del T
    F = Mhat.shape[0] // 2
    m, n = Mhat[:F], Mhat[F:]
    C = jnp.concatenate(
        [quadratic_rows(m, m) - quadratic_rows(n, n), quadratic_rows(m, n), quadratic_rows(m[:1], m[:1])],
        axis=0,
    )
    dtype = Mhat.dtype
    b = jnp.concatenate([jnp.zeros((2 * F,), dtype), jnp.ones((1,), dtype)])
    return C, b


def depths(M: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]) -> Float[Array, " F"]:
    """Eq. (55): ``z_f = 1 / sqrt((|m_f|^2 + |n_f|^2) / 2)``, the mean of its two estimates of 1/z_f^2."""
    del T
    F = M.shape[0] // 2
    inv_z2 = 0.5 * (jnp.sum(M[:F] ** 2, axis=-1) + jnp.sum(M[F:] ** 2, axis=-1))
    ok = inv_z2 > 0
    return jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, inv_z2, 1.0)), 1.0)


def recover_motion(
    M: Float[Array, "2*F 3"], T: Float[Array, " 2*F"]
) -> tuple[Float[Array, "F 3 3"], Float[Array, " F"]]:
    """Eq. (59): ``i_f = m_f / |m_f|``, ``j_f = n_f / |n_f|``, then the closest orthonormal pair.

    Returns:
        ``(rotations (F, 3, 3), depths (F,))`` with the depths of eq. (55).
    """
    F = M.shape[0] // 2
    m, n = M[:F], M[F:]
    nm, nn = safe_norm(m), safe_norm(n)
    tiny = jnp.finfo(M.dtype).tiny
    a = m / jnp.where(nm > tiny, nm, 1.0)[:, None]
    b = n / jnp.where(nn > tiny, nn, 1.0)[:, None]
    i, j = jax.vmap(nearest_orthonormal_pair)(a, b)
    k = jnp.cross(i, j)
    return jnp.stack([i, j, k], axis=1), depths(M, T)
