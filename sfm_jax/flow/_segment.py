"""Region growing of a dense flow field into planar patches (Kanatani 1987, section 2)."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, ScalarLike

from .._results import RESULTS
from ._fit import design_rows, fit, solve_normal
from ._safe import real_dtype
from ._types import FlowParameters

__all__ = ["Segmentation", "grow_region", "segment"]


def _check_grid(fn: str, xy, uv):
    xy = jnp.asarray(xy)
    uv = jnp.asarray(uv)
    if xy.ndim != 3 or xy.shape[-1] != 2 or uv.shape != xy.shape or xy.shape[0] < 2 or xy.shape[1] < 2:
        raise ValueError(
            f"`{fn}(xy=..., uv=...)` must both be dense grids of shape (H, W, 2) with H, W >= 2; got xy "
            f"{xy.shape} and uv {uv.shape}"
        )
    dt = jnp.result_type(xy.dtype, uv.dtype, float)
    return xy.astype(dt), uv.astype(dt)


def _dilate(mask):
    """4-neighbour dilation of a boolean (H, W) mask."""
    f = jnp.zeros_like(mask)
    down = f.at[1:].set(mask[:-1])
    up = f.at[:-1].set(mask[1:])
    right = f.at[:, 1:].set(mask[:, :-1])
    left = f.at[:, :-1].set(mask[:, 1:])
    return mask | up | down | left | right


class _GrowState(eqx.Module):
    mask: jax.Array
    N: jax.Array
    b: jax.Array
    theta: jax.Array
    done: jax.Array
    steps: jax.Array


@functools.partial(jax.jit, static_argnames=("max_steps",))
def grow_region(
    xy: Float[ArrayLike, "H W 2"],
    uv: Float[ArrayLike, "H W 2"],
    seed: Bool[ArrayLike, "H W"],
    threshold: ScalarLike,
    *,
    available: Bool[ArrayLike, "H W"] | None = None,
    max_steps: int | None = None,
) -> Bool[Array, "H W"]:
    """Grow a planar patch from a seed region, one point at a time (Kanatani 1987, section 2).

    Algorithm: fit eq. (2.2) to the current region; among the 4-neighbours of the region that are still
    available, take the one whose velocity the current fit predicts best; refit with it; accept it if the
    refit's rms residual sqrt(M / 2n) stays at or below ``threshold``, else stop (the best candidate
    failing means the patch has reached its boundary). Stops also when no candidate is left or after
    ``max_steps`` additions. The normal equations are updated incrementally (one 8x8 solve per step).

    The result is a boolean mask (discrete, so not differentiated: the velocities enter through
    ``stop_gradient``; refit with ``fit(xy, uv, weights=mask)`` for differentiable parameters).

    Args:
        xy: ``(H, W, 2)`` image coordinates of the grid.
        uv: ``(H, W, 2)`` dense flow.
        seed: ``(H, W)`` boolean initial region (at least 4 non-collinear points, e.g. a 3x3 window).
        threshold: rms residual per velocity component (velocity units) that ends the growth.
        available: optional ``(H, W)`` boolean, the points the region may take (default all).
        max_steps: static bound on the number of additions (default H * W).

    Returns:
        ``(H, W)`` boolean mask of the grown patch (including the seed).
    """
    xy, uv = _check_grid("grow_region", xy, uv)
    H, W = xy.shape[:2]
    seed = jnp.asarray(seed, bool)
    if seed.shape != (H, W):
        raise ValueError(f"`grow_region(seed=...)` must have shape {(H, W)}; got {seed.shape}")
    avail = jnp.ones((H, W), bool) if available is None else jnp.asarray(available, bool)
    if avail.shape != (H, W):
        raise ValueError(f"`grow_region(available=...)` must have shape {(H, W)}; got {avail.shape}")
    steps_max = H * W if max_steps is None else int(max_steps)
    xy = jax.lax.stop_gradient(xy)
    uv = jax.lax.stop_gradient(uv)
    dt = real_dtype(xy)
    thr = jnp.asarray(threshold, dt)
    Ju, Jv = design_rows(xy)  # (H, W, 8)
    Ni = jnp.einsum("hwi,hwj->hwij", Ju, Ju) + jnp.einsum("hwi,hwj->hwij", Jv, Jv)
    bi = Ju * uv[..., :1] + Jv * uv[..., 1:]
    finite = jnp.all(jnp.isfinite(uv), -1) & jnp.all(jnp.isfinite(xy), -1)
    avail = avail & finite

    def err(theta):
        pu = Ju @ theta
        pv = Jv @ theta
        return (pu - uv[..., 0]) ** 2 + (pv - uv[..., 1]) ** 2

    mask0 = seed & finite
    N0 = jnp.einsum("hw,hwij->ij", mask0.astype(dt), Ni)
    b0 = jnp.einsum("hw,hwi->i", mask0.astype(dt), bi)
    theta0, _ = solve_normal(N0, b0)
    state = _GrowState(mask0, N0, b0, theta0, jnp.asarray(False), jnp.asarray(0))

    def cond(s):
        return ~s.done & (s.steps < steps_max)

    def body(s):
        cand = _dilate(s.mask) & ~s.mask & avail
        e = jnp.where(cand, err(s.theta), jnp.inf)
        k = jnp.argmin(e.reshape(-1))
        i, j = k // W, k % W
        has = jnp.isfinite(e.reshape(-1)[k])
        N1 = s.N + Ni[i, j]
        b1 = s.b + bi[i, j]
        theta1, _ = solve_normal(N1, b1)
        mask1 = s.mask.at[i, j].set(True)
        n1 = jnp.sum(mask1)
        M1 = jnp.sum(jnp.where(mask1, err(theta1), 0.0))
        ok = has & (M1 <= thr * thr * 2 * n1)
        return _GrowState(
            jnp.where(ok, mask1, s.mask),
            jnp.where(ok, N1, s.N),
            jnp.where(ok, b1, s.b),
            jnp.where(ok, theta1, s.theta),
            ~ok,
            s.steps + 1,
        )

    return jax.lax.while_loop(cond, body, state).mask


class Segmentation(eqx.Module):
    """Planar patches of a dense flow field found by :func:`segment`."""

    labels: jax.Array
    """``(H, W)`` int32: the patch index of each grid point, -1 where no patch took it."""
    params: FlowParameters
    """Flow parameters of each patch (fields with a leading axis of ``max_regions``), refit by
    :func:`fit` on the patch (differentiable with respect to the flow for fixed labels)."""
    residual: jax.Array
    """``(max_regions,)`` planarity criterion M of each patch."""
    rms: jax.Array
    """``(max_regions,)`` rms residual per velocity component of each patch."""
    size: jax.Array
    """``(max_regions,)`` number of grid points in each patch (0 for unused slots)."""
    result: RESULTS
    """``(max_regions,)``: the patch fit's result; ``insufficient_data`` for unused slots."""


