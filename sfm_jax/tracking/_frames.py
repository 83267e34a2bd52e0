"""Inputs of :func:`sfm_jax.tracking.track`: image sequences as ``(F, H, W)`` intensities, start points."""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
from jaxtyping import ArrayLike, Real

__all__ = ["as_frames"]

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".pbm", ".tif", ".tiff", ".bmp")


def as_frames(
    images: Real[ArrayLike, "F H W"] | str | os.PathLike | Sequence, dtype=None, *, keep_uint8: bool = False
) -> Real[np.ndarray, "F H W"] | Real[jax.Array, "F H W"]:
    """``images`` as a host array ``(F, H, W)`` of intensities in [0, 1].

    Accepts an array ``(F, H, W)`` (uint8, or float in [0, 1]), a sequence of ``(H, W)`` arrays, a list of
    paths, a glob pattern or a folder (read with :func:`sfm_jax.io.load_images`).
    """
    if isinstance(images, str | os.PathLike) or (
        isinstance(images, list | tuple) and images and isinstance(images[0], str | os.PathLike)
    ):
        from ..io import load_images

        images = load_images(images)
    if isinstance(images, list | tuple):
        if not images:
            raise ValueError("`track(images=...)` is empty: give at least one frame")
        shapes = {np.shape(im) for im in images}
        if len(shapes) > 1:
            raise ValueError(f"`track(images=...)` frames have different sizes: {sorted(shapes)}")
        images = np.stack([np.asarray(im) for im in images])
    arr = images if isinstance(images, jax.Array) else np.asarray(images)
    if arr.ndim == 2:
        raise ValueError(
            f"`track(images=...)` must have shape (F, H, W) with F >= 2 frames; got one image {arr.shape}"
        )
    if arr.ndim != 3:
        hint = (
            " (colour? load with sfm_jax.io.load_images, which converts to grayscale)"
            if arr.ndim == 4
            else ""
        )
        raise ValueError(f"`track(images=...)` must have shape (F, H, W); got {arr.shape}{hint}")
    if arr.shape[0] == 0:
        raise ValueError("`track(images=...)` is empty: give at least one frame")
    if min(arr.shape[1:]) < 16:
        raise ValueError(f"`track(images=...)` frames must be at least 16 x 16 pixels; got {arr.shape[1:]}")
    if arr.dtype == np.uint8 and keep_uint8 and dtype is None:
        return arr  # converted to float32 on the device, frame by frame
    if arr.dtype == np.uint8:
        out_dtype = np.float32 if dtype is None else dtype
        return (
            np.asarray(arr, dtype=out_dtype) / out_dtype(255.0)
            if not isinstance(arr, jax.Array)
            else (arr.astype(out_dtype) / 255.0)
        )
    if np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool:
        raise ValueError(f"`track(images=...)` must be uint8 or float in [0, 1]; got dtype {arr.dtype}")
    if not isinstance(arr, jax.Array):
        finite = np.isfinite(arr)
        if not finite.all():
            raise ValueError("`track(images=...)` contains NaN or infinite intensities")
        if arr.size and (arr.min() < -1e-6 or arr.max() > 1 + 1e-6):
            raise ValueError(
                f"`track(images=...)` float intensities must lie in [0, 1]; "
                f"got [{arr.min():g}, {arr.max():g}] "
                "(divide uint16 or 0-255 floats by their maximum)"
            )
    return arr if dtype is None else arr.astype(dtype)


def _check_points(points, dtype):
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"`track(points=...)` must have shape (P0, 2) of (u, v) pixels; got {p.shape}")
    return p.astype(dtype)
