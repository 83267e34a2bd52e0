"""Shi-Tomasi corners: the minimum eigenvalue of the structure tensor (Shi & Tomasi, CVPR 1994)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real

from .._checks import check_mask
from ..lucas_kanade import separable_filter, stable_partition
from ..runtime import filter_jit_stored, use_default_compilation_cache

__all__ = ["Corners", "detect", "min_eigenvalue", "select_corners"]


class Corners(eqx.Module):
    """Result of :func:`detect`: up to ``max_features`` corners, strongest first, padded with NaN."""

    points: Float[Array, "K 2"]
    """``(max_features, 2)`` corner positions ``(u, v)`` in pixels (0-based pixel centres); NaN rows after
    the last corner found."""
    score: Float[Array, " K"]
    """``(max_features,)`` the minimum eigenvalue of the structure tensor at each corner (per pixel of the
    block, intensities in [0, 1]); 0 for the padding rows."""
    count: Int[Array, ""]
    """Number of corners found (int32)."""


def min_eigenvalue(image: Float[Array, "H W"], block_size: int = 3) -> Float[Array, "H W"]:
    """Per-pixel minimum eigenvalue of the structure tensor averaged over ``block_size x block_size``.

    Derivatives are the 3x3 Sobel operator normalised to intensity per pixel; the tensor
    ``[[Iu^2, Iu Iv], [Iu Iv, Iv^2]]`` is box-filtered (OpenCV's cornerMinEigenVal up to a constant).
    """
    d = (-0.5, 0.0, 0.5)
    s = (0.25, 0.5, 0.25)
    gu = separable_filter(image, d, s)
    gv = separable_filter(image, s, d)
    box = (1.0 / block_size,) * block_size
    a = separable_filter(gu * gu, box, box)
    b = separable_filter(gu * gv, box, box)
    c = separable_filter(gv * gv, box, box)
    return 0.5 * ((a + c) - jnp.sqrt((a - c) ** 2 + 4.0 * b * b))


def select_corners(
    score, max_features, quality, min_distance, *, candidates, exclude=None, floor=0.0, limit=None
):
    """Non-maximum suppression, a relative quality threshold and greedy minimum-distance selection.

    Args:
        score: ``(H, W)`` corner strength (0 where not allowed).
        max_features: static, how many corners at most.
        quality: keep corners with ``score >= quality * max(score)``.
        min_distance: Euclidean distance in pixels between kept corners.
        candidates: static, how many of the strongest local maxima are considered.
        exclude: optional ``(N, 2)`` points (NaN rows ignored) that new corners keep ``min_distance`` from.
        floor: an absolute lower bound on the score.
        limit: optional int (may be traced), at most ``max_features``: the selection stops after this many
            corners (the first ``limit`` are those of a full selection; the rest are padding).

    Returns:
        :class:`Corners`.
    """
    h, w = score.shape
    dtype = score.dtype
    m = jnp.pad(score, 1, constant_values=-jnp.inf)
    neigh = jnp.max(jnp.stack([m[i : i + h, j : j + w] for i in range(3) for j in range(3)]), axis=0)
    best = jnp.max(score)
    thr = jnp.maximum(quality * best, floor)
    local = jnp.where((score >= neigh) & (score >= thr) & (score > 0), score, 0.0)
    k = min(int(candidates), h * w)
    md2 = jnp.asarray(min_distance, dtype) ** 2
    near = None if exclude is None else _near(exclude.astype(dtype), (h, w), min_distance, md2)
    stop = max_features if limit is None else jnp.minimum(jnp.asarray(limit, jnp.int32), max_features)

    def strongest(kk):
        """The ``kk`` strongest local maxima, padded to ``k`` entries with zeros (never taken)."""
        vals, idx = jax.lax.top_k(local.reshape(-1), kk)
        return jnp.pad(vals, (0, k - kk)), jnp.pad(idx, (0, k - kk))

    # the top-k costs about k: when the local maxima fit in half the candidates (the usual case), the
    # half-size top-k gives the same candidates; only the top-k is in the branches (one greedy loop compiled)
    if k >= 2048:
        fits = jnp.sum(local > 0) <= k // 2
        vals, idx = jax.lax.cond(fits, lambda: strongest(k // 2), lambda: strongest(k))
    else:
        vals, idx = strongest(k)
    ok = vals > 0
    if near is not None:
        ok = ok & ~near[idx]
    # the candidates that can be taken move to the front, in their order (a stable sort of k flags): the
    # loop below then visits only them, and takes the same corners
    order, _ = stable_partition(ok)
    vals, idx = vals[order], idx[order]
    cand = jnp.stack([(idx % w).astype(dtype), (idx // w).astype(dtype)], axis=-1)
    last = jnp.sum(ok)

    def body(state):
        i, pts, sc, n = state
        c = cand[i]
        d2 = jnp.sum((pts - c[None, :]) ** 2, axis=-1)
        good = jnp.all(d2 >= md2)
        slot = jnp.minimum(n, max_features - 1)
        # written in place: the slot keeps its value unless the corner is taken
        pts = pts.at[slot].set(jnp.where(good, c, pts[slot]))
        sc = sc.at[slot].set(jnp.where(good, vals[i], sc[slot]))
        return i + 1, pts, sc, n + good.astype(jnp.int32)

    far = jnp.full((max_features, 2), 1e9, dtype)
    init = (jnp.int32(0), far, jnp.zeros((max_features,), dtype), jnp.int32(0))
    _, pts, sc, n = jax.lax.while_loop(lambda s: (s[0] < last) & (s[3] < stop), body, init)
    valid = jnp.arange(max_features) < n
    pts = jnp.where(valid[:, None], pts, jnp.nan)
    return Corners(points=pts, score=sc, count=n)


def _near(points, size, min_distance, md2):
    """``(H * W,)`` bool: the pixels closer than ``min_distance`` to a point ``(N, 2)`` (NaN rows ignored).

    Each point marks the pixels of its ``(2r + 1)^2`` neighbourhood (r = ceil(min_distance) + 1) whose
    squared distance is below ``md2``: a scatter of N (2r + 1)^2 entries instead of the distances from every
    candidate to every point.
    """
    h, w = size
    dtype = points.dtype
    r = int(np.ceil(float(min_distance))) + 1
    off = jnp.arange(-r, r + 1, dtype=dtype)
    fin = jnp.all(jnp.isfinite(points), axis=1)
    p = jnp.where(fin[:, None], points, jnp.zeros((), dtype))
    base = jnp.floor(p)
    pu = base[:, 0, None, None] + off[None, None, :]  # (N, 1, 2r + 1)
    pv = base[:, 1, None, None] + off[None, :, None]  # (N, 2r + 1, 1)
    d2 = (pu - p[:, 0, None, None]) ** 2 + (pv - p[:, 1, None, None]) ** 2
    hit = fin[:, None, None] & (d2 < md2) & (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
    flat = jnp.where(hit, pv.astype(jnp.int32) * w + pu.astype(jnp.int32), h * w)
    return jnp.zeros((h * w,), bool).at[flat.reshape(-1)].set(True, mode="drop")


def _check_detect_args(image, max_features, quality, min_distance, block_size, mask):
    if getattr(image, "ndim", None) != 2:
        raise ValueError(f"`detect(image=...)` must have shape (H, W); got {getattr(image, 'shape', image)}")
    if min(image.shape) < 8:
        raise ValueError(f"`detect(image=...)` must be at least 8 x 8 pixels; got {image.shape}")
    if not (isinstance(max_features, int) and max_features >= 1):
        raise ValueError(f"`detect(max_features=...)` must be a positive int; got {max_features!r}")
    if not (0.0 < float(quality) <= 1.0):
        raise ValueError(f"`detect(quality=...)` must be in (0, 1]; got {quality!r}")
    if not float(min_distance) >= 0.0:
        raise ValueError(f"`detect(min_distance=...)` must be >= 0; got {min_distance!r}")
    if not (isinstance(block_size, int) and block_size >= 1 and block_size % 2 == 1):
        raise ValueError(f"`detect(block_size=...)` must be an odd positive int; got {block_size!r}")
    if mask is not None:
        check_mask("detect", mask, image.shape)


def detect(
    image: Real[ArrayLike, "H W"],
    *,
    max_features: int = 500,
    quality: float = 0.01,
    min_distance: float = 7.0,
    block_size: int = 3,
    mask: Bool[ArrayLike, "H W"] | None = None,
    border: int = 3,
    candidates: int | None = None,
) -> Corners:
    """Shi-Tomasi corners (CVPR 1994, "Good features to track"): minimum eigenvalue of the structure tensor.

    Local maxima (3x3) of the minimum eigenvalue with at least ``quality`` times the strongest one, taken
    strongest first and kept when at least ``min_distance`` pixels from every corner kept before (the
    rules of OpenCV's goodFeaturesToTrack).

    Args:
        image: ``(H, W)`` intensities, uint8 or float in [0, 1].
        max_features: static, the most corners returned.
        quality: relative threshold in (0, 1].
        min_distance: minimum distance between corners in pixels.
        block_size: odd side of the window over which the structure tensor is summed.
        mask: optional ``(H, W)`` bool, True where corners are allowed.
        border: pixels at the image edge where no corner is taken.
        candidates: static, how many of the strongest local maxima enter the greedy selection
            (default ``max(8 * max_features, 2000)``).

    Returns:
        :class:`Corners` (positions strongest first, NaN padding; ``count``). A constant image gives
        ``count == 0``.
    """
    image = jnp.asarray(image)
    _check_detect_args(image, max_features, quality, min_distance, block_size, mask)
    use_default_compilation_cache()
    if image.dtype == jnp.uint8:
        image = image.astype(jnp.float32) / 255.0
    elif not jnp.issubdtype(image.dtype, jnp.floating):
        image = image.astype(jnp.float32)
    cand = max(8 * max_features, 2000) if candidates is None else int(candidates)
    return _detect(image, mask, max_features, float(quality), float(min_distance), block_size, border, cand)


@filter_jit_stored
def _detect(image, mask, max_features, quality, min_distance, block_size, border, candidates):
    score = eigen_score(image, block_size, border, mask)
    return select_corners(score, max_features, quality, min_distance, candidates=candidates)


def eigen_score(image, block_size, border, mask=None):
    """The minimum-eigenvalue map with the border (and the pixels outside ``mask``) set to 0."""
    score = min_eigenvalue(image, block_size)
    h, w = image.shape
    vv, uu = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    inside = (uu >= border) & (uu < w - border) & (vv >= border) & (vv < h - border)
    if mask is not None:
        inside = inside & jnp.asarray(mask, bool)
    return jnp.where(inside, score, 0.0)
