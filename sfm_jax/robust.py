"""Robust reconstruction (Poelman & Kanade 1997 section 7.1): feature rejection and the robust loop.

:func:`reject_outliers` flags the features a reconstruction explains badly::

    out = sj.reject_outliers(tracks, rec)
    rec = sj.refine(tracks, rec, mask=out.mask)

:func:`reconstruct_robust` is the paper's loop: factorize, then reject, re-factorize and refine, twice.

Poelman & Kanade (1997, section 7.1) ran the whole recovery, flagged the features whose mean
reprojection error exceeded twice the average, and re-ran the recovery on the others.
:func:`reconstruct_robust` does that ``rounds`` times (default 2), with the refinement of section 5 after
each re-factorization::

    rec = factorize(tracks, mask=m)                         # section 7.2 when m has holes
    for round in range(rounds):
        m = reject_outliers(tracks, latest, factor, mask=m).mask
        rec = factorize(tracks, mask=m, init=(rec.M, rec.T), num_starts=1)  # re-factorize, warm
        latest = refine(tracks, rec, mask=m)                  # perspective refinement (section 5)

Re-factorizing matters on real tracks: the first factorization was fitted with the slipping features
still in, so refining from it starts from cameras those features pulled away; a fresh affine fit on the
kept features gives the refinement a start they have not biased. That fit starts from the previous
factorization (``warm_start``): removing observations moves the affine optimum only a little, and one start
from the old one reaches it in a few steps, where the random starts take dozens.

**One compilation.** Rejected features are *masked* (their observations set to missing), not dropped, so
every round solves a problem of the same shape: the low-rank solver's pattern padding is sticky per
shape (:func:`sfm_jax.lowrank.low_rank`), and the refinement takes the mask, so the loop compiles its
solvers once. A masked-out feature keeps its slot in ``points`` (its coordinates are not determined;
``keep`` says which are).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float

from ._checks import AffineModel, check_mask, check_tracks, is_concrete, observed_mask
from ._results import raise_if_failed
from .camera import project
from .factorization import factorize
from .reconstruction import Reconstruction
from .refinement import refine as _refine
from .refinement._refine import Method
from .runtime import jit_quick_when_small, uses_compilation_cache
from .solve import LMOptions, Loss

__all__ = ["reject_outliers", "OutlierRejection", "RobustReconstruction", "reconstruct_robust"]


class OutlierRejection(eqx.Module):
    """Outcome of :func:`reject_outliers` (section 7.1's feature rejection)."""

    keep: jax.Array
    """``(P,)`` bool: features kept."""
    mask: jax.Array
    """``(F, P)`` bool: observations to use when re-solving (the input mask with rejected features off)."""
    errors: jax.Array
    """``(P,)`` mean absolute reprojection error of each feature over its observed coordinates."""
    threshold: jax.Array
    """The rejection threshold: ``factor`` times the mean error over all observed coordinates."""
    applied: jax.Array
    """Bool: False when the mean error was zero (below sqrt(machine epsilon) times the coordinates' size,
    at least 1: round-off) or not finite; then no feature is rejected (``keep`` is all True), since a zero
    or undefined average is no scale to judge features by."""

    def summary(self) -> str:
        """One line: how many features were kept, and the threshold in normalized image units."""
        import numpy as np

        keep = np.asarray(self.keep)
        if keep.ndim != 1:
            return f"OutlierRejection(batched, keep shape {keep.shape})"
        if not bool(np.asarray(self.applied)):
            return f"no rejection: the mean reprojection error is zero or not finite; all {keep.size} kept"
        threshold = float(np.asarray(self.threshold))
        return (
            f"kept {int(keep.sum())} of {keep.size} features; threshold {threshold:.3g} (normalized image "
            "units, mean absolute error per coordinate)"
        )

    def __repr__(self) -> str:
        try:
            return f"OutlierRejection({self.summary()})"
        except Exception:  # traced values
            return "OutlierRejection(...)"


@uses_compilation_cache
def reject_outliers(
    tracks: Float[ArrayLike, "F P 2"],
    reconstruction: Reconstruction,
    factor: float = 2.0,
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
) -> OutlierRejection:
    """Flag features whose mean reprojection error exceeds ``factor`` times the average (section 7.1).

    The reconstructed measurements come from ``sfm_jax.project`` with the reconstruction's own model. The
    error of a feature is the mean absolute difference between its observed and reconstructed coordinates
    (the elements of W and W^recon); the threshold is ``factor`` times the mean over all observed
    coordinates. Re-solve with the returned mask (the paper re-ran the whole recovery on the kept
    features)::

        out = sj.reject_outliers(tracks, rec)
        rec = sj.refine(tracks, rec, mask=out.mask)   # or factorize(tracks[:, out.keep]) ...

    Args:
        tracks: ``(F, P, 2)`` normalized image coordinates; NaN entries count as missing.
        reconstruction: a ``Reconstruction`` of these tracks.
        factor: the rejection factor (the paper used 2).
        mask: optional ``(F, P)`` bool of observed entries.

    Returns:
        An :class:`OutlierRejection`.
    """
    tracks = check_tracks("reject_outliers", tracks, min_frames=1, min_points=1, check_values=False)
    if mask is not None:
        mask = check_mask("reject_outliers", mask, tracks.shape[:2])
    r = reconstruction
    k = jnp.asarray(factor, tracks.dtype)
    return _rejection_jit(tracks, mask, r.points, r.rotations, r.positions, k, model=r.model)


def _rejection(tracks, mask, points, rotations, positions, factor, model) -> OutlierRejection:
    """:func:`reject_outliers` after its checks (one program)."""
    observed = jnp.all(jnp.isfinite(tracks), axis=-1)
    if mask is not None:
        observed = observed & mask
    recon = project(points, rotations, positions, model)
    err = jnp.where(observed[..., None], jnp.abs(jnp.where(observed[..., None], tracks, 0.0) - recon), 0.0)
    counts = 2.0 * jnp.sum(observed, axis=0)
    per_feature = jnp.sum(err, axis=(0, 2)) / jnp.maximum(counts, 1.0)
    mean = jnp.sum(err) / jnp.maximum(jnp.sum(counts), 1.0)
    threshold = factor * mean
    # A zero mean (an exact or collapsed fit: round-off only) or a non-finite one gives no scale to reject
    # against: below sqrt(eps) of the coordinates' size (at least 1, normalized units are angles).
    size = jnp.maximum(
        jnp.sum(jnp.where(observed[..., None], jnp.abs(tracks), 0.0)) / jnp.maximum(jnp.sum(counts), 1.0), 1.0
    )
    negligible = jnp.sqrt(jnp.finfo(err.dtype).eps) * size
    applied = jnp.isfinite(mean) & (mean > negligible) & jnp.all(jnp.isfinite(per_feature))
    keep = jnp.where(applied, per_feature <= threshold, True)
    return OutlierRejection(
        keep=keep, mask=observed & keep[None, :], errors=per_feature, threshold=threshold, applied=applied
    )


_rejection_jit = jit_quick_when_small(_rejection, static_argnames=("model",))


class RobustReconstruction(eqx.Module):
    """Result of :func:`reconstruct_robust`."""

    reconstruction: Reconstruction
    """The final reconstruction: the last refinement (``refine=True``, model ``"perspective"``) or the last
    factorization. Points of rejected features are in place but not determined by data."""
    factorization: Reconstruction
    """The last (re-)factorization, on the kept features."""
    initial: Reconstruction
    """The first factorization, on every feature."""
    keep: jax.Array
    """``(P,)`` bool: features kept after the last rejection."""
    mask: jax.Array
    """``(F, P)`` bool: observations used by the last round (the input mask less the rejected features)."""
    rejected: jax.Array
    """``(rounds,)`` int: number of features newly rejected in each round."""


@uses_compilation_cache
def reconstruct_robust(
    tracks: Float[ArrayLike, "F P 2"],
    model: AffineModel = "paraperspective",
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
    weights: Float[ArrayLike, "F P"] | None = None,
    rounds: int = 2,
    factor: float = 2.0,
    refine: bool = True,
    method: Method = "joint",
    loss: Loss = "squared",
    loss_scale: float | None = None,
    options: LMOptions | None = None,
    throw: bool = False,
    warm_start: bool = True,
    **lowrank_kwargs,
) -> RobustReconstruction:
    """Factorize, then ``rounds`` times: reject outliers (section 7.1), re-factorize and refine.

    Args:
        tracks: ``(F, P, 2)`` normalized image coordinates (see :func:`sfm_jax.normalize_tracks`); NaN
            marks missing entries.
        model: the factorization model (``"orthographic"``, ``"scaled_orthographic"`` or
            ``"paraperspective"``).
        mask: optional ``(F, P)`` bool of observed entries (combined with the NaN test). The
            factorization always takes the missing-data path (section 7.2), so that every round has the
            same shape; with complete data it is the SVD solution all the same.
        weights: optional ``(F, P)`` confidence weights for the factorization.
        rounds: number of reject / re-factorize / refine rounds (the paper's loop: 2).
        factor: the rejection factor of :func:`sfm_jax.reject_outliers` (the paper used 2).
        refine: refine each re-factorization under full perspective (section 5); the rejection of the
            next round then uses the refined reconstruction.
        method: :func:`sfm_jax.refine`'s ``method``.
        loss: :func:`sfm_jax.refine`'s robust ``loss`` (e.g. ``"huber"`` on real tracks).
        loss_scale: :func:`sfm_jax.refine`'s ``loss_scale``.
        options: the refinement engine's tuning (:class:`sfm_jax.LMOptions`).
        throw: raise when the final reconstruction is not successful, as :func:`sfm_jax.refine` does
            (a ``ResultError`` when called eagerly, at run time under a user's ``jit``); with False
            (default) nothing is raised on numerical outcomes: inspect ``reconstruction.result``.
        warm_start: re-factorize from the previous factorization (its ``M`` and ``T`` as the low-rank
            fit's ``init``, one start, no ridge continuation) rather than from ``num_starts`` random
            starts. The rejection only removes observations, so the previous optimum is next to the new
            one: on templeRing's SIFT tracks (47 x 7,484) and the dinosaur both reach the cost of the
            five random starts in a fraction of their steps (``benchmarks/sift_tracks.py``).
        **lowrank_kwargs: passed to :func:`sfm_jax.factorize` (``num_starts``, ``key``, ...); with
            ``warm_start`` the re-factorizations take one start whatever ``num_starts`` says.

    Returns:
        A :class:`RobustReconstruction`.

    Raises:
        ValueError: for tracks or a mask of the wrong shape, or ``rounds`` < 0.
    """
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 0:
        raise ValueError(f"`reconstruct_robust(rounds=...)` must be an integer >= 0; got {rounds!r}")
    arr = check_tracks("reconstruct_robust", tracks, check_values=False)
    P = arr.shape[1]
    if is_concrete(arr) and is_concrete(mask):  # the loop's glue on the host: no small programs
        xp = np
        vals = np.asarray(arr)
        observed = np.all(np.isfinite(vals), axis=-1)
        if mask is not None:
            observed = observed & np.asarray(check_mask("reconstruct_robust", mask, observed.shape))
        filled = np.where(observed[..., None], vals, 0.0).astype(vals.dtype)
    else:
        xp = jnp
        observed = observed_mask("reconstruct_robust", arr, mask)
        filled = jnp.where(observed[..., None], arr, 0.0)
    refine_kw: dict[str, Any] = dict(
        method=method, loss=loss, loss_scale=loss_scale, options=options, throw=False
    )

    def solve(m, previous):
        kwargs = dict(lowrank_kwargs)
        if warm_start:
            kwargs.update(init=(previous.M, previous.T), num_starts=1)
        rec = factorize(filled, model, mask=m, weights=weights, throw=False, **kwargs)
        if not refine:
            return rec, rec
        return rec, _refine(filled, rec, mask=m, **refine_kw)

    m = observed
    initial = factorize(filled, model, mask=jnp.asarray(m), weights=weights, throw=False, **lowrank_kwargs)
    fact, latest = initial, initial
    keep = xp.ones((P,), bool)
    rejected = []
    for _ in range(rounds):
        out = reject_outliers(filled, latest, factor, mask=m)
        new_keep = keep & (np.asarray(out.keep) if xp is np else out.keep)
        rejected.append(xp.sum(keep & ~new_keep))
        keep = new_keep
        m = observed & keep[None, :]
        fact, latest = solve(jnp.asarray(m), fact)
    out = RobustReconstruction(
        reconstruction=latest,
        factorization=fact,
        initial=initial,
        keep=jnp.asarray(keep),
        mask=jnp.asarray(m),
        rejected=jnp.asarray(xp.asarray(rejected, xp.int32)).reshape(rounds),
    )
    return raise_if_failed(out, latest.result, throw, where="reconstruct_robust")
