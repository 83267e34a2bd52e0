"""Batched algebra on the small per-observation blocks (written element-wise for XLA:CPU) and camera sums."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._observation_layout import Layout


def seg(x, idx, n, sorted_=False):
    return jax.ops.segment_sum(x, idx, n, indices_are_sorted=sorted_)


def _triu(d):
    return [(x, y) for x in range(d) for y in range(x, d)]


def unpack_sym(m, d):
    """``(..., d, d)`` symmetric matrices from their packed upper triangles ``(..., d (d + 1) / 2)``."""
    pos = {k: i for i, k in enumerate(_triu(d))}
    idx = np.array([[pos[(min(x, y), max(x, y))] for y in range(d)] for x in range(d)])
    return m[..., idx]


def outer_sym(a, b=None):
    """Packed upper triangle of ``a_i^T a_i`` ``(N, d (d + 1) / 2)`` for ``a`` ``(N, 2, d)``."""
    d = a.shape[-1]
    if d == 0:
        return jnp.zeros((a.shape[0], 0), a.dtype)
    return jnp.stack([a[:, 0, x] * a[:, 0, y] + a[:, 1, x] * a[:, 1, y] for x, y in _triu(d)], axis=-1)


def mat_mul_t_sym(a, b):
    """Packed upper triangle of ``a_n b_n^T`` for ``a``, ``b`` ``(n, p, k)`` whose product is symmetric."""
    p = a.shape[1]
    return jnp.stack(
        [_sum([a[:, x, k] * b[:, y, k] for k in range(a.shape[2])]) for x, y in _triu(p)], axis=-1
    )


def outer(a, b):
    """``a_i^T b_i`` ``(N, da, db)`` for ``a`` ``(N, 2, da)``, ``b`` ``(N, 2, db)``, written element-wise."""
    return a[:, 0, :, None] * b[:, 0, None, :] + a[:, 1, :, None] * b[:, 1, None, :]


def _sum(terms):
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def apply(J, x):
    """``J_i x_i`` ``(N, 2)`` for ``J`` ``(N, 2, d)``, ``x`` ``(N, d)``.

    Explicit sums: XLA:CPU fuses element-wise sums far better than reductions over small axes.
    """
    if J.shape[-1] == 0:
        return jnp.zeros(J.shape[:2], J.dtype)
    return _sum([J[:, :, d] * x[:, None, d] for d in range(J.shape[-1])])


def mat_mul(a, b):
    """``a_n b_n`` for ``a`` ``(n, p, k)``, ``b`` ``(n, k, q)`` as an explicit sum over ``k``."""
    return _sum([a[:, :, k, None] * b[:, None, k, :] for k in range(a.shape[2])])


def mat_mul_t(a, b):
    """``a_n b_n^T`` for ``a`` ``(n, p, k)``, ``b`` ``(n, q, k)``."""
    return _sum([a[:, :, None, k] * b[:, None, :, k] for k in range(a.shape[2])])


def apply_t(J, e):
    """``J_i^T e_i`` ``(N, d)``."""
    return J[:, 0, :] * e[:, 0, None] + J[:, 1, :] * e[:, 1, None]


def bmv(M, x):
    """``M_n x_n`` for ``M`` ``(n, a, b)``, ``x`` ``(n, b)``, element-wise."""
    if M.shape[-1] == 0:
        return jnp.zeros(M.shape[:2], M.dtype)
    return _sum([M[:, :, b] * x[:, None, b] for b in range(M.shape[-1])])


def pad_rows(x):
    """``x`` with one zero row appended (the target of padding indices)."""
    return jnp.concatenate([x, jnp.zeros((1,) + x.shape[1:], x.dtype)], axis=0)


def camera_gram(a, b, lay: Layout):
    """``sum_{i in c} a_i^T b_i`` ``(C, da, db)`` for ``a`` ``(N, r, da)``, ``b`` ``(N, r, db)``.

    One batched product per bucket of cameras with similar observation counts (``lay.cam_tabs``). Only ``b``
    gets the zero row that the tables' padding entries index (XLA writes it where it computes ``b``, an
    operand formed for this product); ``a`` (e.g. the Jacobian blocks themselves) is read as it is, the
    padding index clamped to its last row, whose product with the zero row is zero: no padded copy of
    ``a`` in the program's memory.
    """
    r = a.shape[1]
    bp = pad_rows(b)
    out = jnp.zeros((lay.num_cameras, a.shape[-1], b.shape[-1]), jnp.result_type(a, b))
    for cams, tab in lay.cam_tabs:
        B, m = tab.shape
        ga = a.at[tab].get(mode="clip").reshape(B, m * r, a.shape[-1])
        gb = bp[tab].reshape(B, m * r, b.shape[-1])
        out = out.at[cams].set(jnp.einsum("cja,cjb->cab", ga, gb), unique_indices=True)
    return out


def chol_inv(A):
    L = jnp.linalg.cholesky(A)
    eye = jnp.broadcast_to(jnp.eye(A.shape[-1], dtype=A.dtype), A.shape)
    return jax.scipy.linalg.cho_solve((L, True), eye)


def add_diag(M, d):
    """``M + diag(d)`` for batches ``M`` ``(..., k, k)``, ``d`` ``(..., k)``."""
    eye = jnp.broadcast_to(jnp.eye(M.shape[-1], dtype=M.dtype), M.shape)
    return M + d[..., :, None] * eye


def inv_sym3(B):
    """Inverse of symmetric ``(..., 3, 3)`` matrices by the adjugate, written component-wise."""
    a, b, c = B[..., 0, 0], B[..., 0, 1], B[..., 0, 2]
    d, e = B[..., 1, 1], B[..., 1, 2]
    f = B[..., 2, 2]
    A00 = d * f - e * e
    A01 = c * e - b * f
    A02 = b * e - c * d
    A11 = a * f - c * c
    A12 = b * c - a * e
    A22 = a * d - b * b
    det = a * A00 + b * A01 + c * A02
    r = 1.0 / det
    row0 = jnp.stack([A00, A01, A02], axis=-1)
    row1 = jnp.stack([A01, A11, A12], axis=-1)
    row2 = jnp.stack([A02, A12, A22], axis=-1)
    return jnp.stack([row0, row1, row2], axis=-2) * r[..., None, None]
