"""Image windows of a sequence and their affine alignment with gain and bias (the search kernel).

Frames are kept as padded gradient stacks ``(3, H + 2m, W + 2m)`` (intensity, dI/du, dI/dv; the tracker's
layout, ``sfm_jax.tracking``). :func:`sample_windows` takes the windows ``(N, 3, w, w)`` of observations
in their frames, affinely warped and with their derivatives in window coordinates; :func:`align_affine`
aligns such templates to a frame with the tracker's own kernel,
:func:`sfm_jax.lucas_kanade.affine_align` (Shi & Tomasi's dissimilarity check, CVPR 1994, eq. 7 with a
gain and a bias, solved inverse compositionally: Baker & Matthews 2004, section 3.2), and returns the
aligned positions with the normalised cross-correlation of the aligned windows.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..lucas_kanade import affine_align, affine_template, gradient_stack, sample_points

__all__ = ["frame_stacks", "sample_windows", "normalize_windows", "align_affine", "pad_rows", "CHUNK"]


@functools.partial(jax.jit, static_argnames=("margin",))
def _stacks(frames, margin):
    return jax.vmap(lambda im: gradient_stack(im, margin))(frames)


def frame_stacks(frames: np.ndarray, margin: int) -> jax.Array:
    """``(F, 3, H + 2m, W + 2m)`` float32 stacks of frames ``(F, H, W)`` (uint8 or float in [0, 1])."""
    f = np.asarray(frames)
    f = f.astype(np.float32) / 255.0 if f.dtype == np.uint8 else f.astype(np.float32)
    return _stacks(jnp.asarray(f), margin)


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


def _offsets(w, dtype):
    off = jnp.arange(w, dtype=dtype) - (w - 1) / 2.0
    wv, wu = jnp.meshgrid(off, off, indexing="ij")
    return wu.reshape(1, -1), wv.reshape(1, -1)


@functools.partial(jax.jit, static_argnames=("margin", "window"))
def _windows(stack, q, D, *, margin, window):
    n = q.shape[0]
    wu, wv = _offsets(window, q.dtype)
    xu = q[:, 0:1] + (1 + D[:, 0:1]) * wu + D[:, 1:2] * wv
    xv = q[:, 1:2] + D[:, 2:3] * wu + (1 + D[:, 3:4]) * wv
    i, ju, jv = sample_points(stack, margin, jnp.stack([xu, xv], axis=-1))  # each (N, w*w)
    # the derivatives of T(w) = J(q + (I + D) w) with respect to the window coordinates w
    tu = ju * (1 + D[:, 0:1]) + jv * D[:, 2:3]
    tv = ju * D[:, 1:2] + jv * (1 + D[:, 3:4])
    return jnp.stack([i, tu, tv], axis=1).reshape(n, 3, window, window)


def sample_windows(
    stacks: jax.Array,
    frames: np.ndarray,
    q: np.ndarray,
    D: np.ndarray | None = None,
    *,
    margin: int,
    window: int,
) -> np.ndarray:
    """``(N, 3, w, w)`` float32 windows of observations: frame ``frames[i]`` at ``q[i]`` warped by ``D[i]``.

    Args:
        stacks: ``(F, 3, H + 2m, W + 2m)`` frame stacks (:func:`frame_stacks`).
        frames: ``(N,)`` int, the frame of each window.
        q: ``(N, 2)`` window centres (pixels).
        D: ``(N, 4)`` affine parts (row-major 2 x 2; default 0): the window pixel ``w`` is sampled at
            ``q + (I + D) w``.
        margin: the stacks' padding.
        window: the window side in pixels.

    Returns:
        Intensity and its derivatives with respect to the window coordinates (u, then v).
    """
    frames = np.asarray(frames)
    q = np.asarray(q, np.float32)
    D = np.zeros((len(q), 4), np.float32) if D is None else np.asarray(D, np.float32)
    out = np.zeros((len(q), 3, window, window), np.float32)
    for g in np.unique(frames):
        rows = np.nonzero(frames == g)[0]
        for s in _chunks(len(rows)):
            r = rows[s]
            got = _windows(
                stacks[g],
                jnp.asarray(pad_rows(q[r], CHUNK)),
                jnp.asarray(pad_rows(D[r], CHUNK)),
                margin=margin,
                window=window,
            )
            out[r] = np.asarray(got)[: len(r)]
    return out


def normalize_windows(t: np.ndarray) -> np.ndarray:
    """Windows ``(N, 3, w, w)`` with zero-mean intensity, all channels scaled to unit intensity norm."""
    c = t.copy()
    c[:, 0] -= c[:, 0].mean(axis=(1, 2), keepdims=True)
    norm = np.linalg.norm(c[:, 0].reshape(len(c), -1), axis=1)
    return c / np.maximum(norm, 1e-12)[:, None, None, None]


@functools.partial(jax.jit, static_argnames=("margin", "iterations"))
def _align(template, stack, q, D, *, margin, iterations):
    inverse = affine_template(template)
    dis, D, e = affine_align(template, inverse, stack, q, D, margin=margin, iterations=iterations)
    ncc = jnp.where(dis < 1.0, jnp.sqrt(jnp.clip(1.0 - dis * dis, 0.0, 1.0)), 0.0)
    return q + e, D, ncc


def align_affine(
    template: np.ndarray,
    stack: jax.Array,
    q: np.ndarray,
    D: np.ndarray | None = None,
    *,
    margin: int,
    iterations: int = 10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Align templates ``(N, 3, w, w)`` (:func:`sample_windows`) to one frame's stack, started at ``q``.

    ``iterations`` inverse-compositional Gauss-Newton steps of :func:`sfm_jax.lucas_kanade.affine_align` on
    ``J(q + e + (I + D) w) = gain T(w) + bias`` over ``D`` (2 x 2, row-major, clipped to +-0.5, started at
    ``D`` ``(N, 4)``, default 0), the shift ``e`` (clipped to half the window), gain and bias.

    Returns:
        ``(positions (N, 2), D (N, 4), ncc (N,))``: the aligned window centres, the affine parts and the
        normalised cross-correlation of the aligned windows (1 for a perfect match, 0 for none or a
        negative one).
    """
    n = len(q)
    q = np.asarray(q, np.float32)
    template = np.asarray(template, np.float32)
    D = np.zeros((n, 4), np.float32) if D is None else np.asarray(D, np.float32)
    pos, Dn, ncc = np.zeros((n, 2)), np.zeros((n, 4), np.float32), np.zeros(n, np.float32)
    for s in _chunks(n):
        k = s.stop - s.start
        out = _align(
            jnp.asarray(pad_rows(template[s], CHUNK)),
            stack,
            jnp.asarray(pad_rows(q[s], CHUNK)),
            jnp.asarray(pad_rows(D[s], CHUNK)),
            margin=margin,
            iterations=iterations,
        )
        pos[s], Dn[s], ncc[s] = (np.asarray(a)[:k] for a in out)
    return pos, Dn, ncc
