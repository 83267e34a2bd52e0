"""Loop closure by guided re-observation: look for every reconstructed point in every frame that sees it.

After a first reconstruction each point is projected into the frames where it lies in front of the camera
and inside the image but was not tracked. Its reference window (from the observed frame whose viewing
direction of the point is closest to the new frame's) is aligned there, affine with gain and bias, started
at the projection (:func:`sfm_jax.images_to_cameras._patches.align_affine`, the tracker's affine check). An
observation is accepted when the aligned windows correlate (NCC at least ``min_ncc``) and it lies within
``gate`` pixels of the projection. Two tracks found at the same pixel of one frame, and consistent wherever
both are observed, are one 3D point: they are merged. A feature that comes back into view at the end of a
turntable ring is so tied to its first track, which closes the loop.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._patches import align_affine, sample_windows

__all__ = ["ReobserveRound", "project_pixels", "reobserve", "merge_tracks"]


@dataclasses.dataclass(frozen=True)
class ReobserveRound:
    """What one round of re-observation did."""

    candidates: int
    """Projections searched (point in front of the camera, inside the image, not yet observed there)."""
    added: int
    """Observations accepted."""
    merged: int
    """Tracks merged into others."""


def project_pixels(K, R, positions, points):
    """``(F, P, 2)`` pixels and ``(F, P)`` depths of points ``(P, 3)`` in cameras ``K``, ``R``, centres."""
    Xc = np.einsum("fij,fpj->fpi", R, points[None] - positions[:, None])
    z = Xc[..., 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    h = Xc / safe[..., None]
    pix = np.einsum("fij,fpj->fpi", K, h)[..., :2]
    return pix, z


def reobserve(
    stacks,
    pixels: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    positions: np.ndarray,
    points: np.ndarray,
    valid: np.ndarray,
    *,
    margin: int,
    window: int = 15,
    min_ncc: float = 0.85,
    gate: float = 2.0,
    border: float = 8.0,
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Search every valid point in the frames where it projects in view but is not observed.

    Args:
        stacks: ``(F, 3, H + 2m, W + 2m)`` frame stacks (:func:`frame_stacks`).
        pixels: ``(F, P, 2)`` observed pixels (NaN where missing).
        mask: ``(F, P)`` bool, the observed entries.
        K: ``(F, 3, 3)`` calibration matrices.
        R: ``(F, 3, 3)`` world-to-camera rotations.
        positions: ``(F, 3)`` camera centres.
        points: ``(P, 3)`` world points.
        valid: ``(P,)`` bool, the points that are determined.
        margin: the stacks' padding.
        window: the template side in pixels.
        min_ncc: least normalised cross-correlation of the aligned windows.
        gate: largest distance (pixels) from the projection.
        border: projections closer than this to the image border are not searched.

    Returns:
        ``(pixels, mask, candidates, added)``: the tracks with the new observations.
    """
    F, P = mask.shape
    h, w = stacks.shape[2] - 2 * margin, stacks.shape[3] - 2 * margin
    proj, z = project_pixels(K, R, positions, points)
    inside = (
        (proj[..., 0] >= border)
        & (proj[..., 0] <= w - 1 - border)
        & (proj[..., 1] >= border)
        & (proj[..., 1] <= h - 1 - border)
    )
    cand = (~mask) & valid[None] & (z > 0) & inside & np.isfinite(proj).all(-1)
    # the reference of (f, p): the observed frame whose ray to the point is closest to frame f's
    rays = points[None] - positions[:, None]  # (F, P, 3)
    rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-300)
    fc, pc = np.nonzero(cand)
    ref = np.full(len(fc), -1)
    best = np.full(len(fc), -np.inf)
    for g in range(F):
        obs = mask[g, pc]
        cos = np.einsum("ni,ni->n", rays[fc, pc], rays[g, pc])
        better = obs & (cos > best)
        ref[better], best[better] = g, cos[better]
    ok = ref >= 0
    fc, pc, ref = fc[ok], pc[ok], ref[ok]
    templates = sample_windows(stacks, ref, pixels[ref, pc], margin=margin, window=window)
    pixels, mask = pixels.copy(), mask.copy()
    added = 0
    for f in np.unique(fc):
        s = np.nonzero(fc == f)[0]
        q0 = proj[f, pc[s]]
        q, _, ncc = align_affine(templates[s], stacks[f], q0, margin=margin)
        good = (ncc >= min_ncc) & (np.linalg.norm(q - q0, axis=1) <= gate)
        pixels[f, pc[s[good]]] = q[good]
        mask[f, pc[s[good]]] = True
        added += int(good.sum())
    return pixels, mask, int(len(fc)), added


def _close_pairs(xy: np.ndarray, radius: float) -> list[tuple[int, int]]:
    """Index pairs of the points ``(n, 2)`` closer than ``radius``: a sweep along u, sorted once."""
    order = np.argsort(xy[:, 0])
    s = xy[order]
    out = []
    for k in range(1, len(s)):
        near = s[k:, 0] - s[:-k, 0] <= radius
        if not near.any():
            break
        i = np.nonzero(near & (np.linalg.norm(s[k:] - s[:-k], axis=1) <= radius))[0]
        out.extend(zip(order[i].tolist(), order[i + k].tolist(), strict=True))
    return out


def merge_tracks(pixels: np.ndarray, mask: np.ndarray, *, radius: float = 1.0, agree: float = 2.0):
    """Merge tracks observed within ``radius`` pixels of each other in a frame and within ``agree`` elsewhere.

    Returns:
        ``(pixels, mask, merged)``: the merged track keeps the lower column and takes the other's
        observations in the frames it lacks; the other column is emptied.
    """
    F, P = mask.shape
    parent = np.arange(P)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    pairs = set()
    for f in range(F):
        idx = np.nonzero(mask[f])[0]
        if len(idx) < 2:
            continue
        for a, b in _close_pairs(pixels[f, idx], radius):
            pairs.add((min(idx[a], idx[b]), max(idx[a], idx[b])))
    pixels, mask = pixels.copy(), mask.copy()
    merged = 0
    for a, b in sorted(pairs):
        ra, rb = root(a), root(b)
        if ra == rb:
            continue
        ra, rb = min(ra, rb), max(ra, rb)
        both = mask[:, ra] & mask[:, rb]
        d = np.linalg.norm(pixels[both, ra] - pixels[both, rb], axis=-1)
        if np.any(d > agree):
            continue
        take = mask[:, rb] & ~mask[:, ra]
        pixels[take, ra] = pixels[take, rb]
        mask[take, ra] = True
        both = mask[:, ra] & mask[:, rb] & ~take
        pixels[both, ra] = 0.5 * (pixels[both, ra] + pixels[both, rb])
        mask[:, rb] = False
        pixels[:, rb] = np.nan
        parent[rb] = ra
        merged += 1
    return pixels, mask, merged
