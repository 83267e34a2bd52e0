"""The index layout of observation lists, prepared once on the host (:func:`observation_layout`).

``sj.bundle.analyze`` and ``sj.refine``'s list layout build it from their camera and point indices; the
list system (:class:`~sfm_jax.solve.ListSystem`) reads it in every product.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np


class Layout(eqx.Module):
    """Index arrays prepared once on the host (see ``analyze``); observations sorted by point.

    Two padded layouts turn the camera sums into batched matrix products (XLA:CPU runs those at speed,
    while element-wise products of small blocks are bound by memory traffic): ``cam_tabs`` list each
    camera's observations (cameras bucketed by count), and ``pair_tabs`` lists, for every block of the
    reduced camera system that two cameras share, the pairs of observations of their common points,
    bucketed by count (steps of sqrt(2): :func:`_buckets`) so that padding adds at most 41% to the work.
    Padding entries index a zero row appended after the ``N`` observations.
    """

    order: jax.Array
    """``(N,)`` the permutation that sorts the problem's observations by point."""
    cam: jax.Array
    """``(N,)`` camera of each sorted observation."""
    pt: jax.Array
    """``(N,)`` point of each sorted observation (non-decreasing)."""
    cam_tab: jax.Array
    """``(C, m)`` each camera's observations (sorted indices), padded with ``N``."""
    cam_tabs: tuple
    """Per bucket of cameras with similar observation counts ``(cams (B,), tab (B, m))``: the cameras and
    their observations padded with ``N`` to the bucket's largest count (``camera_gram``'s layout; on the
    shrink-1800 subsample the counts run from 18 to 815, so one table padded to 815 did 3.7x the work)."""
    pair_tabs: tuple | None
    """Per bucket ``(ti (B, m), tj (B, m), block (B,))``: the observation pairs ``(i, j)`` (same point,
    ``cam[i] < cam[j]``, padded with ``N``) summed into the block ``cam[i] * C + cam[j]`` (only for the
    direct solver)."""
    same_camera_pairs: tuple | None
    """``(i (M,), j (M,))``: pairs of observations of one point by one camera (rare; summed by segments)."""
    num_cameras: int = eqx.field(static=True)
    """C."""
    num_points: int = eqx.field(static=True)
    """P."""


def observation_layout(camera_index, point_index, num_cameras: int, num_points: int, *, pairs: bool = True):
    """Prepare the index arrays of ``N`` observations once, on the host (like jaxls's ``analyze``).

    Sorts the observations by point, and (``pairs=True``, for the direct solver) lists every pair of
    observations of the same point, oriented by camera, with its target block of the reduced camera
    system.

    Args:
        camera_index: ``(N,)`` integer camera (frame) of each observation, host array.
        point_index: ``(N,)`` integer point of each observation, host array.
        num_cameras: C.
        num_points: P.
        pairs: also build the camera-pair tables of the formed reduced system (``"cholesky"``).

    Returns:
        A :class:`Layout`.
    """
    cam = np.asarray(camera_index, np.int64)
    pt = np.asarray(point_index, np.int64)
    C, P = int(num_cameras), int(num_points)
    order = _argsort_stable(pt, P)
    # int32 from here on (half the memory traffic of int64 in the index arithmetic below)
    order = order.astype(np.int32)
    cam_s, pt_s = cam[order].astype(np.int32), pt[order].astype(np.int32)
    N = len(cam)
    oc = _argsort_stable(cam_s, C).astype(np.int32)
    cc = np.bincount(cam_s, minlength=C)
    cstart = np.cumsum(cc) - cc
    mc = max(int(cc.max()), 1)
    cam_tab = np.full((C, mc), N, np.int32)
    cam_tab[cam_s[oc], np.arange(N, dtype=np.int32) - np.repeat(cstart.astype(np.int32), cc)] = oc
    cbucket = _buckets(cc)
    cam_tabs = []
    for k in np.unique(cbucket):
        cams = np.nonzero(cbucket == k)[0]
        m = max(int(cc[cams].max()), 1)
        cam_tabs.append((cams.astype(np.int32), cam_tab[cams, :m]))
    tabs = same = None
    if pairs:
        # each observation pairs with the later observations of its point (sorted by point, so they are
        # the next ones): one vectorised pass, no loop over track lengths
        counts = np.bincount(pt_s, minlength=P)
        end = np.cumsum(counts)[pt_s]  # one past the last observation of each observation's point
        later = end - np.arange(N) - 1
        pi = np.repeat(np.arange(N, dtype=np.int32), later)
        first = (np.cumsum(later) - later).astype(np.int32)  # where each observation's pairs start
        pj = pi + (np.arange(1, len(pi) + 1, dtype=np.int32) - np.repeat(first, later))
        ci, cj = cam_s[pi], cam_s[pj]
        eq = ci == cj
        same = (pi[eq], pj[eq])
        keep = ~eq
        pi, pj, ci, cj = pi[keep], pj[keep], ci[keep], cj[keep]
        swap = ci > cj
        pi, pj = np.where(swap, pj, pi), np.where(swap, pi, pj)
        blk = np.minimum(ci, cj).astype(np.int64) * C + np.maximum(ci, cj)
        o = _argsort_stable(blk, C * C)
        pi, pj = pi[o], pj[o]
        # the blocks in order, their first pair and pair count (a count per block: no second sort)
        bcount = np.bincount(blk, minlength=C * C)
        ublk = np.flatnonzero(bcount)
        bcount = bcount[ublk]
        bstart = np.cumsum(bcount) - bcount
        bucket = _buckets(bcount)
        tabs = []
        for k in np.unique(bucket):
            sel = np.nonzero(bucket == k)[0]
            cnt = bcount[sel]
            m = int(cnt.max())
            ti = np.full((len(sel), m), N, np.int32)
            tj = np.full((len(sel), m), N, np.int32)
            rows = np.repeat(np.arange(len(sel), dtype=np.int32), cnt)
            cols = np.arange(int(cnt.sum()), dtype=np.int32) - np.repeat(
                (np.cumsum(cnt) - cnt).astype(np.int32), cnt
            )
            src = np.repeat(bstart[sel].astype(np.int32), cnt) + cols
            ti[rows, cols] = pi[src]
            tj[rows, cols] = pj[src]
            tabs.append((ti, tj, ublk[sel].astype(np.int32)))
        tabs = tuple(tabs)
    # every table goes to the device in one transfer (one jnp.asarray per table cost ~0.15 ms each: a
    # third of analyze's time on the shrink-1800 subsample)
    arrays = jax.device_put(
        (
            order,
            cam_s,
            pt_s,
            cam_tab,
            tuple(cam_tabs),
            tabs,
            same,
        )
    )
    return Layout(
        order=arrays[0],
        cam=arrays[1],
        pt=arrays[2],
        cam_tab=arrays[3],
        cam_tabs=arrays[4],
        pair_tabs=arrays[5],
        same_camera_pairs=arrays[6],
        num_cameras=C,
        num_points=P,
    )


