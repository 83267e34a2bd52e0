"""Multi-view keypoint refinement: move each track's observations so that their windows agree.

The featuremetric keypoint adjustment of Lindenberger, Sarlin, Larsson & Pollefeys, *Pixel-Perfect
Structure-from-Motion with Featuremetric Refinement* (ICCV 2021, section 3.2, eq. 2), done on image
intensities with an affine warp and a gain and bias per observation instead of learned dense features:
each observation ``x_i`` of a track minimises ``| J_i((I + D_i) w + x_i) - (g_i M(w) + b_i) |^2`` where
``M`` is the track's own mean window (the zero-mean, unit-norm windows of all its observations, each
resampled in the reference's window coordinates). The reference observation (the one whose ray is closest
to the track's mean ray, where the point is best seen) is held fixed: it removes the free translation that
the cost has, as the paper fixes the keypoint of highest connectivity. Two passes: to the reference window,
then to the track's mean.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._patches import align_affine, normalize_windows, sample_windows

__all__ = ["KeypointRefinement", "reference_frames", "refine_keypoints"]


@dataclasses.dataclass(frozen=True)
class KeypointRefinement:
    """What the keypoint refinement did."""

    moved: int
    """Observations moved."""
    kept: int
    """Observations left where they were (alignment rejected)."""
    median_shift: float
    """Median shift of the moved observations (pixels)."""


def reference_frames(mask, points, positions) -> np.ndarray:
    """``(P,)`` the observed frame of each track whose ray is closest to the track's mean ray."""
    rays = points[None] - positions[:, None]
    rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-300)
    mean = np.where(mask[..., None], rays, 0.0).sum(0)
    cos = np.einsum("fpi,pi->fp", rays, mean)
    return np.argmax(np.where(mask, cos, -np.inf), axis=0)


def refine_keypoints(
    stacks,
    pixels: np.ndarray,
    mask: np.ndarray,
    ref: np.ndarray,
    *,
    margin: int,
    window: int = 15,
    min_ncc: float = 0.8,
    max_shift: float = 1.5,
    passes: int = 2,
) -> tuple[np.ndarray, KeypointRefinement]:
    """Refine the observations of every track jointly against the track's mean window.

    Args:
        stacks: ``(F, 3, H + 2m, W + 2m)`` frame stacks.
        pixels: ``(F, P, 2)`` pixels (NaN where missing).
        mask: ``(F, P)`` bool, the observed entries.
        ref: ``(P,)`` the reference frame of each track (held fixed).
        margin: the stacks' padding.
        window: the window side in pixels.
        min_ncc: an observation moves only where its aligned window correlates at least this much.
        max_shift: nor further than this (pixels) from where it was.
        passes: alignment passes (the first to the reference window, the others to the track's mean).

    Returns:
        ``(pixels, KeypointRefinement)``.
    """
    F, P = mask.shape
    cols = np.arange(P)
    has = mask[ref, cols] & (mask.sum(0) >= 2)
    tmpl = np.zeros((P, 3, window, window), np.float32)
    s = np.nonzero(has)[0]
    tmpl[s] = normalize_windows(
        sample_windows(stacks, ref[s], pixels[ref[s], s], margin=margin, window=window)
    )
    work = mask & has[None] & (np.arange(F)[:, None] != ref[None])
    D = np.zeros((F, P, 4), np.float32)
    q = pixels.copy()
    ncc = np.zeros((F, P), np.float32)
    for k in range(passes):
        for f in range(F):
            s = np.nonzero(work[f])[0]
            if len(s) == 0:
                continue
            q[f, s], D[f, s], ncc[f, s] = align_affine(
                tmpl[s], stacks[f], pixels[f, s], D[f, s], margin=margin
            )
        if k + 1 < passes:  # the track's mean window: the reference's and the aligned ones that correlate
            fi, pi = np.nonzero(work & (ncc >= min_ncc))
            z = normalize_windows(
                sample_windows(stacks, fi, q[fi, pi], D[fi, pi], margin=margin, window=window)
            )
            acc = tmpl.copy()
            np.add.at(acc, pi, z)
            tmpl = normalize_windows(acc)
    shift = np.linalg.norm(q - pixels, axis=-1)
    moved = work & (ncc >= min_ncc) & (shift <= max_shift) & np.isfinite(shift)
    out = np.where(moved[..., None], q, pixels)
    return out, KeypointRefinement(
        moved=int(moved.sum()),
        kept=int((work & ~moved).sum()),
        median_shift=float(np.median(shift[moved])) if moved.any() else 0.0,
    )
