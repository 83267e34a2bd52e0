"""The outcome of :func:`sfm_jax.tracking.track`: status codes, the options, the result with its tracks."""

from __future__ import annotations

import dataclasses
import enum

import equinox as eqx
import numpy as np
from jaxtyping import Bool, Float, Int, Int8

__all__ = ["TrackStatus", "TrackOptions", "TrackResult"]


class TrackStatus(enum.IntEnum):
    """Per-observation status codes of :class:`TrackResult` (``status[f, p]``)."""

    TRACKED = 0
    """Tracked into this frame from the previous one; all checks passed."""
    NEW = 1
    """The track starts here (a given point in frame 0, or a detection)."""
    INACTIVE = 2
    """No observation: before the track starts or after it was lost."""
    LOST_OUT = 3
    """Lost: the point left the image (or a given start point lies outside it)."""
    LOST_EIGEN = 4
    """Lost: the minimum eigenvalue of the window's gradient matrix fell below ``min_eigenvalue``."""
    LOST_FB = 5
    """Lost: the forward-backward error exceeded ``fb_threshold`` pixels."""
    LOST_DISSIMILAR = 6
    """Lost: the affine dissimilarity to the first appearance exceeded ``max_dissimilarity``."""
    LOST_NONFINITE = 7
    """Lost: the iteration produced a non-finite position."""


_OBSERVED = (TrackStatus.TRACKED, TrackStatus.NEW)