@functools.partial(jax.jit, static_argnames=("max_regions", "window", "min_size"))
def segment(
    xy: Float[ArrayLike, "H W 2"],
    uv: Float[ArrayLike, "H W 2"],
    threshold: ScalarLike,
    *,
    max_regions: int = 4,
    window: int = 3,
    min_size: int | None = None,
) -> Segmentation:
    """Segment a dense flow field into planar patches by repeated region growing (section 2).

    Algorithm: (1) fit eq. (2.2) on every ``window`` x ``window`` neighbourhood and use its rms residual as
    the seed quality of its centre; (2) for each of ``max_regions`` patches, take the available point whose
    whole window is available and has the smallest local rms (if that rms is below ``threshold``), seed
    the patch with the window and grow it with :func:`grow_region`; the grown points become unavailable.
    Patches smaller than ``min_size`` (default ``window**2 + 1``) are released. Kanatani notes the result
    may depend on the order of the additions and on noise; the exact boundaries follow from adjacency
    (:func:`adjacency`).

    Args:
        xy: ``(H, W, 2)`` image coordinates of the grid.
        uv: ``(H, W, 2)`` dense flow.
        threshold: rms residual per velocity component that bounds every patch.
        max_regions: static number of patches to look for.
        window: static odd seed-window size (>= 3: 9 points for 8 unknowns).
        min_size: smallest accepted patch.

    Returns:
        A :class:`Segmentation`.
    """
    xy, uv = _check_grid("segment", xy, uv)
    if not isinstance(window, int) or window < 3 or window % 2 == 0:
        raise ValueError(f"`segment(window=...)` must be an odd int >= 3; got {window!r}")
    if not isinstance(max_regions, int) or max_regions < 1:
        raise ValueError(f"`segment(max_regions=...)` must be a positive int; got {max_regions!r}")
    H, W = xy.shape[:2]
    if H < window or W < window:
        raise ValueError(f"`segment(xy=...)` grid {(H, W)} must be at least window x window = {window}")
    min_size = window * window + 1 if min_size is None else int(min_size)
    dt = real_dtype(xy)
    xs, us = jax.lax.stop_gradient(xy), jax.lax.stop_gradient(uv)
    h = window // 2
    offs = [(di, dj) for di in range(-h, h + 1) for dj in range(-h, h + 1)]

    def shifted(a, di, dj, fill):
        pad = [(h, h), (h, h)] + [(0, 0)] * (a.ndim - 2)
        ap = jnp.pad(a, pad, constant_values=fill)
        return ap[h + di : h + di + H, h + dj : h + dj + W]

    inside = jnp.stack([shifted(jnp.ones((H, W), bool), di, dj, False) for di, dj in offs], axis=-1)
    wxy = jnp.stack([shifted(xs, di, dj, 0.0) for di, dj in offs], axis=-2)  # (H, W, k, 2)
    wuv = jnp.stack([shifted(us, di, dj, 0.0) for di, dj in offs], axis=-2)
    local = jax.vmap(jax.vmap(lambda a, b, m: fit(a, b, m.astype(dt), throw=False)))(wxy, wuv, inside)
    ok_local = (local.result == RESULTS.successful) & jnp.all(inside, -1)
    quality = jnp.where(ok_local & jnp.isfinite(local.rms), local.rms, jnp.inf)
    ii, jj = jnp.meshgrid(jnp.arange(H), jnp.arange(W), indexing="ij")

    def one_region(labels, k):
        avail = labels < 0
        win_avail = jnp.all(jnp.stack([shifted(avail, di, dj, False) for di, dj in offs], -1), -1)
        qual = jnp.where(win_avail, quality, jnp.inf)
        c = jnp.argmin(qual.reshape(-1))
        ci, cj = c // W, c % W
        good = qual.reshape(-1)[c] <= threshold
        seed = (jnp.abs(ii - ci) <= h) & (jnp.abs(jj - cj) <= h) & good
        mask = grow_region(xs, us, seed, threshold, available=avail)
        mask = mask & good
        keep = jnp.sum(mask) >= min_size
        mask = mask & keep
        return jnp.where(mask, k, labels).astype(jnp.int32), None

    labels, _ = jax.lax.scan(
        one_region, -jnp.ones((H, W), jnp.int32), jnp.arange(max_regions, dtype=jnp.int32)
    )
    masks = labels[None] == jnp.arange(max_regions)[:, None, None]
    fits = jax.vmap(lambda m: fit(xy, uv, m.astype(dt), throw=False))(masks)
    size = jnp.sum(masks, axis=(1, 2))
    result = jax.vmap(lambda n, r: RESULTS.where(n > 0, r, RESULTS.insufficient_data))(size, fits.result)
    return Segmentation(labels, fits.params, fits.residual, fits.rms, size, result)
