"""The analysis: validate the tracks, read rank W, and hand over to the section that applies."""

from __future__ import annotations

import math
from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .._checks import is_concrete
from ..camera import measurement_matrix
from ..runtime import uses_compilation_cache
from ._collinear import _collinear_case
from ._general import _general_case
from ._matrices import registered_matrix
from ._planar import _planar_case
from ._rank import DEFAULT_RTOL, _svals, _Tol
from ._report import UniquenessReport
from ._solutions import _Ctx

__all__ = ["analyze"]


@uses_compilation_cache
def analyze(
    tracks: Float[ArrayLike, "F P 2"], *, noise: float | None = None, rtol: float | None = None
) -> UniquenessReport:
    """Decide what orthographic tracks determine, and return every solution they allow (Hu & Ahuja 1994).

    Host-level function: it reads ranks from concrete singular values and branches in Python, so it cannot be
    traced (``jit``/``vmap``); the jittable pieces are :func:`D_from_measurements`, :func:`C_matrix`,
    :func:`d_matrix` and :func:`numerical_rank`.

    Args:
        tracks: ``(F, P, 2)`` image coordinates in normalized units, orthographic (any F >= 1, P >= 1;
            fewer than 2 frames or 3 points is the ``"insufficient_data"`` case). Registration (subtracting
            each frame's centroid, eq. 2.2) is done here.
        noise: standard deviation of the image noise in normalized units (for 1 px noise with focal length
            ``l`` pixels, ``1 / l``). Thresholds are derived from it (see the module docstring).
        rtol: relative tolerance for every rank and zero test instead (or in addition: the larger threshold
            wins). With neither, the noise level is estimated from the singular values of W beyond the
            third, falling back to :data:`DEFAULT_RTOL` when W has too few residual degrees of freedom.

    Returns:
        A :class:`UniquenessReport` (``report.summary()`` formats it).

    Raises:
        ValueError: if ``tracks`` is not a finite real ``(F, P, 2)`` array, if all its points coincide in
            every frame, or if ``noise`` / ``rtol`` is negative or not finite.
    """
    if not is_concrete(tracks):
        raise ValueError(
            "`analyze(tracks=...)` must be a concrete array (analyze is host-level: do not jit "
            "or vmap it); got a traced value"
        )
    arr = np.asarray(tracks)
    if arr.ndim != 3 or arr.shape[-1] != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(
            f"`analyze(tracks=...)` must have shape (F, P, 2) with F >= 1 and P >= 1; got {tuple(arr.shape)}"
        )
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"`analyze(tracks=...)` must be a real array; got dtype {arr.dtype}")
    dtype = jnp.asarray(tracks).dtype if np.issubdtype(arr.dtype, np.floating) else jnp.result_type(float)
    arr = arr.astype(np.dtype(dtype))
    if not np.all(np.isfinite(arr)):
        bad = int(np.sum(~np.isfinite(arr)))
        raise ValueError(f"`analyze(tracks=...)` must be finite; got {bad} non-finite values")
    for name, val in (("noise", noise), ("rtol", rtol)):
        if val is not None:
            try:
                fval = float(val)
            except (TypeError, ValueError):
                raise ValueError(
                    f"`analyze({name}=...)` must be a nonnegative float or None; got {val!r}"
                ) from None
            if not (math.isfinite(fval) and fval >= 0):
                raise ValueError(
                    f"`analyze({name}=...)` must be a nonnegative finite float or None; got {val!r}"
                )
    noise = None if noise is None else float(noise)
    rtol = None if rtol is None else float(rtol)
    F, P = arr.shape[0], arr.shape[1]
    base = dict(num_frames=F, num_points=P)
    empty = dict(
        rank_W=None,
        singular_values_W=None,
        threshold_W=None,
        rank_D=None,
        singular_values_D=None,
        threshold_D=None,
        rank_w=None,
        reference_frame=None,
        rank_C=None,
        singular_values_C=None,
        threshold_C=None,
        discriminant=None,
        root_separation=None,
        threshold_root_separation=None,
        orthonormality=None,
        threshold_orthonormality=None,
        motion=None,
        threshold_motion=None,
        rank_Psi=None,
        singular_values_Psi=None,
        threshold_Psi=None,
        rank_d=None,
        singular_values_d=None,
        threshold_d=None,
        num_rotation_solutions=None,
        solutions=None,
        notes=(),
    )
    if F < 2 or P < 3:
        return UniquenessReport(
            case="insufficient_data",
            num_solutions=math.inf,
            noise=noise,
            noise_estimated=False,
            rtol=rtol,
            **base,
            **{**empty, "notes": ("at least 3 trajectories over at least 2 frames are needed (Fact 2.1)",)},
        )
    if np.max(np.ptp(arr, axis=1)) == 0.0:
        raise ValueError(
            f"`analyze(tracks=...)` must contain distinct points; got all {P} points identical in every frame"
        )
    return _analyze(arr, dtype, noise, rtol, base, empty)