@dataclasses.dataclass(frozen=True)
class TrackOptions:
    """Static settings of :func:`track` (see there)."""

    window: int = 15
    levels: int = 3
    iterations: int = 30
    epsilon: float = 0.01
    coarse_epsilon: float | None = 0.05
    min_eigenvalue: float = 1e-5
    fb_threshold: float | None = 1.0
    max_dissimilarity: float | None = 0.7
    affine_window: int | None = 15
    affine_iterations: int = 2
    affine_every: int = 1
    max_features: int = 500
    quality: float = 0.01
    min_distance: float = 7.0
    block_size: int = 3
    border: int = 3
    redetect: bool | None = None
    redetect_every: int = 1
    chunk: int = 16

    def checked(self) -> TrackOptions:
        """Validate every option; returns self."""

        def bad(name, want):
            raise ValueError(f"`track({name}=...)` must be {want}; got {getattr(self, name)!r}")

        for name in (
            "window",
            "iterations",
            "max_features",
            "block_size",
            "redetect_every",
            "chunk",
            "affine_iterations",
            "affine_every",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | np.integer) and not isinstance(v, bool) and v >= 1):
                bad(name, "a positive int")
        if self.window < 3:
            bad("window", "an int >= 3")
        if not (isinstance(self.levels, int | np.integer) and 0 <= self.levels <= 8):
            bad("levels", "an int in [0, 8]")
        if self.affine_window is not None and not (
            isinstance(self.affine_window, int) and self.affine_window >= 3
        ):
            bad("affine_window", "None or an int >= 3")
        for name in ("epsilon", "min_eigenvalue"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                bad(name, "a finite number >= 0")
        if self.coarse_epsilon is not None and not (
            np.isfinite(self.coarse_epsilon) and self.coarse_epsilon >= 0
        ):
            bad("coarse_epsilon", "None or a finite number >= 0")
        if self.fb_threshold is not None and not (self.fb_threshold > 0):
            bad("fb_threshold", "None or a positive number of pixels")
        if self.max_dissimilarity is not None and not (self.max_dissimilarity > 0):
            bad("max_dissimilarity", "None or a positive number")
        if not (0 < self.quality <= 1):
            bad("quality", "in (0, 1]")
        if not (self.min_distance >= 0):
            bad("min_distance", "a number >= 0")
        if self.block_size % 2 != 1:
            bad("block_size", "odd")
        return self

    @property
    def awin(self) -> int:
        """The affine-check window (defaults to ``window``)."""
        return self.window if self.affine_window is None else self.affine_window


class TrackResult(eqx.Module):
    """Result of :func:`track`: feature tracks in the meaning of :class:`sfm_jax.Tracks`.

    Columns are tracks: the given start points first, in their order, then the detected tracks in the
    order in which they start (frame, then strength). Convert with :meth:`to_tracks` for
    :func:`sfm_jax.io.save_tracks`, :func:`sfm_jax.factorize` (``mask=``) and :func:`sfm_jax.refine`.
    """

    pixels: Float[np.ndarray, "F P 2"]
    """``(F, P, 2)`` float64 positions ``(u, v)`` in pixels: 0-based pixel centres, u to the right, v down;
    NaN where the track is not observed."""
    mask: Bool[np.ndarray, "F P"]
    """``(F, P)`` bool, True where observed (status TRACKED or NEW)."""
    status: Int8[np.ndarray, "F P"]
    """``(F, P)`` int8 :class:`TrackStatus` codes: why an observation is missing (LOST_* in the frame
    where the track was lost, INACTIVE before its start and after its loss)."""
    fb_error: Float[np.ndarray, "F P"]
    """``(F, P)`` forward-backward error in pixels (Kalal et al. 2010) of the step into each frame; NaN
    where not computed (frame of the start, inactive, or the check off)."""
    dissimilarity: Float[np.ndarray, "F P"]
    """``(F, P)`` Shi-Tomasi affine dissimilarity to the first appearance, sqrt(1 - ncc^2) of the
    affinely aligned, gain/bias-normalised windows (0 = identical); NaN where not computed."""
    min_eigenvalue: Float[np.ndarray, "F P"]
    """``(F, P)`` minimum eigenvalue per pixel of the window's gradient matrix in the previous frame
    (intensities in [0, 1]); NaN where not computed."""
    image_size: tuple[int, int] = eqx.field(static=True)
    """``(width, height)`` of the images in pixels."""
    options: TrackOptions = eqx.field(static=True)
    """The settings used."""
    num_given: int = eqx.field(static=True, default=0)
    """How many of the columns are the given start points (they come first)."""

    @property
    def num_frames(self) -> int:
        """F."""
        return int(self.pixels.shape[0])

    @property
    def num_points(self) -> int:
        """P, the number of tracks (columns)."""
        return int(self.pixels.shape[1])

    @property
    def lengths(self) -> Int[np.ndarray, " P"]:
        """``(P,)`` number of frames in which each track is observed."""
        return self.mask.sum(axis=0)

    def summary(self) -> str:
        """A one-paragraph account: tracks, observations, losses by reason."""
        lost = {s.name: int(np.sum(self.status == s)) for s in TrackStatus if s.name.startswith("LOST")}
        lost_text = ", ".join(f"{k.lower()} {v}" for k, v in lost.items() if v)
        alive = int(self.mask[-1].sum())
        return (
            f"{self.num_frames} frames, {self.num_points} tracks ({self.num_given} given), "
            f"{int(self.mask.sum())} observations, {alive} alive in the last frame; losses: "
            f"{lost_text or 'none'}"
        )

    def to_tracks(self, *, focal=None, principal_point=None, aspect=1.0, min_length: int = 2):
        """The tracks as :class:`sfm_jax.Tracks` (pixels, mask; ``point_ids`` are column indices).

        Args:
            focal: focal length in pixels (optional; needed by ``Tracks.normalized``).
            principal_point: ``(cx, cy)``; default the image centre ``((W - 1) / 2, (H - 1) / 2)``.
            aspect: aspect ratio.
            min_length: drop tracks observed in fewer frames (factorization needs 2).
        """
        from ..tracks import Tracks

        keep = self.lengths >= min_length
        w, h = self.image_size
        pp: tuple[float, float] = (
            ((w - 1) / 2.0, (h - 1) / 2.0)
            if principal_point is None
            else (float(principal_point[0]), float(principal_point[1]))
        )
        return Tracks(
            pixels=np.where(self.mask[..., None], self.pixels, np.nan)[:, keep],
            mask=self.mask[:, keep].copy(),
            weights=None,
            frame_ids=np.arange(self.num_frames),
            point_ids=np.nonzero(keep)[0],
            focal=None if focal is None else float(focal),
            principal_point=pp,
            aspect=float(aspect),
        )
