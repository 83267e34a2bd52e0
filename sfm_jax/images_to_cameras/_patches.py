"""Image patches of a sequence and their affine alignment with gain and bias (the search kernel).

Frames are kept as padded gradient stacks ``(3, H + 2m, W + 2m)`` (intensity, dI/du, dI/dv; the tracker's
layout, ``sfm_jax.tracking``). :func:`align_affine` aligns a template window to a frame by Gauss-Newton on
the warp ``x = q + e + (I + D) w`` with a gain and a bias, the model of Shi & Tomasi's dissimilarity check
(CVPR 1994, eq. 7 with the photometric terms of Jin, Favaro & Soatto 2001) that the tracker runs, and returns
the aligned position ``q + e`` with the normalised cross-correlation of the aligned windows.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..lucas_kanade import gradient_stack, sample_points, window_patch

__all__ = ["frame_stacks", "extract_patches", "align_affine", "pad_rows", "CHUNK"]


@functools.partial(jax.jit, static_argnames=("margin",))
def _stacks(frames, margin):
    return jax.vmap(lambda im: gradient_stack(im, margin))(frames)


def frame_stacks(frames: np.ndarray, margin: int) -> jax.Array:
    """``(F, 3, H + 2m, W + 2m)`` float32 stacks of frames ``(F, H, W)`` (uint8 or float in [0, 1])."""
    f = np.asarray(frames)
    f = f.astype(np.float32) / 255.0 if f.dtype == np.uint8 else f.astype(np.float32)
    return _stacks(jnp.asarray(f), margin)


@functools.partial(jax.jit, static_argnames=("margin", "window"))
def _patches(stack, q, *, margin, window):
    lim = margin - (window + 1) / 2.0
    h, w = stack.shape[1] - 2 * margin, stack.shape[2] - 2 * margin
    q = jnp.stack([jnp.clip(q[:, 0], -lim, w - 1 + lim), jnp.clip(q[:, 1], -lim, h - 1 + lim)], -1)
    return jax.vmap(lambda p: window_patch(stack, margin, p, window, channels=1)[0])(q)


def pad_rows(a: np.ndarray, n: int, fill=0.0) -> np.ndarray:
    """``a`` padded along its first axis to ``n`` rows (so that jitted calls share compilations)."""
    out = np.full((n, *a.shape[1:]), fill, a.dtype)
    out[: len(a)] = a
    return out


CHUNK = 512
"""Rows per compiled call: batches are cut into (padded) chunks of this size, so that one compilation
serves every batch."""


def _chunks(n: int):
    return [slice(i, min(i + CHUNK, n)) for i in range(0, n, CHUNK)]


def extract_patches(stack: jax.Array, q: np.ndarray, *, margin: int, window: int) -> np.ndarray:
    """``(N, window, window)`` float32 intensity windows of one frame's stack centred at ``q`` ``(N, 2)``."""
    q = np.asarray(q, np.float32)
    out = np.zeros((len(q), window, window), np.float32)
    for s in _chunks(len(q)):
        qp = jnp.asarray(pad_rows(q[s], CHUNK))
        out[s] = np.asarray(_patches(stack, qp, margin=margin, window=window))[: s.stop - s.start]
    return out


@functools.partial(jax.jit, static_argnames=("margin", "iterations", "max_shift"))
def _align(template, stack, q, D, *, margin, iterations, max_shift):
    n, w, _ = template.shape
    dtype = q.dtype
    half = (w - 1) / 2.0
    off = jnp.arange(w, dtype=dtype) - half
    wv, wu = jnp.meshgrid(off, off, indexing="ij")
    wu, wv = wu.reshape(1, -1), wv.reshape(1, -1)
    T = template.reshape(n, -1)

    def warp(D, e):
        xu = q[:, 0:1] + e[:, 0:1] + (1 + D[:, 0:1]) * wu + D[:, 1:2] * wv
        xv = q[:, 1:2] + e[:, 1:2] + D[:, 2:3] * wu + (1 + D[:, 3:4]) * wv
        return jnp.stack([xu, xv], axis=-1)

    def step(state, _):
        D, e = state
        s = sample_points(stack, margin, warp(D, e))  # (3, N, w*w)
        Jx, Ju, Jv = s[0], s[1], s[2]
        A = jnp.stack([Ju * wu, Ju * wv, Jv * wu, Jv * wv, Ju, Jv, -T, -jnp.ones_like(T)], axis=-1)
        N = jnp.einsum("npi,npj->nij", A, A)
        b = jnp.einsum("npi,np->ni", A, -Jx)
        tr = jnp.trace(N, axis1=1, axis2=2)[:, None, None]
        N = N + (1e-6 * tr + 1e-12) * jnp.eye(8, dtype=dtype)[None]
        x = jnp.linalg.solve(N, b[..., None])[..., 0]
        D = jnp.clip(D + x[:, :4], -0.5, 0.5)
        e = jnp.clip(e + x[:, 4:6], -max_shift, max_shift)
        return (D, e), None

    (D, e), _ = jax.lax.scan(step, (D, jnp.zeros((n, 2), dtype)), None, length=iterations)
    Jx = sample_points(stack[:1], margin, warp(D, e))[0]
    Jc = Jx - jnp.mean(Jx, axis=1, keepdims=True)
    Tc = T - jnp.mean(T, axis=1, keepdims=True)
    num = jnp.sum(Jc * Tc, axis=1)
    den = jnp.sqrt(jnp.sum(Jc * Jc, axis=1) * jnp.sum(Tc * Tc, axis=1))
    ok = den > 1e-12
    ncc = jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
    z = Jc / jnp.maximum(jnp.linalg.norm(Jc, axis=1, keepdims=True), 1e-12)
    return q + e, D, ncc, z.reshape(n, w, w)


def align_affine(
    template: np.ndarray,
    stack: jax.Array,
    q: np.ndarray,
    D: np.ndarray | None = None,
    *,
    margin: int,
    iterations: int = 10,
    max_shift: float = 4.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Align templates ``(N, w, w)`` to one frame's stack, started at ``q`` ``(N, 2)`` pixels.

    Gauss-Newton on ``J(q + e + (I + D) w) = gain T(w) + bias`` over ``D`` (2 x 2, row-major, clipped to
    +-0.5), ``e`` (clipped to ``max_shift`` pixels), gain and bias.

    Returns:
        ``(positions (N, 2), D (N, 4), ncc (N,), patches (N, w, w))``: the aligned window centres, the
        affine parts, the normalised cross-correlation of the aligned windows (1 for a perfect match) and
        the aligned windows of the frame, zero-mean and of unit norm.
    """
    n, w = len(q), template.shape[-1]
    q = np.asarray(q, np.float32)
    template = np.asarray(template, np.float32)
    D = np.zeros((n, 4), np.float32) if D is None else np.asarray(D, np.float32)
    pos, Dn = np.zeros((n, 2)), np.zeros((n, 4), np.float32)
    ncc, z = np.zeros(n, np.float32), np.zeros((n, w, w), np.float32)
    for s in _chunks(n):
        k = s.stop - s.start
        out = _align(
            jnp.asarray(pad_rows(template[s], CHUNK)),
            stack,
            jnp.asarray(pad_rows(q[s], CHUNK)),
            jnp.asarray(pad_rows(D[s], CHUNK)),
            margin=margin,
            iterations=iterations,
            max_shift=float(max_shift),
        )
        pos[s], Dn[s], ncc[s], z[s] = (np.asarray(a)[:k] for a in out)
    return pos, Dn, ncc, z
