"""``reconstruct_images``: one call from pixels to cameras.

Stages (each timed and counted in :attr:`ImageReconstruction.stages`):

1. ``order``: the frames are checked to form a sequence (:mod:`._order`), or put in order;
2. ``track``: :func:`sfm_jax.tracking.track` (pyramidal KLT, forward-backward and affine checks);
3. ``reconstruct``: :func:`sfm_jax.reconstruct_robust` on the tracks normalised by ``K^-1`` per frame
   (missing-data factorization, rejection and perspective refinement; Poelman & Kanade 1997, section 7);
   without intrinsics, one focal length is first estimated by :func:`sfm_jax.calibration.estimate_focal`
   and is free (shared, principal point fixed) in every adjustment from here on, and the stage is
   repeated from the tracks normalised at the focal length it reached until that settles
   (:data:`REFOCUS_TOLERANCE`, :data:`REFOCUS_PASSES`);
4. ``reobserve``: loop closure by guided re-observation and track merging (:mod:`._reobserve`), each
   round followed by :func:`sfm_jax.bundle_adjust`, until a round adds nothing;
5. ``keypoints``: multi-view keypoint refinement against each track's own mean window (:mod:`._keypoints`;
   Lindenberger et al., ICCV 2021, section 3.2);
6. ``bundle``: the final robust :func:`sfm_jax.bundle_adjust` over every observation, repeated after
   dropping the observations beyond each limit of ``final_prune_px``; without intrinsics the shared focal
   length (and ``k1`` where the data support it, :data:`DISTORTION_MIN_GAIN`) is refined, with its
   first-order standard deviation from :func:`sfm_jax.bundle.intrinsics_covariance`.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Literal

import equinox as eqx
import jax
import numpy as np
from jaxtyping import ArrayLike, Real

from .. import bundle as _bundle
from .. import calibration as _calibration
from .. import io as _io
from .. import tracking as _tracking
from .._results import RESULTS, raise_if_failed, result_name
from ..bundle import bundle_adjust
from ..robust import reconstruct_robust
from ._keypoints import reference_frames, refine_keypoints
from ._order import order_by_similarity, sequence_breaks
from ._patches import frame_stacks
from ._reobserve import merge_tracks, project_pixels, reobserve

__all__ = [
    "ImageReconstruction",
    "StageStats",
    "reconstruct_images",
    "DISTORTION_MIN_GAIN",
    "REFOCUS_TOLERANCE",
    "REFOCUS_PASSES",
]

DISTORTION_MIN_GAIN = 0.01
"""Self-calibration keeps the radial ``k1`` only when it lowers the final RMS reprojection error by at least
this fraction (and lies more than three standard deviations from 0)."""

REFOCUS_TOLERANCE = 0.002
"""Self-calibration repeats the reconstruction from the tracks, normalised at the focal length that the
previous one reached, while that moves by more than this fraction of it."""

REFOCUS_PASSES = 4
"""The most reconstructions from the tracks that self-calibration runs for the focal length to settle."""


class StageStats(eqx.Module):
    """Counts and time of one stage of :func:`reconstruct_images`."""

    name: str = eqx.field(static=True)
    """The stage: ``order``, ``track``, ``reconstruct``, ``reobserve``, ``keypoints`` or ``bundle``."""
    seconds: float = eqx.field(static=True)
    """Wall time of the stage (compilation included)."""
    tracks: int = eqx.field(static=True)
    """Tracks (columns with at least two observations) after the stage."""
    observations: int = eqx.field(static=True)
    """Observations after the stage."""
    rms_px: float = eqx.field(static=True)
    """RMS reprojection error per image coordinate (pixels) after the stage; NaN where not solved."""
    note: str = eqx.field(static=True, default="")
    """What else the stage did, in words."""


class ImageReconstruction(eqx.Module):
    """Result of :func:`reconstruct_images`: cameras, points and the tracks they were solved from.

    Conventions are the package's: ``X_cam = R_f (s - t_f)``, rows of ``R_f`` the camera axes (u right, v
    down, viewing direction), pixel ``~ K_f X_cam``, 0-based pixel centres. The gauge (a similarity) is
    arbitrary; frames that are not registered have NaN cameras.
    """

    rotations: jax.Array
    """``(F, 3, 3)`` world-to-camera rotations."""
    positions: jax.Array
    """``(F, 3)`` camera centres."""
    points: jax.Array
    """``(P, 3)`` world points, one per column of :attr:`tracks`."""
    registered: np.ndarray
    """``(F,)`` bool: frames whose camera was solved."""
    intrinsics: jax.Array
    """``(F, 3, 3)`` the calibration matrices used (estimated ones without ``intrinsics``)."""
    tracks: _io.Tracks
    """Every observation used (pixels in the input frames), re-observed ones included."""
    result: RESULTS
    """The final bundle adjustment's outcome (``RESULTS.successful``, ...)."""
    stages: tuple[StageStats, ...]
    """Per-stage statistics, in order."""
    focal: float = eqx.field(static=True)
    """The focal length (pixels): estimated without ``intrinsics``, else the mean of ``K[0, 0]``."""
    focal_std: float = eqx.field(static=True)
    """Its first-order standard deviation (0 when given)."""
    k1: float = eqx.field(static=True)
    """The radial distortion estimated with the focal length (0 when not determined or given)."""
    order: np.ndarray
    """``(F,)`` the order in which the frames were processed (indices into the input)."""
    turned: np.ndarray
    """``(F,)`` bool: frames turned by 180 degrees before tracking (``order="auto"``)."""
    messages: tuple[str, ...] = eqx.field(static=True)
    """Warnings for the user (frames not registered, focal length not determined, ...)."""

    def summary(self) -> str:
        """A few lines: frames registered, focal length, per-stage counts and times, warnings."""
        F = len(self.registered)
        lines = [
            f"{int(self.registered.sum())} of {F} frames registered, {self.tracks.num_points} tracks, "
            f"{int(self.tracks.mask.sum())} observations; result: {result_name(self.result)}",
        ]
        if self.focal_std > 0:
            lines.append(f"focal {self.focal:.1f} +/- {self.focal_std:.1f} px, k1 {self.k1:.4g} (estimated)")
        for s in self.stages:
            rms = "" if not np.isfinite(s.rms_px) else f", RMS {s.rms_px:.3f} px"
            note = f"; {s.note}" if s.note else ""
            lines.append(
                f"  {s.name}: {s.seconds:.1f} s, {s.tracks} tracks, {s.observations} observations{rms}{note}"
            )
        missing = np.nonzero(~self.registered)[0]
        if len(missing):
            lines.append(f"not registered: frames {', '.join(str(int(f)) for f in missing)}")
        lines.extend(self.messages)
        return "\n".join(lines)


