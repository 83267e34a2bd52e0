"""Frame-to-frame pyramidal KLT tracking of a sequence (Bouguet 2000), with checks and redetection.

The checks: forward-backward (Kalal et al. 2010) and affine dissimilarity (Shi & Tomasi 1994). The frame
step and its scan are in ``_scan``, the result types in ``_result``, the input handling in ``_frames``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Float, Int8, Real

from ..runtime import use_default_compilation_cache
from ._frames import _check_points, as_frames
from ._result import _OBSERVED, TrackOptions, TrackResult, TrackStatus
from ._scan import _scan_jit, _start, _step

__all__ = ["TrackStatus", "TrackOptions", "TrackResult", "track", "track_points", "as_frames"]


def track_points(
    images: Float[ArrayLike, "F H W"],
    points: Float[ArrayLike, "P 2"],
    *,
    options: TrackOptions | None = None,
    **fields,
) -> tuple[Float[Array, "F P 2"], Int8[Array, "F P"]]:
    """Differentiable core of :func:`track`: the given points only, no redetection, JAX arrays out.

    Args:
        images: ``(F, H, W)`` float array in [0, 1] (a JAX or numpy array; its dtype is used).
        points: ``(P, 2)`` start points in frame 0.
        options: a :class:`TrackOptions` (default: the defaults); ``redetect`` is ignored.
        **fields: single :class:`TrackOptions` fields, replacing those of ``options``.

    Returns:
        ``(pixels (F, P, 2), status (F, P))``: NaN where not observed; ``pixels`` is differentiable with
        respect to ``images`` (and ``points``) by the implicit function theorem at each LK optimum
        (reverse mode, ``jax.grad``/``jax.vjp``).
    """
    opts = _options("track_points", options, fields)
    opts = dataclasses.replace(opts, redetect=False).checked()
    use_default_compilation_cache()
    images = jnp.asarray(images)
    if images.ndim != 3 or images.shape[0] < 2:
        raise ValueError(
            f"`track_points(images=...)` must have shape (F, H, W) with F >= 2; got {images.shape}"
        )
    points = jnp.asarray(points, images.dtype)
    return _track_points(opts, images, points)


@functools.partial(jax.jit, static_argnums=(0,))
def _track_points(opts, images, points):
    p0 = points.shape[0]
    carry = _start(opts, images.shape[1:], images.dtype, points, p0)
    _, outs = jax.lax.scan(functools.partial(_step, opts, p0, False), carry, images)
    st = jnp.where(outs["new"], jnp.int8(TrackStatus.NEW), outs["status"])
    q = jnp.where(outs["new"][..., None], outs["newpos"], outs["q"])
    return q, st


def track(
    images: Real[ArrayLike, "F H W"] | str | os.PathLike | Sequence,
    points: Float[ArrayLike, "P0 2"] | None = None,
    *,
    options: TrackOptions | None = None,
    progress: bool | Callable[[int, int], object] = False,
    dtype: DTypeLike | None = None,
    **fields,
) -> TrackResult:
    """Track features through a sequence by pyramidal Lucas-Kanade, frame to frame (Bouguet 2000).

    Each step tracks every live feature from frame t to t + 1 coarse to fine over the pyramid (bilinear
    window sampling, Gauss-Newton on the window's gradient matrix G, at most ``iterations`` steps per
    level, stopping when a step is below ``epsilon`` px at full resolution and below
    ``max(epsilon, coarse_epsilon)`` level pixels above it), then applies the checks:

    * ``min_eigenvalue``: the smaller eigenvalue of G per window pixel (intensities in [0, 1]) in frame
      t; below it the feature is lost (no texture to track);
    * leaving the image;
    * ``fb_threshold`` (px, None = off): the forward-backward check of Kalal et al. (2010): track back from
      t + 1 to t and drop features that do not return within the threshold;
    * ``max_dissimilarity`` (None = off): Shi & Tomasi's (1994) check: the window in frame t + 1, aligned
      by an affine warp (with gain and bias) to the feature's first appearance, must still look like it
      (dissimilarity sqrt(1 - ncc^2) at most the threshold; ``affine_window`` pixels, default ``window``).
      By default it runs every frame on every live feature: ``affine_iterations`` inverse compositional
      Gauss-Newton steps (Baker & Matthews 2004) from the previous frame's warp, whose matrix depends on
      the first appearance only and is computed once per track; a step costs one bilinear sample of the
      window, a fraction of the LK's cost (benchmarks/tracking.py, the kernel table and the default-call
      rows).
      With ``affine_every`` = k > 1 it runs in every k-th frame only (NaN ``dissimilarity`` in the
      others), its steps then starting from the warp of k frames before.

    Then, with ``redetect``, Shi-Tomasi corners (:func:`sfm_jax.tracking.detect` with ``quality``,
    ``min_distance``, ``block_size``) start new tracks away from the live ones whenever fewer than
    ``max_features`` are alive, every ``redetect_every`` frames.

    Args:
        images: ``(F, H, W)`` uint8 or float in [0, 1], or a list of paths, a glob or a folder
            (:func:`sfm_jax.io.load_images`).
        points: ``(P0, 2)`` start points ``(u, v)`` in frame 0 (0-based pixel centres), or None to detect
            ``max_features`` corners.
        options: a :class:`TrackOptions` holding every setting below (default: the defaults); what a
            program passes on to ``track``.
        progress: True for a tqdm progress bar, or a callable ``f(frames_done, frames_total)``.
        dtype: the working dtype of float frames (default float32; float64 input arrays keep float64).
        **fields: single fields of :class:`TrackOptions`, replacing those of ``options``: ``window``
            (15, the side of the square window in pixels), ``levels`` (3, pyramid levels above full
            resolution, OpenCV's maxLevel), ``iterations`` (30), ``epsilon`` (0.01 px),
            ``coarse_epsilon`` (0.05 px of the level; None = ``epsilon`` at every level), ``min_eigenvalue``
            (1e-5), ``fb_threshold`` (1.0 px), ``max_dissimilarity`` (0.7), ``affine_window`` (15 px;
            None = ``window``), ``affine_iterations`` (2), ``affine_every`` (1), ``max_features`` (500),
            ``quality`` (0.01), ``min_distance`` (7 px), ``block_size`` (3), ``border`` (3 px),
            ``redetect`` (default: True when ``points`` is None), ``redetect_every`` (1), ``chunk`` (16
            frames per compiled scan).

    Returns:
        :class:`TrackResult`; the given points are its first ``P0`` columns, in order.

    Uses a persistent compilation cache unless opted out (``SFM_JAX_CACHE=0``; see
    :func:`sfm_jax.runtime.use_default_compilation_cache`): the frame scan compiles once per image size,
    option set and chunk length, and a later process loads it.

    Raises:
        ValueError: for empty or malformed image inputs, mixed sizes, bad points or options.
    """
    opts = _options("track", options, fields)
    if opts.redetect is None:
        opts = dataclasses.replace(opts, redetect=points is None)
    opts = opts.checked()
    use_default_compilation_cache()
    frames = as_frames(images, dtype, keep_uint8=True)
    if frames.dtype not in (np.uint8, np.float32, np.float64, jnp.float32, jnp.float64):
        frames = frames.astype(np.float32)
    work_dtype = np.float32 if frames.dtype == np.uint8 else frames.dtype
    f, h, w = frames.shape
    if f < 2:
        raise ValueError(f"`track(images=...)` must have at least 2 frames to track; got {f}")
    if points is None:
        pts = np.zeros((0, 2), work_dtype)
    else:
        pts = _check_points(points, work_dtype)
    p0 = pts.shape[0]
    target = opts.max_features
    if opts.redetect:
        capacity = max(p0, target)
    else:
        capacity = p0 if points is not None else target
    capacity = -(-capacity // 32) * 32 if capacity else 0
    if capacity == 0:
        raise ValueError("`track(points=...)` is empty and redetect=False: nothing to track")
    detect = bool(opts.redetect) or points is None  # without redetect: detect in frame 0 only
    frames = np.asarray(frames)  # chunks are cut and padded on the host (no program compiled per shape)
    padded = np.full((capacity, 2), np.nan, pts.dtype)  # slots past the given points start empty
    padded[:p0] = pts
    carry = _start(opts, (h, w), work_dtype, padded, p0)
    outs = []
    bar = _progress_bar(progress, f)
    done = 0
    # frame 0 is a step too; the frames go in equal chunks (the last padded), one compilation per chunk
    # length; the slots are a multiple of 32 (extra slots stay empty) so that similar calls share compilations
    pieces = -(-f // opts.chunk)
    step = -(-f // pieces)  # equal chunks: at most pieces - 1 padded frames
    for start in range(0, f, step):
        chunk = frames[start : start + step]
        n = chunk.shape[0]
        if n < step:  # pad with copies of the last frame (their outputs are dropped)
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], step - n, axis=0)])
        carry, out = _scan_jit(opts, target, detect, carry, chunk)
        outs.append({k: np.asarray(v)[:n] for k, v in out.items()})
        done += n
        bar(done, f)
    bar(None, f)
    cat = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    return _assemble(cat, opts, p0, (w, h))


def _options(fn: str, options: TrackOptions | None, fields: dict) -> TrackOptions:
    """``options`` (default :class:`TrackOptions()`) with ``fields`` replaced; unknown names raise."""
    if options is None:
        options = TrackOptions()
    elif not isinstance(options, TrackOptions):
        raise ValueError(f"`{fn}(options=...)` must be a TrackOptions; got {type(options).__name__}")
    unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(TrackOptions)})
    if unknown:
        raise ValueError(f"`{fn}` got unknown options {unknown}: the fields of TrackOptions are accepted")
    return dataclasses.replace(options, **fields)


def _progress_bar(progress, total):
    if callable(progress):
        return lambda done, _t: None if done is None else progress(done, total)
    if not progress:
        return lambda done, _t: None
    from tqdm.auto import tqdm

    bar = tqdm(total=total, unit="frame", desc="tracking", leave=False)
    bar.update(1)
    state = {"n": 1}

    def update(done, _t):
        if done is None:
            bar.close()
            return
        bar.update(done - state["n"])
        state["n"] = done

    return update


def _assemble(cat, opts, p0, size) -> TrackResult:
    """Slots and generations -> one column per track (given points first)."""
    f, c = cat["status"].shape
    gen_after = cat["gen"].astype(np.int64)
    new = cat["new"]
    gen_before = gen_after - new
    # a track is a (generation, slot) pair, keyed gen * c + slot: given points first, then by start
    new_t, new_s = np.nonzero(new)  # row-major: by frame, then slot
    start_keys = gen_after[new_t, new_s] * c + new_s
    given = np.arange(p0, dtype=np.int64)
    _, first = np.unique(start_keys, return_index=True)
    later = start_keys[np.sort(first)]
    later = later[~np.isin(later, given)]
    order = np.concatenate([given, later])
    sorter = np.argsort(order, kind="stable")
    sorted_keys = order[sorter]

    def column(keys):
        pos = np.clip(np.searchsorted(sorted_keys, keys), 0, max(len(sorted_keys) - 1, 0))
        hit = sorted_keys[pos] == keys if len(sorted_keys) else np.zeros(keys.shape, bool)
        return np.where(hit, sorter[pos] if len(sorted_keys) else -1, -1)

    obs_t, obs_s = np.nonzero(cat["status"] != TrackStatus.INACTIVE)
    n = len(order)
    pixels = np.full((f, n, 2), np.nan)
    status = np.full((f, n), TrackStatus.INACTIVE, np.int8)
    fb = np.full((f, n), np.nan)
    dis = np.full((f, n), np.nan)
    eig = np.full((f, n), np.nan)
    if obs_t.size and n:
        cols = column(gen_before[obs_t, obs_s] * c + obs_s)
        ok = cols >= 0
        t_, s_, c_ = obs_t[ok], obs_s[ok], cols[ok]
        status[t_, c_] = cat["status"][t_, s_]
        pixels[t_, c_] = cat["q"][t_, s_]
        fb[t_, c_] = cat["fb"][t_, s_]
        dis[t_, c_] = cat["dis"][t_, s_]
        eig[t_, c_] = cat["eig"][t_, s_]
    if new_t.size:
        cols = column(start_keys)
        status[new_t, cols] = TrackStatus.NEW
        pixels[new_t, cols] = cat["newpos"][new_t, new_s]
    mask = np.isin(status, [int(s) for s in _OBSERVED])
    pixels = np.where(mask[..., None], pixels, np.nan)
    return TrackResult(
        pixels=pixels,
        mask=mask,
        status=status,
        fb_error=fb,
        dissimilarity=dis,
        min_eigenvalue=eig,
        image_size=(int(size[0]), int(size[1])),
        options=opts,
        num_given=p0,
    )
