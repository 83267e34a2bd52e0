"""Dense optical flow of an image region by pyramidal Lucas-Kanade, for Kanatani's :func:`fit` (1987).

Kanatani's flow parameters are fitted to image velocities at many points of a planar patch; here the
velocities come from two images: a grid of points in the region is tracked from ``image0`` to ``image1``
(sfm_jax.tracking's pyramidal LK with a forward-backward check), and each displacement is reported at the
midpoint of the point and its match (the centred difference approximates the instantaneous flow there to
second order in the motion).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Real

from ..runtime import uses_compilation_cache

__all__ = ["FlowEstimate", "estimate"]


class FlowEstimate(eqx.Module):
    """Result of :func:`estimate`: image velocities on a grid, ready for ``fit(e.xy, e.uv, e.weights)``."""

    xy: jax.Array
    """``(N, 2)`` image coordinates of the velocities relative to the principal point, in pixels (x to the
    right, y down: Kanatani's x, y with the viewpoint at (0, 0, -f) and the scene at z > 0); the midpoint
    of each grid point and its match."""
    uv: jax.Array
    """``(N, 2)`` velocities in pixels per frame (the displacement from ``image0`` to ``image1``)."""
    weights: jax.Array
    """``(N,)`` 1 where the point was tracked and passed the checks, else 0 (``fit`` ignores those)."""
    pixels: jax.Array
    """``(N, 2)`` the grid points in ``image0`` (absolute pixel coordinates, 0-based centres)."""
    fb_error: jax.Array
    """``(N,)`` forward-backward error in pixels."""
    min_eigenvalue: jax.Array
    """``(N,)`` minimum eigenvalue per pixel of each window's gradient matrix (intensities in [0, 1])."""


def _as_image(x, name):
    a = jnp.asarray(x)
    if a.ndim != 2:
        raise ValueError(f"`estimate({name}=...)` must have shape (H, W); got {a.shape}")
    if a.dtype == jnp.uint8:
        return a.astype(jnp.float32) / 255.0
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise ValueError(f"`estimate({name}=...)` must be uint8 or float in [0, 1]; got {a.dtype}")
    return a


def _grid(h, w, region, step, border):
    if region is None:
        region = (0, 0, w - 1, h - 1)
    r = np.asarray(region)
    if r.shape == (h, w):
        mask = r.astype(bool)
    elif r.shape == (4,):
        u0, v0, u1, v1 = (float(x) for x in r)
        vv, uu = np.mgrid[0:h, 0:w]
        mask = (uu >= u0) & (uu <= u1) & (vv >= v0) & (vv <= v1)
    else:
        raise ValueError(
            f"`estimate(region=...)` must be None, a box (u0, v0, u1, v1) in pixels or an (H, W) bool mask; "
            f"got shape {r.shape}"
        )
    vv, uu = np.mgrid[border : h - border : step, border : w - border : step]
    keep = mask[vv, uu]
    pts = np.stack([uu[keep], vv[keep]], axis=-1).astype(np.float64)
    if len(pts) < 4:
        raise ValueError(
            f"`estimate(region=...)` holds {len(pts)} grid points (step {step}, border {border}); need >= 4"
        )
    return pts


@uses_compilation_cache
def estimate(
    image0: Real[ArrayLike, "H W"],
    image1: Real[ArrayLike, "H W"],
    *,
    region: tuple[float, float, float, float] | Bool[ArrayLike, "H W"] | None = None,
    step: int = 4,
    window: int = 15,
    levels: int = 2,
    iterations: int = 30,
    epsilon: float = 0.005,
    fb_threshold: float | None = 0.5,
    min_eigenvalue: float = 1e-5,
    principal_point: tuple[float, float] | None = None,
) -> FlowEstimate:
    """Dense Lucas-Kanade flow of a region between two images (for Kanatani's :func:`fit`).

    Args:
        image0: ``(H, W)`` first image, uint8 or float in [0, 1].
        image1: ``(H, W)`` second image.
        region: None (the whole image), a box ``(u0, v0, u1, v1)`` in pixels, or an ``(H, W)`` bool mask.
        step: grid spacing in pixels.
        window: LK window side in pixels.
        levels: pyramid levels above full resolution.
        iterations: LK steps per level at most.
        epsilon: convergence threshold on the step, pixels.
        fb_threshold: forward-backward check in pixels (None = off).
        min_eigenvalue: points whose window has less texture get weight 0.
        principal_point: ``(cx, cy)`` in pixels; default the image centre ``((W - 1) / 2, (H - 1) / 2)``.

    Returns:
        :class:`FlowEstimate`. Then ``fit(e.xy, e.uv, e.weights)`` and ``recover(fit.params, focal)``
        with the focal length in pixels.

    Raises:
        ValueError: images of different shapes, a bad region or too few grid points.
    """
    i0 = _as_image(image0, "image0")
    i1 = _as_image(image1, "image1")
    if i0.shape != i1.shape:
        raise ValueError(
            f"`estimate(image0=..., image1=...)` must have one shape; got {i0.shape} and {i1.shape}"
        )
    h, w = i0.shape
    dtype = jnp.result_type(i0.dtype, i1.dtype)
    pts = _grid(h, w, region, int(step), window // 2 + 1)
    pp = (
        ((w - 1) / 2.0, (h - 1) / 2.0)
        if principal_point is None
        else tuple(float(c) for c in principal_point)
    )
    return _estimate(
        i0.astype(dtype),
        i1.astype(dtype),
        jnp.asarray(pts, dtype),
        jnp.asarray(pp, dtype),
        window,
        levels,
        iterations,
        float(epsilon),
        fb_threshold,
        float(min_eigenvalue),
    )


@functools.partial(jax.jit, static_argnums=(4, 5, 6, 7, 8, 9))
def _estimate(i0, i1, pts, pp, window, levels, iterations, epsilon, fb_threshold, min_eigenvalue):
    from ..lucas_kanade import level_images, lk_batch, margin_for

    margin = margin_for(window, window)
    a = level_images(i0, levels, margin)
    b = level_images(i1, levels, margin)
    kw = dict(window=window, iterations=iterations, epsilon=epsilon, margin=margin)
    q, eig, _ = lk_batch(a, b, pts, **kw)
    h, w = i0.shape
    ok = jnp.all(jnp.isfinite(q), axis=1) & (eig >= min_eigenvalue)
    ok = ok & (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
    qs = jnp.where(ok[:, None], q, pts)
    if fb_threshold is not None:
        back, _, _ = lk_batch(b, a, qs, **kw)
        fb = jnp.sqrt(jnp.sum((back - pts) ** 2, axis=1))
        ok = ok & (fb <= fb_threshold)
    else:
        fb = jnp.full(eig.shape, jnp.nan, pts.dtype)
    d = qs - pts
    mid = pts + 0.5 * d - pp[None, :]
    return FlowEstimate(
        xy=mid,
        uv=jnp.where(ok[:, None], d, 0.0),
        weights=ok.astype(pts.dtype),
        pixels=pts,
        fb_error=fb,
        min_eigenvalue=eig,
    )
