"""Self-calibration of one shared focal length from tracks (``sfm-jax reconstruct`` without --focal).

A pipeline over the layers below it: ``factorize`` (paraperspective), ``refine`` at a fallback focal length,
then ``sj.bundle_adjust`` with the focal length free and shared, and ``sj.bundle.intrinsics_covariance`` for
its first-order standard deviation.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import ArrayLike, Float

if TYPE_CHECKING:
    from .tracks import Tracks

__all__ = ["FocalEstimate", "estimate_focal", "FALLBACK_FOCAL_FACTOR", "DETERMINED_RELATIVE_STD"]

FALLBACK_FOCAL_FACTOR = 1.2
"""The fallback focal length is this factor times the tracks' extent (COLMAP's default prior,
1.2 x max(width, height)); it is used when the tracks do not determine the focal length."""
DETERMINED_RELATIVE_STD = 0.1
"""The focal length counts as determined when its first-order standard deviation is below this fraction of
its value."""


@dataclasses.dataclass(frozen=True)
class FocalEstimate:
    """Outcome of :func:`estimate_focal`."""

    estimate: float
    """The focal length (pixels) that minimises the reprojection error, shared by all frames."""
    std: float
    """Its first-order standard deviation (gauge fixed; inf if not determined at all)."""
    determined: bool
    """Whether ``std < DETERMINED_RELATIVE_STD * estimate``."""
    focal: float
    """The focal length to use: ``estimate`` when determined, else ``fallback``."""
    fallback: float
    """The documented fallback, ``FALLBACK_FOCAL_FACTOR`` x the tracks' extent."""
    principal_point: tuple[float, float]
    """The principal point used (given, else the centre of the tracks' bounding box)."""
    message: str
    """One line for the user."""


def _pair(xy) -> tuple[float, float]:
    """A principal point as two Python floats."""
    x, y = (float(c) for c in xy)
    return x, y


def estimate_focal(
    tracks: Tracks,
    *,
    principal_point: tuple[float, float] | Float[ArrayLike, " 2"] | None = None,
    fallback: float | None = None,
) -> FocalEstimate:
    """Estimate one focal length for all frames by bundle adjustment, with its first-order uncertainty.

    Factorize (paraperspective) and refine at the fallback focal length, then ``bundle_adjust`` with the
    ``pinhole`` model, ``f`` shared and free, the principal point fixed, and
    ``intrinsics_covariance`` for the standard deviation (noise estimated from the residuals).

    Args:
        tracks: ``sfm_jax.io.Tracks`` in pixels (its ``focal`` is ignored).
        principal_point: ``(cx, cy)``; default the tracks' own when set (not ``(0, 0)``), else the centre of
            the observed pixels' bounding box.
        fallback: the focal length used when the tracks do not determine it; default
            ``FALLBACK_FOCAL_FACTOR`` x the larger side of the observed pixels' bounding box.
    """
    import jax
    import jax.numpy as jnp

    from . import factorization
    from . import refinement as refine_mod
    from .bundle._adjust import bundle_adjust
    from .bundle._covariance import intrinsics_covariance
    from .bundle._problem import make_problem

    pix = np.asarray(tracks.pixels)[np.asarray(tracks.mask)]
    lo, hi = pix.min(axis=0), pix.max(axis=0)
    if principal_point is None:
        pp = _pair(tracks.principal_point)
        if pp == (0.0, 0.0):
            pp = _pair(0.5 * (lo + hi))
    else:
        pp = _pair(principal_point)
    if fallback is None:
        fallback = FALLBACK_FOCAL_FACTOR * float(max(hi - lo))
    t0 = tracks.with_intrinsics(focal=fallback, principal_point=pp)
    tn = t0.normalized(fill=0.0)
    mask = jnp.asarray(tracks.mask)
    rec = factorization.factorize(tn, "paraperspective", mask=mask, throw=False)
    rec = refine_mod.refine(tn, rec, mask=mask, throw=False)
    f_idx, p_idx = np.nonzero(np.asarray(tracks.mask))
    obs = np.asarray(tracks.pixels)[f_idx, p_idx]
    prob = make_problem(
        obs, f_idx, p_idx, rec.rotations, rec.positions, rec.points, np.array([fallback, *pp]), "pinhole"
    )
    fixed = ("cx", "cy")
    res = bundle_adjust(prob, shared_intrinsics=True, fixed=fixed, throw=False)
    cov = intrinsics_covariance(res.problem, shared_intrinsics=True, fixed=fixed)
    jax.block_until_ready(cov.std)
    f_hat = float(cov.values[0])
    std = float(cov.std[0])
    if not np.isfinite(std):
        std = float("inf")
    determined = bool(np.isfinite(f_hat) and f_hat > 0 and std < DETERMINED_RELATIVE_STD * abs(f_hat))
    focal = f_hat if determined else fallback
    if determined:
        msg = f"focal {f_hat:,.0f} +/- {std:,.0f} px (estimated from the tracks, one for all frames)"
    else:
        msg = (
            f"focal {f_hat:,.0f} +/- {std:,.0f} px: not determined by these tracks; using the fallback "
            f"{fallback:,.0f} px ({FALLBACK_FOCAL_FACTOR:g} x the tracks' extent; pass --focal if known)"
        )
    return FocalEstimate(
        estimate=f_hat,
        std=std,
        determined=determined,
        focal=float(focal),
        fallback=float(fallback),
        principal_point=pp,
        message=msg,
    )