def _analyze(arr, dtype, noise, rtol, base, empty):
    F, P = arr.shape[0], arr.shape[1]
    W = registered_matrix(measurement_matrix(arr))  # eq. (2.5), registered (2.2)
    Wj = W
    sW = _svals(W)
    notes: list[str] = []
    noise_estimated = False
    sigma = noise
    if noise is None and rtol is None:
        dof = (2 * F - 3) * (P - 4)
        if dof > 0:
            sigma = float(math.sqrt(float(np.sum(sW[3:] ** 2)) / dof))
            noise_estimated = True
        else:
            rtol = DEFAULT_RTOL
    tol = _Tol(sigma, rtol, dtype)
    rank_W, tau_W = tol.rank(sW, shape=(2 * F, P - 1))
    info = dict(empty)
    info.update(rank_W=rank_W, singular_values_W=jnp.asarray(sW), threshold_W=tau_W)
    common = dict(noise=sigma, noise_estimated=noise_estimated, rtol=rtol, **base)
    ctx = _Ctx(tracks=np.asarray(arr), W=W, Wj=Wj, tol=tol, F=F, P=P, dtype=dtype)
    if rank_W > 3:
        notes.append(
            f"rank W = {rank_W} > 3: the data are not rigid orthographic within the noise level "
            "(perspective distortion, non-rigid motion or underestimated noise); treated as rank 3"
        )
    if rank_W >= 3:
        case, nsol, nrot, sols, extra = _general_case(ctx)
    elif rank_W == 0:
        case, nsol, nrot, sols, extra = "undetermined", math.inf, None, None, {}
        notes.append("W is zero within the noise: the points cannot be told apart from a single point")
    else:
        case, nsol, nrot, sols, extra = _rank_le2(ctx, rank_W)
    notes.extend(extra.pop("notes", []))
    info.update(extra)
    info.update(num_rotation_solutions=nrot, solutions=sols, notes=tuple(notes))
    return UniquenessReport(case=case, num_solutions=nsol, **common, **info)


def _rank_le2(ctx, rank_W):
    F, P, W = ctx.F, ctx.P, ctx.W
    w = W.reshape(2, F, P).transpose(1, 0, 2)  # (F, 2, P)
    sv = np.stack([_svals(wf) for wf in w])  # (F, 2)
    rank_w = []
    for f in range(F):
        r, _ = ctx.tol.rank(sv[f], shape=(2, P - 1))
        rank_w.append(r)
    extra: dict[str, Any] = dict(rank_w=tuple(rank_w))
    if rank_W == 2 and max(rank_w) == 2:
        ref = int(np.argmax(sv[:, 1]))
        extra["reference_frame"] = ref
        return _planar_case(ctx, w, ref, extra)
    ref = int(np.argmax(sv[:, 0]))
    extra["reference_frame"] = ref
    return _collinear_case(ctx, w, ref, extra)