def _argsort_stable(keys, bound: int):
    """``np.argsort(keys, kind="stable")`` for integer keys in ``[0, bound)``, by 16-bit digits.

    numpy sorts 16-bit integers stably by radix (O(n)) and wider ones by merge sort (several times slower on
    problem-49's camera-pair keys). Keys below 2**16 take one pass, wider keys one pass per 16-bit digit from
    the lowest (least significant digit first, each pass stable).
    """
    keys = np.asarray(keys)
    order = np.argsort((keys & 0xFFFF).astype(np.uint16), kind="stable")
    shift = 16
    while bound > (1 << shift):
        digit = ((keys[order] >> shift) & 0xFFFF).astype(np.uint16)
        order = order[np.argsort(digit, kind="stable")]
        shift += 16
    return order


def _buckets(counts, min_log2=4, slack=0.1, steps_per_octave=2):
    """Bucket of each camera-pair block (or camera) by its pair (observation) count.

    Geometric steps of ``2 ** (1 / steps_per_octave)`` (padding adds at most that factor to the work: a
    power-of-two bucket padded problem-49's pair tables by 46%, half-octave ones by 21%), all counts up
    to ``2**min_log2`` in one bucket, and a bucket merged into the next larger one when that adds at most
    ``slack`` to their padded size: fewer, larger batched products (less per-op overhead, a smaller
    program to compile).
    """
    level = np.ceil(steps_per_octave * np.log2(np.maximum(counts, 1)) - 1e-9).astype(int)
    bucket = np.maximum(level, steps_per_octave * min_log2)
    keys = sorted(set(bucket.tolist()), reverse=True)
    if not keys:
        return bucket
    group = keys[0]
    for k in keys[1:]:
        in_g, in_k = bucket == group, bucket == k
        m_g, m_k = counts[in_g].max(), counts[in_k].max()
        n_g, n_k = in_g.sum(), in_k.sum()
        if (n_g + n_k) * m_g <= (1.0 + slack) * (n_g * m_g + n_k * m_k):
            bucket[in_k] = group
        else:
            group = k
    return bucket


def num_pairs(point_index, num_points: int) -> int:
    """Number of same-point observation pairs (the direct solver's camera-pair block products)."""
    counts = np.bincount(np.asarray(point_index), minlength=num_points).astype(np.int64)
    return int(np.sum(counts * (counts - 1) // 2))
