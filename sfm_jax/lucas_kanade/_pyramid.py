"""Image pyramids, derivatives and window sampling for the Lucas-Kanade tracker.

All functions are pure JAX on ``(H, W)`` arrays of intensities in [0, 1]; pixel ``(u, v)`` is the centre of
``image[v, u]`` (0-based, u to the right, v down).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["separable_filter", "pyr_down", "pyramid", "scharr", "pad", "window_patch", "sample_points"]

_BINOMIAL = (1.0, 4.0, 6.0, 4.0, 1.0)


def _reflect101(img: jax.Array, m: int) -> jax.Array:
    return jnp.pad(img, m, mode="reflect")


def _total(terms) -> jax.Array:
    """The sum of a non-empty iterable of arrays."""
    it = iter(terms)
    out = next(it)
    for t in it:
        out = out + t
    return out


def separable_filter(img: jax.Array, kx, ky) -> jax.Array:
    """Separable correlation with odd taps ``kx`` (along u) and ``ky`` (along v); border reflect-101."""
    rx, ry = len(kx) // 2, len(ky) // 2
    h, w = img.shape
    p = jnp.pad(img, ((ry, ry), (rx, rx)), mode="reflect")
    row = _total(float(k) * p[:, i : i + w] for i, k in enumerate(kx) if k != 0.0)
    return _total(float(k) * row[j : j + h, :] for j, k in enumerate(ky) if k != 0.0)


def pyr_down(img: jax.Array) -> jax.Array:
    """Blur with the 5-tap binomial kernel [1 4 6 4 1]/16 and keep every other pixel (Burt & Adelson).

    Output size ``((H + 1) // 2, (W + 1) // 2)``; pixel ``(u, v)`` of the output is at ``(2u, 2v)`` of the
    input, the convention of Bouguet's pyramidal tracker (p^L = p / 2^L). Border reflect-101. Only the
    kept pixels are filtered.
    """
    h, w = img.shape
    ho, wo = (h + 1) // 2, (w + 1) // 2
    p = jnp.pad(img, 2, mode="reflect")
    k = tuple(c / 16.0 for c in _BINOMIAL)
    row = _total(k[i] * p[:, i : i + 2 * wo - 1 : 2] for i in range(5))
    return _total(k[j] * row[j : j + 2 * ho - 1 : 2, :] for j in range(5))


def pyramid(img: jax.Array, levels: int) -> list[jax.Array]:
    """``[img, pyr_down(img), ...]``: ``levels + 1`` images (``levels`` is the number of coarser ones)."""
    out = [img]
    for _ in range(levels):
        out.append(pyr_down(out[-1]))
    return out


def scharr(img: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Image derivatives ``(dI/du, dI/dv)`` per pixel with the 3x3 Scharr operator (Scharr 3x3)."""
    d = (-0.5, 0.0, 0.5)
    s = (3.0 / 16.0, 10.0 / 16.0, 3.0 / 16.0)
    return separable_filter(img, d, s), separable_filter(img, s, d)


def pad(img: jax.Array, margin: int) -> jax.Array:
    """Pad the last two axes by ``margin`` with edge replication (sampling outside the image is defined)."""
    widths = [(0, 0)] * (img.ndim - 2) + [(margin, margin), (margin, margin)]
    return jnp.pad(img, widths, mode="edge")


def window_patch_with_gradient(padded: jax.Array, margin: int, centre: jax.Array, win: int) -> jax.Array:
    """Like :func:`window_patch` on an image ``(H + 2m, W + 2m)``, with the Scharr derivatives of the window.

    The ``(win + 2)``-pixel window is sampled and differentiated in place: since all samples share one
    fractional offset, this equals sampling the Scharr derivative images (away from the image border).

    Returns:
        ``(3, win, win)``: intensity, dI/du, dI/dv.
    """
    p = window_patch(padded, margin, centre, win + 2)
    d0, d2 = -0.5, 0.5
    s0, s1 = 3.0 / 16.0, 10.0 / 16.0
    du = d0 * p[:, :-2] + d2 * p[:, 2:]
    gu = s0 * du[:-2] + s1 * du[1:-1] + s0 * du[2:]
    dv = d0 * p[:-2] + d2 * p[2:]
    gv = s0 * dv[:, :-2] + s1 * dv[:, 1:-1] + s0 * dv[:, 2:]
    return jnp.stack([p[1:-1, 1:-1], gu, gv])


def window_patch(
    padded: jax.Array,
    margin: int,
    centre: jax.Array,
    win: int,
    channels: int | None = None,
    column: int | jax.Array = 0,
) -> jax.Array:
    """Bilinear samples of a ``win x win`` window centred on ``centre = (u, v)``.

    The window pixels sit at ``centre + (i - (win - 1) / 2, j - (win - 1) / 2)``; all of them share one
    fractional offset, so the window is one ``(win + 1) x (win + 1)`` slice blended with four weights
    (Bouguet 2000, eq. for I(x, y) with integer offsets). ``padded`` is ``(..., H + 2 m, W + 2 m)`` from
    :func:`pad`; ``centre`` must keep the window inside it (callers clip). Differentiable in ``padded``
    and ``centre``. With ``channels``, only the first ``channels`` entries of ``padded``'s leading axis are
    sampled (``padded`` must then be ``(C, H + 2m, W + 2m)``), without copying the rest. ``column`` (an
    integer, possibly traced) shifts the slice right by that many columns, for an image that starts there
    in a wider array (exact: the blend weights do not depend on it).

    Returns:
        ``(..., win, win)`` indexed ``[..., row (v), column (u)]``.
    """
    half = (win - 1) / 2.0
    base = centre - half + margin
    b0 = jnp.floor(base)
    frac = base - b0
    i0 = b0.astype(jnp.int32)
    lead = padded.shape[:-2]
    if channels is not None:
        lead = (channels,)
    start = (jnp.int32(0),) * len(lead) + (i0[1], i0[0] + jnp.asarray(column, jnp.int32))
    size = (*lead, win + 1, win + 1)
    p = jax.lax.dynamic_slice(padded, start, size)
    fu, fv = frac[0].astype(padded.dtype), frac[1].astype(padded.dtype)
    top = p[..., :-1, :-1] * (1 - fu) + p[..., :-1, 1:] * fu
    bot = p[..., 1:, :-1] * (1 - fu) + p[..., 1:, 1:] * fu
    return top * (1 - fv) + bot * fv


def sample_points(
    padded: jax.Array,
    margin: int,
    uv: jax.Array,
    column: int | jax.Array = 0,
    channels: int | None = None,
) -> jax.Array:
    """Bilinear samples of ``padded`` ``(C, H + 2m, W + 2m)`` at arbitrary points ``uv`` ``(..., 2)``.

    Returns ``(C, ...)`` (``(channels, ...)`` with ``channels``: only the first ones are sampled, from the
    array as it is, without a copy of them). Points are clipped to the padded area. ``column`` (an
    integer, possibly traced): the image starts that many columns to the right in ``padded`` (as in
    :func:`window_patch`).
    """
    c, hp, wp = padded.shape
    c_out = c if channels is None else channels
    column = jnp.asarray(column, jnp.int32)
    u = jnp.clip(uv[..., 0] + margin, 0.0, (wp - column).astype(uv.dtype) - 1.001)
    v = jnp.clip(uv[..., 1] + margin, 0.0, hp - 1.001)
    u0, v0 = jnp.floor(u), jnp.floor(v)
    fu, fv = u - u0, v - v0
    iu, iv = u0.astype(jnp.int32), v0.astype(jnp.int32)
    flat = padded.reshape(c * hp * wp)
    idx = (iv * wp + iu + column).reshape(-1)
    chan = (jnp.arange(c_out, dtype=jnp.int32) * (hp * wp))[:, None]

    def take(k):
        return jnp.take(flat, chan + (idx + k)[None], axis=0, mode="clip").reshape((c_out, *iu.shape))

    a, b, cc, d = take(0), take(1), take(wp), take(wp + 1)
    fu, fv = fu[None].astype(padded.dtype), fv[None].astype(padded.dtype)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (cc * (1 - fu) + d * fu) * fv