def _intrinsics(intrinsics, F, H, W) -> np.ndarray | None:
    if intrinsics is None:
        return None
    K = np.asarray(intrinsics, np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (F, 3, 3)).copy()
    if K.shape != (F, 3, 3):
        raise ValueError(
            f"`reconstruct_images(intrinsics=...)` must be None, (3, 3) or ({F}, 3, 3); got "
            f"{tuple(np.shape(intrinsics))}"
        )
    bad = ~np.isfinite(K).all(axis=(1, 2)) | (K[:, 0, 0] <= 0) | (K[:, 1, 1] <= 0)
    bad |= (np.abs(K[:, 1, 0]) > 0) | (np.abs(K[:, 2] - [0, 0, 1]).max(-1) > 0)
    if bad.any():
        raise ValueError(
            "`reconstruct_images(intrinsics=...)` must be upper triangular with positive "
            f"focal lengths and last row (0, 0, 1); frame {int(np.argmax(bad))} is not"
        )
    return K


def _turn_K(K, W, H):
    """Calibration of a frame turned by 180 degrees (its camera turned about the viewing axis)."""
    K = K.copy()
    K[0, 2] = W - 1 - K[0, 2]
    K[1, 2] = H - 1 - K[1, 2]
    return K


def _normalize(pix, K):
    """Pixels ``(..., 2)`` to normalised coordinates by ``K^-1`` (per row of ``K (..., 3, 3)``)."""
    y = (pix[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
    x = (pix[..., 0] - K[..., 0, 2] - K[..., 0, 1] * y) / K[..., 0, 0]
    return np.stack([x, y], -1)


def _errors_px(pix, mask, K, R, pos, S):
    proj, z = project_pixels(K, R, pos, S)
    e = np.linalg.norm(proj - pix, axis=-1)
    return np.where(mask & (z > 0), e, np.where(mask, np.inf, np.nan))


class _State:
    """Host-side working state of the pipeline (pixels in the processed frames)."""

    def __init__(self, pix, mask, K, R, pos, S):
        self.pix, self.mask, self.K, self.R, self.pos, self.S = pix, mask, K, R, pos, S

    def counts(self):
        cols = self.mask.sum(0) >= 2
        return int(cols.sum()), int(self.mask[:, cols].sum())

    def rms(self):
        e = _errors_px(self.pix, self.mask, self.K, self.R, self.pos, self.S)[self.mask]
        e = e[np.isfinite(e)]
        return float(np.sqrt(np.mean(e**2) / 2)) if len(e) else float("nan")

    def prune(self, limit):
        e = _errors_px(self.pix, self.mask, self.K, self.R, self.pos, self.S)
        bad = self.mask & ~(e <= limit)
        self.mask = self.mask & ~bad
        thin = self.mask.sum(0) < 2
        self.mask[:, thin] = False
        return int(bad.sum())

    def solve(self, loss, *, model="normalized", intrinsics=None, fixed=(), throw=False):
        cols = np.nonzero(self.mask.sum(0) >= 2)[0]
        f_idx, j = np.nonzero(self.mask[:, cols])
        p_idx = cols[j]
        pix = self.pix[f_idx, p_idx]
        obs = _normalize(pix, self.K[f_idx]) if model == "normalized" else pix
        intr = np.zeros(0) if intrinsics is None else intrinsics
        prob = _bundle.make_problem(obs, f_idx, j, self.R, self.pos, self.S[cols], intr, model)
        shared = None if model == "normalized" else True
        res = bundle_adjust(prob, loss=loss, shared_intrinsics=shared, fixed=fixed, throw=throw)
        out = res.problem
        R, pos, S = (np.asarray(a) for a in (out.rotations, out.positions, out.points))
        ok = np.isfinite(R).all() and np.isfinite(pos).all() and np.isfinite(S).all()
        f = float(np.asarray(out.intrinsics)[0]) if model != "normalized" else 1.0
        if ok and np.isfinite(f) and f > 0:
            self.R, self.pos = R, pos
            self.S = self.S.copy()
            self.S[cols] = S
            if model != "normalized":  # the shared focal length (principal point fixed)
                self.K = self.K.copy()
                self.K[:, 0, 0] = self.K[:, 1, 1] = f
        return res

    def solve_focal(self, loss, *, throw=False):
        """Adjust with the shared focal length free (pinhole, principal point fixed); ``self.K`` follows."""
        intr = np.array([self.K[0, 0, 0], self.K[0, 0, 2], self.K[0, 1, 2]])
        return self.solve(loss, model="pinhole", intrinsics=intr, fixed=_PRINCIPAL_POINT, throw=throw)


#: The intrinsics held fixed when the shared focal length is free (COLMAP's convention).
_PRINCIPAL_POINT = ("cx", "cy")


def _focal_and_std(res) -> tuple[float, float]:
    """The shared focal length of a :meth:`_State.solve_focal` result and its first-order sigma (pixels)."""
    cov = _bundle.intrinsics_covariance(res.problem, shared_intrinsics=True, fixed=_PRINCIPAL_POINT)
    return float(np.asarray(cov.values)[0]), float(np.asarray(cov.std)[0])


def _shared_K(focal: float, pp: tuple[float, float], num_frames: int) -> np.ndarray:
    """``(num_frames, 3, 3)`` copies of the pinhole K with one focal length and principal point ``pp``."""
    K = np.array([[focal, 0, pp[0]], [0, focal, pp[1]], [0, 0, 1.0]])
    return np.broadcast_to(K, (num_frames, 3, 3)).copy()


def _reconstruct(pix, mask, K, loss, prune_px, *, free: bool):
    """``reconstruct_robust`` on the tracks normalised by ``K``, then one adjustment (stage 3).

    With ``free``, the adjustment has the shared focal length free when its covariance determines it
    (relative sigma below ``DETERMINED_RELATIVE_STD``), and the reconstruction is repeated from the tracks
    normalised at the focal length reached while that moves by more than :data:`REFOCUS_TOLERANCE` (at
    most :data:`REFOCUS_PASSES` reconstructions): the rejections and the starting cameras of
    ``reconstruct_robust`` depend on the focal length the tracks were normalised by, and from a poor one
    the adjustment settles short of the focal length the tracks support (on the templeRing 1480 px from a
    first estimate of 1001 px, 1528 px from 1480 px or from the calibration's 1520 px).

    Returns:
        ``(state, adjustment, robust reconstruction, focals)``: ``focals`` the focal length each
        reconstruction was normalised by and then the last one reached, ``[K[0, 0, 0]]`` where the focal
        length was not free.
    """
    focals = [float(K[0, 0, 0])]
    while True:
        xy = np.where(mask[..., None], _normalize(pix, K[:, None]), 0.0)
        rob = reconstruct_robust(xy, mask=mask, loss=loss)
        rec = rob.reconstruction
        R0, pos0, S0 = (np.asarray(a) for a in (rec.rotations, rec.positions, rec.points))
        st = _State(pix, mask & np.asarray(rob.keep)[None], K, R0, pos0, S0)
        st.prune(prune_px)
        if free:
            res = st.solve_focal(loss)
            f1, s1 = _focal_and_std(res)
            if np.isfinite(f1) and f1 > 0 and s1 < _calibration.DETERMINED_RELATIVE_STD * f1:
                focals.append(float(st.K[0, 0, 0]))
                moved = abs(focals[-1] - focals[-2]) > REFOCUS_TOLERANCE * focals[-1]
                if moved and len(focals) <= REFOCUS_PASSES:
                    K = st.K.copy()
                    continue
                return st, res, rob, focals
            # not determined: held fixed at the first estimate (or, in a repeat, where the previous
            # reconstruction had taken it; the later adjustments free it again)
            st.K = K.copy()
        res = st.solve(loss)
        if len(focals) > 1:
            focals.append(focals[-1])
        return st, res, rob, focals


def reconstruct_images(
    images: Real[ArrayLike, "F H W"] | str | os.PathLike | Sequence,
    *,
    intrinsics: Real[ArrayLike, "3 3"] | Real[ArrayLike, "F 3 3"] | None = None,
    progress: bool | Callable[[str, int, int], object] = False,
    order: Literal["given", "auto"] = "given",
    loss: Literal["squared", "huber", "cauchy"] = "huber",
    reobserve_rounds: int = 4,
    keypoints: bool = True,
    min_length: int = 3,
    prune_px: float = 2.0,
    final_prune_px: Sequence[float] = (1.0, 0.8),
    min_observations: int = 12,
    throw: bool = False,
    **track_options,
) -> ImageReconstruction:
    """Cameras and points from an image sequence: track, reconstruct, close loops, refine keypoints, adjust.

    Args:
        images: ``(F, H, W)`` uint8 or float in [0, 1], or a list of paths, a glob or a folder
            (:func:`sfm_jax.io.load_images`), as for :func:`sfm_jax.tracking.track`.
        intrinsics: None (self-calibration: one focal length shared by all frames, principal point at the
            image centre, with the radial ``k1`` when the data determine it; the reconstruction is
            repeated at the focal length it reaches until that settles), a ``(3, 3)`` calibration
            matrix shared by all frames or ``(F, 3, 3)`` per frame. Skew and any principal point (inside
            the image or not) are allowed: the tracks are normalised by ``K^-1``.
        progress: True for lines on stderr and the tracker's bar, or a callable ``f(stage, done, total)``.
        order: ``"given"``: the frames must form a sequence; a ``ValueError`` names the neighbours that
            do not (too few features tracked between them, or one turned upside down). ``"auto"``: the
            frames are put in order by thumbnail similarity, and frames turned by 180 degrees relative to
            the others are turned back (their cameras are reported for the input frames).
        loss: the robust loss of every refinement and bundle adjustment.
        reobserve_rounds: the most rounds of guided re-observation (0 = no loop closure).
        keypoints: run the multi-view keypoint refinement.
        min_length: tracks observed in fewer frames are dropped after tracking.
        prune_px: observations farther than this (pixels) from their reprojection are dropped after each
            adjustment.
        final_prune_px: after the final adjustment, the observations farther than each of these (pixels,
            in turn) from their reprojection are dropped and the adjustment repeated (a trimmed robust
            fit: the last limit is about twice the reprojection RMS per coordinate of well-tracked
            features); ``()`` for one adjustment.
        min_observations: frames with fewer tracked observations are not registered.
        throw: raise when the final bundle adjustment is not successful (refine's meaning); frames that
            cannot be registered never raise: see :attr:`ImageReconstruction.registered`.
        **track_options: options of :func:`sfm_jax.tracking.track` (``window``, ``max_features``, ...).

    Returns:
        An :class:`ImageReconstruction`.

    Raises:
        ValueError: for bad images, intrinsics or options, and for frames that do not form a sequence
            with ``order="given"``.
    """
    if order not in ("given", "auto"):
        raise ValueError(f"`reconstruct_images(order=...)` must be 'given' or 'auto'; got {order!r}")
    if isinstance(reobserve_rounds, bool) or not isinstance(reobserve_rounds, int) or reobserve_rounds < 0:
        raise ValueError(
            f"`reconstruct_images(reobserve_rounds=...)` must be an integer >= 0; got {reobserve_rounds!r}"
        )
    final_prune_px = tuple(final_prune_px)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in final_prune_px):
        raise ValueError(
            f"`reconstruct_images(final_prune_px=...)` must be positive pixel limits; got {final_prune_px!r}"
        )
    if isinstance(images, (str, os.PathLike)) or (
        isinstance(images, (list, tuple)) and images and isinstance(images[0], (str, os.PathLike))
    ):
        frames = np.asarray(_io.load_images(images))
    else:
        frames = np.asarray(images)
    if frames.ndim != 3 or frames.shape[0] < 3:
        raise ValueError(
            f"`reconstruct_images(images=...)` must be at least 3 frames (F, H, W); got shape {frames.shape}"
        )
    F, H, W = frames.shape
    K_in = _intrinsics(intrinsics, F, H, W)
    stages: list[StageStats] = []
    messages: list[str] = []

    def say(stage, done, total):
        if callable(progress):
            progress(stage, done, total)
        elif progress:
            print(f"[{done}/{total}] {stage}", file=sys.stderr, flush=True)

    clock = [time.perf_counter()]

    def stage(name, st, note="", counts=(0, 0)):
        now = time.perf_counter()
        t, o = st.counts() if st is not None else counts
        stages.append(
            StageStats(name, now - clock[0], t, o, st.rms() if st is not None else float("nan"), note)
        )
        clock[0] = now

    total = 6
    # 1. order
    say("order", 1, total)
    if order == "auto":
        perm, turned = order_by_similarity(frames)
    else:
        perm, turned = np.arange(F), np.zeros(F, bool)
    work = frames[perm].copy()
    for k, f in enumerate(perm):
        if turned[f]:
            work[k] = work[k][::-1, ::-1]
    stage("order", None, "put in order by similarity" if order == "auto" else "as given", (0, 0))
    # 2. track
    say("track", 2, total)
    bar = (lambda d, t: progress("track", d, t)) if callable(progress) else bool(progress)
    track_options = {"coarse_epsilon": None, **track_options}  # epsilon at every level, as tuned here
    tr = _tracking.track(work, progress=bar, **track_options)
    tk = tr.to_tracks(min_length=min_length)
    pix, mask = np.asarray(tk.pixels, np.float64), np.asarray(tk.mask, bool)
    common = (mask[:-1] & mask[1:]).sum(1)
    if order == "given":
        breaks = sequence_breaks(work, common)
        if breaks:
            raise ValueError(
                "`reconstruct_images(images=...)`: the frames do not form a sequence: "
                + "; ".join(breaks)
                + ". Pass order='auto' to put them in order by similarity"
            )
    stage("track", None, tr.summary(), (mask.shape[1], int(mask.sum())))
    # which frames can be registered
    reg = mask.sum(1) >= min_observations
    sub = np.nonzero(reg)[0]
    pix, mask = pix[sub], mask[sub]
    # 3. reconstruct
    say("reconstruct", 3, total)
    focal, focal_std, k1, est_determined, est_message = float("nan"), 0.0, 0.0, True, ""
    pp = ((W - 1) / 2.0, (H - 1) / 2.0)
    if K_in is None:
        est = _calibration.estimate_focal(
            _io.Tracks(
                pixels=np.where(mask[..., None], pix, np.nan),
                mask=mask,
                weights=None,
                frame_ids=np.arange(len(sub)),
                point_ids=np.arange(mask.shape[1]),
                principal_point=pp,
            ),
            principal_point=pp,
        )
        focal, est_determined, est_message = est.focal, est.determined, est.message
        Kw = _shared_K(focal, pp, F)
    else:
        Kw = np.stack([_turn_K(K_in[f], W, H) if turned[f] else K_in[f] for f in perm])
    K = Kw[sub]
    st, res, rob, focals = _reconstruct(pix, mask, K, loss, prune_px, free=K_in is None)
    free_focal = len(focals) > 1
    st.prune(prune_px)
    note = f"{int(np.sum(np.asarray(rob.rejected)))} tracks rejected"
    if free_focal:
        note += "; focal " + " -> ".join(f"{f:.1f}" for f in focals) + " px"
    stage("reconstruct", st, note)
    # 4. reobserve
    margin = 24
    stacks = frame_stacks(work[sub], margin)
    added_total = merged_total = 0
    for r in range(reobserve_rounds):
        say(f"reobserve (round {r + 1})", 4, total)
        valid = (st.mask.sum(0) >= 2) & np.isfinite(st.S).all(-1)
        st.pix, st.mask, _, added = reobserve(
            stacks, st.pix, st.mask, st.K, st.R, st.pos, st.S, valid, margin=margin
        )
        st.pix, st.mask, merged = merge_tracks(st.pix, st.mask)
        added_total += added
        merged_total += merged
        if added == 0 and merged == 0:
            break
        res = st.solve_focal(loss) if free_focal else st.solve(loss)
        st.prune(prune_px)
    if reobserve_rounds:
        stage("reobserve", st, f"{added_total} observations added, {merged_total} tracks merged")
    # 5. keypoints
    if keypoints:
        say("keypoints", 5, total)
        ref = reference_frames(st.mask, st.S, st.pos)
        st.pix, kr = refine_keypoints(stacks, st.pix, st.mask, ref, margin=margin)
        st.prune(prune_px)
        stage(
            "keypoints",
            st,
            f"{kr.moved} observations moved (median {kr.median_shift:.2f} px), {kr.kept} kept",
        )
    # 6. bundle: adjust, then drop the observations beyond each limit of final_prune_px and adjust again
    say("bundle", 6, total)
    adjust = st.solve_focal if free_focal else st.solve
    for k, lim in enumerate((None, *final_prune_px)):
        if lim is not None:
            st.prune(lim)
        res = adjust(loss, throw=throw and k == len(final_prune_px))
    if K_in is None and not free_focal:  # the focal length stays at the first estimate
        if not est_determined:
            messages.append(est_message)
    elif K_in is None:
        focal, focal_std = _focal_and_std(res)
        # k1 where the data support it: significant, and lowering the RMS error noticeably (a k1 that
        # only trades off against the focal length, as it does in a narrow field of view, is not kept)
        trial = _State(st.pix, st.mask, st.K, st.R, st.pos, st.S)
        intr = np.array([focal, pp[0], pp[1], 0.0, 0.0])
        res_r = trial.solve(loss, model="radial", intrinsics=intr, fixed=("cx", "cy", "k2"))
        cov_r = _bundle.intrinsics_covariance(res_r.problem, shared_intrinsics=True, fixed=("cx", "cy", "k2"))
        f_r, k1_r = (float(v) for v in np.asarray(cov_r.values))
        fs_r, k1_std = (float(v) for v in np.asarray(cov_r.std))
        gain = 1.0 - float(res_r.stats.rms) / float(res.stats.rms)
        if abs(k1_r) > 3 * k1_std and gain >= DISTORTION_MIN_GAIN:
            if throw:
                raise_if_failed(res_r, res_r.result, True, where="reconstruct_images")
            st, res, focal, focal_std, k1 = trial, res_r, f_r, fs_r, k1_r
            messages.append(f"radial distortion k1 = {k1:.4g} +/- {k1_std:.2g} (not applied to .intrinsics)")
        st.K = _shared_K(focal, pp, K.shape[0])
        Kw = _shared_K(focal, pp, F)
    else:
        focal = float(np.mean(K_in[:, 0, 0]))
    st.prune(final_prune_px[-1] if final_prune_px else prune_px)
    stage("bundle", st, f"{int(res.stats.num_steps)} LM steps")
    # back to the input frames
    registered = np.zeros(F, bool)
    obs_per_frame = st.mask.sum(1)
    ok = (obs_per_frame >= 6) & np.isfinite(st.R).all(axis=(1, 2)) & np.isfinite(st.pos).all(1)
    R_all = np.full((F, 3, 3), np.nan)
    pos_all = np.full((F, 3), np.nan)
    for k, s in enumerate(sub):
        f = perm[s]
        if ok[k]:
            registered[f] = True
            Rk = st.R[k]
            R_all[f] = np.diag([-1.0, -1.0, 1.0]) @ Rk if turned[f] else Rk
            pos_all[f] = st.pos[k]
    K_out = np.empty((F, 3, 3))
    for k, f in enumerate(perm):
        K_out[f] = _turn_K(Kw[k], W, H) if turned[f] else Kw[k]
    cols = np.nonzero(st.mask.sum(0) >= 2)[0]
    pix_out = np.full((F, len(cols), 2), np.nan)
    mask_out = np.zeros((F, len(cols)), bool)
    for k, s in enumerate(sub):
        f = perm[s]
        m = st.mask[k, cols]
        q = st.pix[k, cols]
        if turned[f]:
            q = np.stack([W - 1 - q[:, 0], H - 1 - q[:, 1]], -1)
        pix_out[f] = np.where(m[:, None], q, np.nan)
        mask_out[f] = m
    missing = [int(f) for f in range(F) if not registered[f]]
    if missing:
        messages.append(f"frames {missing} could not be registered (too few tracked features)")
    tracks = _io.Tracks(
        pixels=pix_out,
        mask=mask_out,
        weights=None,
        frame_ids=np.arange(F),
        point_ids=cols,
        focal=focal if np.isfinite(focal) else None,
        principal_point=pp,
    )
    return ImageReconstruction(
        rotations=jax.numpy.asarray(R_all),
        positions=jax.numpy.asarray(pos_all),
        points=jax.numpy.asarray(st.S[cols]),
        registered=registered,
        intrinsics=jax.numpy.asarray(K_out),
        tracks=tracks,
        result=res.result,
        stages=tuple(stages),
        focal=float(focal),
        focal_std=float(focal_std),
        k1=float(k1),
        order=np.asarray(perm),
        turned=turned,
        messages=tuple(messages),
    )
