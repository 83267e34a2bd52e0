"""The verb :func:`factorize`: argument checks, then the complete-data or the missing-data path."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float

from .._checks import (
    MODELS_AFFINE,
    AffineModel,
    check_mask,
    check_option,
    check_tracks,
    check_weights,
    is_concrete,
    observed_mask,
    warn_if_pixels,
)
from .._results import RESULTS, raise_if_failed
from ..camera import measurement_matrix
from ..reconstruction import Reconstruction
from ..runtime import jit_quick_when_small, use_default_compilation_cache
from . import metric
from ._metric_step import RANK_RTOL, UNIQUE_RTOL, _from_affine_factors
from ._missing import _factorize_missing
from ._svd import _rank3, register

__all__ = ["factorize"]


def _factorize_full_impl(tracks, model, rank_rtol, unique_rtol, psd_rtol):
    # W is materialized once (the optimization barrier keeps XLA from fusing the (F, P, 2) -> (2F, P)
    # transpose into every consumer, which made the Gram matrix and the reprojection 2x slower).
    W = jax.lax.optimization_barrier(measurement_matrix(tracks))
    T, Wstar = register(W)
    Mhat, Shat, s = _rank3(Wstar)
    finite = jnp.all(jnp.isfinite(W))
    result0 = RESULTS.where(finite, RESULTS.successful, RESULTS.nonfinite)
    obs = jnp.ones(tracks.shape[:2], bool)
    return _from_affine_factors(Mhat, Shat, T, s, W, obs, model, result0, rank_rtol, unique_rtol, psd_rtol)


# Small problems compile quickly (sfm_jax.runtime.jit_quick_when_small); vmapped callers trace it inline.
_factorize_full = jit_quick_when_small(
    _factorize_full_impl, static_argnames=("model", "rank_rtol", "unique_rtol", "psd_rtol")
)


def factorize(
    tracks: Float[ArrayLike, "F P 2"],
    model: AffineModel = "paraperspective",
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
    weights: Float[ArrayLike, "F P"] | None = None,
    throw: bool = True,
    rank_rtol: float = RANK_RTOL,
    unique_rtol: float = UNIQUE_RTOL,
    psd_rtol: float = metric.PSD_RTOL,
    **lowrank_kwargs,
) -> Reconstruction:
    """Recover shape and motion by affine factorization (Poelman & Kanade 1997, sections 3-4, appendix B).

    Args:
        tracks: ``(F, P, 2)`` image coordinates in normalized units (unit focal length, principal point
            0; see :func:`sfm_jax.normalize_tracks`), F >= 3 frames, P >= 4 points.
        model: ``"orthographic"`` (Tomasi-Kanade), ``"scaled_orthographic"`` (appendix B) or
            ``"paraperspective"`` (section 4).
        mask: optional ``(F, P)`` boolean, true where a point is observed; a non-finite entry is
            missing too (the package's convention: "observed and finite"; eagerly, a non-finite entry
            the mask calls observed raises). With a mask (or weights) the SVD of W* is replaced by the
            weighted low-rank fit of :func:`sfm_jax.lowrank.affine_low_rank` (section 7.2); entries of
            ``tracks`` where the mask is false are ignored (may be NaN).
        weights: optional ``(F, P)`` non-negative confidence weights (inverse variances) of the
            observations; 0 drops one.
        throw: raise (at run time, through ``eqx.error_if``) when ``result`` is not successful. Use
            ``throw=False`` under ``jax.vmap`` and in Monte Carlo studies and inspect ``result``.
        rank_rtol: relative threshold on sigma_3 / sigma_1 for ``RESULTS.rank_deficient``
            (:data:`RANK_RTOL`).
        unique_rtol: relative threshold on the smallest singular value of Hu & Ahuja's D for
            ``RESULTS.not_unique`` (:data:`UNIQUE_RTOL`).
        psd_rtol: relative eigenvalue floor of Q (:data:`sfm_jax.factorization.metric.PSD_RTOL`).
        **lowrank_kwargs: passed to ``affine_low_rank`` on the missing-data path (``key``,
            ``num_starts`` (default 5: the start with the lowest weighted residual is used; one start
            can fall into a local minimum on real tracks), ``max_steps``, ``rtol``, ``damping``,
            ``max_trials``, ``vmap_starts``, ``init``). ``init=(M (2F, 3), T (2F,))``, e.g. ``(rec.M,
            rec.T)`` of a factorization of the same tracks under another mask, is a warm start: the
            first start begins there (no ridge continuation), the other ``num_starts - 1`` are random.
            Up to 5 starts, warm or cold, share one compiled program. The fit's per-start statuses are
            not kept; its best start's status becomes ``result`` (``stagnated`` or ``not_converged``
            included).

    Returns:
        A :class:`~sfm_jax.Reconstruction` in the first-frame gauge (``rotations[0] = I``, centroid at
        the origin, z_1 = 1; for orthographic the scale is the data's and the depths are ones), with
        ``singular_values`` of W*, the metric matrix ``Q`` (``Q = A A^T``, ``M = M̂ A``) and ``mirror``,
        the mirror-conjugate solution (see the module docstring). ``result`` is ``successful``,
        ``rank_deficient`` (sigma_3 of W* negligible: planar or collinear points, or no rotation),
        ``degenerate`` (all points at one image position: sigma_1 of W* negligible, :data:`SPREAD_RTOL`),
        ``not_unique`` (rank D < 6, e.g. only two distinct views), ``not_positive_definite`` (Q was
        corrected), ``nonfinite``, or a code of the low-rank fit. Degenerate data give a finite
        reconstruction with such a code, never NaN marked successful.

    Uses a persistent compilation cache unless opted out (``SFM_JAX_CACHE=0``; see
    :func:`sfm_jax.runtime.use_default_compilation_cache`).

    Raises:
        ValueError: for tracks not of shape (F, P, 2) with F >= 3 and P >= 4, non-finite tracks (when
            concrete and no mask is given), all points identical, an unknown ``model``, or a mask /
            weights of the wrong shape.
    """
    check_option("factorize", "model", model, MODELS_AFFINE)
    use_default_compilation_cache()
    if mask is None and weights is None:
        if lowrank_kwargs:
            raise ValueError(
                "`factorize(**lowrank_kwargs)` apply only with mask= or weights=; "
                f"got {sorted(lowrank_kwargs)}"
            )
        tracks = check_tracks("factorize", tracks)
        warn_if_pixels("factorize", tracks)
        rec = _factorize_full(tracks, model, float(rank_rtol), float(unique_rtol), float(psd_rtol))
        return raise_if_failed(rec, rec.result, throw, where="factorize")

    arr = check_tracks("factorize", tracks, check_values=False)  # NaN marks missing entries here
    F, P = arr.shape[:2]
    if is_concrete(arr) and is_concrete(mask) and is_concrete(weights):
        # Checked and prepared on the host (NumPy): the solve is then one compiled program.
        vals = np.asarray(arr)
        finite = np.all(np.isfinite(vals), axis=-1)
        if mask is None:
            mask = finite
        else:
            given = np.asarray(mask)
            if given.shape != (F, P):
                raise ValueError(f"`factorize(mask=...)` must have shape {(F, P)}; got {tuple(given.shape)}")
            given = given.astype(bool)
            bad = int(np.sum(~np.isfinite(vals[given])))
            if bad:
                raise ValueError(
                    f"`factorize(tracks=...)` must be finite where observed; got {bad} non-finite values"
                )
            mask = given & finite
        if weights is not None:
            weights = np.asarray(check_weights("factorize", weights, (F, P), arr.dtype))
        warn_if_pixels("factorize", vals, mask)
    else:
        given = None if mask is None else check_mask("factorize", mask, (F, P))
        if weights is not None:
            weights = check_weights("factorize", weights, (F, P), arr.dtype)
        mask = observed_mask("factorize", arr, given)  # under jit a non-finite entry counts as missing
        warn_if_pixels("factorize", arr, mask)
    rec = _factorize_missing(
        arr, mask, weights, model, float(rank_rtol), float(unique_rtol), float(psd_rtol), dict(lowrank_kwargs)
    )
    return raise_if_failed(rec, rec.result, throw, where="factorize")
