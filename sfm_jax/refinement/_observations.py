"""The host side of ``sj.refine``'s list layout: the observed entries, gathered once per call.

``sj.refine`` takes dense ``(F, P, 2)`` tracks and an ``(F, P)`` mask. At low density the grid system does
``F x P`` work per pass whatever the number ``N`` of observations; the list layout lists the observed
entries ``(f, p)`` on the host from the mask (and the NaN test of concrete tracks), gathers the ``(N, 2)``
observations and builds the index layout (:func:`sfm_jax.solve.observation_layout`), all ``O(N)`` arrays
(the pair lists ``O(sum_p n_p^2)``). The compiled solve (``_program.refine_start``) then has no array of
an ``(F, P)`` shape (tests/test_refine_sparse.py checks the program).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from ..solve import Layout, auto_linear_solver, num_pairs, observation_layout
from ._program import ListObservations

__all__ = ["observation_pattern", "observed_fraction", "prepare"]


# --------------------------------------------------------------------------------------------------
# Host side


def _host(x) -> np.ndarray:
    return np.asarray(x)


def observation_pattern(tracks, mask) -> tuple[np.ndarray, np.ndarray] | None:
    """The observed ``(frame, point)`` indices ``(N,)``, ``(N,)`` (frame-major), or None.

    Observed means ``mask`` (when given) and, when ``tracks`` is concrete, both coordinates finite: the
    dense path's rule. The pattern is known on the host only when ``mask`` is concrete or None and
    ``tracks`` is concrete, or ``mask`` is concrete and ``tracks`` traced (then the mask alone decides, and
    a NaN inside it gives ``RESULTS.nonfinite``); otherwise None. Only boolean ``(F, P)`` arrays are
    formed.
    """
    if mask is not None and not is_concrete(mask):
        return None
    if is_concrete(tracks):
        t = _host(tracks)
        observed = np.isfinite(t[..., 0]) & np.isfinite(t[..., 1])
        if mask is not None:
            observed &= _host(mask).astype(bool)
    elif mask is not None:
        observed = _host(mask).astype(bool)
    else:
        return None
    f_idx, p_idx = np.nonzero(observed)
    return f_idx, p_idx


def observed_fraction(tracks, mask) -> float | None:
    """``N / (F P)`` when the pattern is known on the host (see :func:`observation_pattern`), else None."""
    if mask is not None and not is_concrete(mask):
        return None
    if not is_concrete(tracks):
        return None
    t = _host(tracks)
    observed = np.isfinite(t[..., 0]) & np.isfinite(t[..., 1])
    if mask is not None:
        observed &= _host(mask).astype(bool)
    return float(np.count_nonzero(observed)) / max(observed.size, 1)


def prepare(tracks, pattern, F: int, P: int, linear_solver: str, dtype, layout: Layout | None = None):
    """Gather the observations and build the index layout (host; ``O(N)`` arrays besides the inputs).

    ``linear_solver="auto"`` follows :func:`sfm_jax.solve.auto_linear_solver` (6F unknowns). A given
    ``layout`` (from an earlier call on the same pattern) is reused.

    Returns:
        ``(ListObservations, linear_solver)``.
    """
    f_idx, p_idx = pattern
    if is_concrete(tracks) and not isinstance(tracks, jax.Array):
        obs = jnp.asarray(np.asarray(tracks)[f_idx, p_idx], dtype)
    else:  # a device array or a tracer: gather there (N x 2 values)
        obs = jnp.asarray(tracks, dtype)[f_idx, p_idx]
    cam = np.asarray(f_idx, np.int32)
    pt = np.asarray(p_idx, np.int32)
    if linear_solver == "auto":
        linear_solver = auto_linear_solver(6 * F, num_pairs(pt, P), 6)
    if layout is None:
        layout = observation_layout(cam, pt, F, P, pairs=linear_solver == "cholesky")
    elif (layout.num_cameras, layout.num_points) != (F, P) or layout.cam.shape[0] != cam.shape[0]:
        raise ValueError(
            f"`refine(layout=...)` must be the layout of this pattern: {F} frames, {P} points and "
            f"{cam.shape[0]} observations; got {layout.num_cameras}, {layout.num_points} and "
            f"{layout.cam.shape[0]}"
        )
    elif linear_solver == "cholesky" and layout.pair_tabs is None:
        raise ValueError("`refine(layout=...)` must have pairs for linear_solver='cholesky'; got none")
    data = ListObservations(obs=obs, cam=jnp.asarray(cam), pt=jnp.asarray(pt), lay=layout)
    return data, linear_solver
