"""Feature tracks in pixels: :class:`Tracks`, the data type that tracking, files and solvers pass around.

:class:`Tracks` holds pixels with their visibility, confidences and the camera intrinsics (focal length
``l``, principal point ``(o_x, o_y)``, aspect ratio ``a``; Poelman & Kanade 1997 eq. 15).
:meth:`Tracks.normalized` converts to the normalized tracks every solver takes
(:func:`sfm_jax.camera.normalize_tracks`); :func:`tracks_from_normalized` goes the other way. Files are read
and written by :func:`sfm_jax.io.load_tracks` and :func:`sfm_jax.io.save_tracks`.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float

from ._checks import (
    check_focal,
    check_mask,
    check_positive,
    check_principal_point,
    check_weights,
    warn_float32_once,
)
from .camera import denormalize_tracks, normalize_tracks
from .runtime import jit_stored

__all__ = ["Tracks", "tracks_from_normalized"]


@jit_stored
def _normalized(pixels, mask, focal, principal_point, aspect, fill):
    """:meth:`Tracks.normalized` as one compiled program (eagerly, each operation would compile its own)."""
    out = normalize_tracks(pixels, focal, principal_point, aspect)
    return jnp.where(mask[..., None], out, jnp.asarray(fill, dtype=out.dtype))


class Tracks(eqx.Module):
    """Feature tracks in pixels with their visibility, confidences and camera intrinsics.

    Built from normalized tracks by :func:`tracks_from_normalized`, read by :func:`sfm_jax.io.load_tracks`
    and written by :func:`sfm_jax.io.save_tracks`. Arrays are host (numpy) float64 arrays, so loading never
    depends on whether JAX's x64 mode is on.
    """

    pixels: np.ndarray
    """``(F, P, 2)`` image coordinates ``(u, v)`` in pixels (u to the right, v down); NaN where missing."""
    mask: np.ndarray
    """``(F, P)`` bool, True where the point is observed in the frame."""
    weights: np.ndarray | None
    """``(F, P)`` confidence weights (>= 0, zero where missing), or None when the file had none."""
    frame_ids: np.ndarray
    """``(F,)`` the integer frame labels of the file, in order (``arange(F)`` for matrix layouts)."""
    point_ids: np.ndarray
    """``(P,)`` the integer point (track) labels of the file, in order."""
    focal: float | None = eqx.field(static=True, default=None)
    """Focal length ``l`` in pixels (eq. 15), or None when unknown (then :meth:`normalized` refuses)."""
    principal_point: tuple[float, float] = eqx.field(static=True, default=(0.0, 0.0))
    """``(o_x, o_y)`` in pixels."""
    aspect: float = eqx.field(static=True, default=1.0)
    """Aspect ratio ``a`` (v pixels per u pixel)."""
    source: str = eqx.field(static=True, default="")
    """The file the tracks were read from ("" when built in memory)."""

    @property
    def num_frames(self) -> int:
        """F, the number of frames."""
        return int(self.pixels.shape[0])

    @property
    def num_points(self) -> int:
        """P, the number of points (tracks)."""
        return int(self.pixels.shape[1])

    @property
    def missing_fraction(self) -> float:
        """Fraction of the F x P entries that are not observed."""
        return float(1.0 - np.mean(self.mask))

    def with_intrinsics(self, focal=None, principal_point=None, aspect=None) -> Tracks:
        """A copy with the given intrinsics replaced (None keeps the current value)."""
        focal = self.focal if focal is None else check_focal(focal, "focal")
        pp = self.principal_point if principal_point is None else check_principal_point(principal_point)
        aspect = self.aspect if aspect is None else check_positive(aspect, "aspect")
        return dataclasses.replace(self, focal=focal, principal_point=pp, aspect=aspect)

    def normalized(self, fill: float = math.nan):
        """Normalized tracks ``(F, P, 2)`` (unit focal length, principal point at 0, unit aspect).

        Args:
            fill: value put where the point is not observed (NaN by default; solvers take the mask).

        Returns:
            A JAX array in the default float dtype (float64 with x64 enabled).

        Raises:
            ValueError: when the focal length is not known.
        """
        if self.focal is None:
            where = f" of {self.source}" if self.source else ""
            raise ValueError(
                f"the focal length{where} is not known: pass focal=... (CLI: --focal) or write a sidecar "
                '{"focal": ..., "principal_point": [cx, cy]} next to the file'
            )
        warn_float32_once("Tracks.normalized()")
        pixels = np.nan_to_num(np.asarray(self.pixels))
        pp = np.asarray(self.principal_point, float)
        return _normalized(pixels, np.asarray(self.mask), self.focal, pp, self.aspect, fill)

    def to_pixels(self, tracks):
        """Convert normalized ``(..., 2)`` coordinates back to pixels with these intrinsics."""
        if self.focal is None:
            raise ValueError("the focal length is not known: pass focal=... to load_tracks")
        return denormalize_tracks(tracks, self.focal, self.principal_point, self.aspect)

    def select(self, frames=None, points=None) -> Tracks:
        """A subset: ``frames`` and ``points`` are index arrays or boolean masks (None keeps all)."""
        fi = np.arange(self.num_frames) if frames is None else np.arange(self.num_frames)[np.asarray(frames)]
        pi = np.arange(self.num_points) if points is None else np.arange(self.num_points)[np.asarray(points)]
        w = None if self.weights is None else self.weights[np.ix_(fi, pi)]
        return dataclasses.replace(
            self,
            pixels=self.pixels[np.ix_(fi, pi)],
            mask=self.mask[np.ix_(fi, pi)],
            weights=w,
            frame_ids=self.frame_ids[fi],
            point_ids=self.point_ids[pi],
        )


def tracks_from_normalized(
    tracks: Float[ArrayLike, "F P 2"],
    focal: float,
    principal_point: tuple[float, float] = (0.0, 0.0),
    aspect: float = 1.0,
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
    weights: Float[ArrayLike, "F P"] | None = None,
) -> Tracks:
    """Build :class:`Tracks` in pixels from normalized tracks ``(F, P, 2)`` and intrinsics.

    Args:
        tracks: ``(F, P, 2)`` normalized coordinates (NaN allowed where ``mask`` is False).
        focal: focal length in pixels.
        principal_point: ``(o_x, o_y)`` in pixels.
        aspect: aspect ratio.
        mask: ``(F, P)`` bool visibility (default: where ``tracks`` is finite).
        weights: optional ``(F, P)`` confidences.
    """
    t = np.asarray(tracks, dtype=np.float64)
    if t.ndim != 3 or t.shape[-1] != 2:
        raise ValueError(f"`tracks_from_normalized(tracks=...)` must have shape (F, P, 2); got {t.shape}")
    focal = check_focal(focal, "focal")
    pp = check_principal_point(principal_point)
    aspect = check_positive(aspect, "aspect")
    if mask is None:
        m = np.all(np.isfinite(t), axis=-1)
    else:
        m = np.asarray(check_mask("tracks_from_normalized", mask, t.shape[:2]))
    px = np.asarray(t) * np.array([focal, focal * aspect]) + np.array(pp)
    px = np.where(m[..., None], px, np.nan)
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        check_weights("tracks_from_normalized", w, m.shape, None, where=m)
        w = np.where(m, w, 0.0)
    return Tracks(
        pixels=px,
        mask=m,
        weights=w,
        frame_ids=np.arange(t.shape[0]),
        point_ids=np.arange(t.shape[1]),
        focal=focal,
        principal_point=pp,
        aspect=aspect,
    )
