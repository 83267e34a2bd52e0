"""Is it a sequence? Neighbour checks on thumbnails and tracks, and an order by image similarity.

Frame-to-frame tracking needs each frame to look like the next. :func:`sequence_breaks` names the
neighbour pairs where few tracks survive or where the next frame matches better turned by 180 degrees than
as it is; :func:`order_by_similarity` puts frames in order (and says which to turn) by the normalised
cross-correlation of small blurred thumbnails: a shortest open path through the dissimilarities, greedy
from every start and improved by 2-opt.
"""

from __future__ import annotations

import numpy as np

__all__ = ["thumbnails", "similarity", "sequence_breaks", "order_by_similarity"]


def thumbnails(frames: np.ndarray, size: int = 48) -> np.ndarray:
    """``(F, s, s')`` zero-mean, unit-norm block means of the frames (the longer side ``size`` cells)."""
    f = np.asarray(frames, np.float64)
    F, H, W = f.shape
    b = max(1, max(H, W) // size)
    h, w = H // b, W // b
    t = f[:, : h * b, : w * b].reshape(F, h, b, w, b).mean(axis=(2, 4))
    t -= t.mean(axis=(1, 2), keepdims=True)
    return t / np.maximum(np.linalg.norm(t.reshape(F, -1), axis=1), 1e-12)[:, None, None]


def similarity(thumbs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(F, F)`` NCC of the thumbnails as they are, and with the second of each pair turned 180 degrees."""
    a = thumbs.reshape(len(thumbs), -1)
    r = thumbs[:, ::-1, ::-1].reshape(len(thumbs), -1)
    return a @ a.T, a @ r.T


def sequence_breaks(frames: np.ndarray, common: np.ndarray, *, min_common: int = 20) -> list[str]:
    """Reasons why consecutive frames do not form a sequence (empty when they do).

    Args:
        frames: ``(F, H, W)`` images.
        common: ``(F - 1,)`` tracks observed in both frames ``f`` and ``f + 1``.
        min_common: fewer than this many is a break.
    """
    s, r = similarity(thumbnails(frames))
    out = []
    for f in range(len(frames) - 1):
        if r[f, f + 1] > s[f, f + 1] + 0.2:
            out.append(
                f"frames {f} and {f + 1}: {f + 1} looks turned upside down (thumbnail NCC "
                f"{s[f, f + 1]:.2f}, turned {r[f, f + 1]:.2f})"
            )
        elif common[f] < min_common:
            n = int(common[f])
            out.append(f"frames {f} and {f + 1}: only {n} features tracked from one to the other")
    return out


def order_by_similarity(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An order of the frames by image similarity, and which to turn by 180 degrees.

    Returns:
        ``(order (F,), turned (F,) bool)``: ``frames[order]`` (with the ``turned`` ones rotated, indexed by
        the original frame) is the sequence, starting at frame 0's end of the path.
    """
    t = thumbnails(frames)
    F = len(t)
    s, r = similarity(t)
    # orientation of each frame relative to frame 0's, by propagation along a maximum spanning tree
    best = np.maximum(s, r)
    turned = np.zeros(F, bool)
    seen = np.zeros(F, bool)
    seen[0] = True
    for _ in range(F - 1):
        cand = np.where(seen[:, None] & ~seen[None], best, -np.inf)
        i, j = np.unravel_index(np.argmax(cand), cand.shape)
        turned[j] = turned[i] ^ bool(r[i, j] > s[i, j])
        seen[j] = True
    if turned.sum() > F / 2:  # turn the minority
        turned = ~turned
    sim = np.where(turned[:, None] == turned[None], s, r)
    d = 1.0 - sim
    np.fill_diagonal(d, np.inf)

    def length(p):
        return float(sum(d[p[k], p[k + 1]] for k in range(F - 1)))

    best_path, best_len = None, np.inf
    for start in range(F):
        path, left = [start], set(range(F)) - {start}
        while left:
            nxt = min(left, key=lambda j: d[path[-1], j])
            path.append(nxt)
            left.remove(nxt)
        if (L := length(path)) < best_len:
            best_path, best_len = path, L
    path = list(best_path or range(F))
    improved = True
    while improved:
        improved = False
        for i in range(F - 2):
            for j in range(i + 2, F):
                a, b = path[i], path[i + 1]
                old = d[a, b] + (d[path[j], path[j + 1]] if j + 1 < F else 0.0)
                new = d[a, path[j]] + (d[b, path[j + 1]] if j + 1 < F else 0.0)
                if new < old - 1e-12:
                    path[i + 1 : j + 1] = path[i + 1 : j + 1][::-1]
                    improved = True
    if path.index(0) > F // 2:
        path = path[::-1]
    return np.asarray(path), turned
