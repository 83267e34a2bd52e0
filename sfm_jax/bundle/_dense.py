"""``sj.refine``'s problem on the sparse engine (what ``refine`` may delegate to at low density).

Normalized ``(F, P, 2)`` tracks, a mask and an initial reconstruction in; the same ``Reconstruction`` out.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._results import RESULTS
from ..reconstruction import Reconstruction
from ._problem import make_problem
from ._solve import bundle_adjust

__all__ = ["refine_sparse"]


def refine_sparse(
    tracks,
    init: Reconstruction,
    *,
    mask=None,
    loss: str = "squared",
    loss_scale=None,
    max_steps: int = 100,
    rtol: float = 1e-6,
    atol: float = 1e-10,
    xtol: float = 1e-8,
    linear_solver: str = "auto",
    throw: bool = True,
) -> Reconstruction:
    """Perspective refinement of ``init`` with ``bundle_adjust`` over the observed entries only.

    Takes ``sj.refine``'s arguments and returns the same kind of ``Reconstruction`` (section 5.2's gauge,
    ``stats`` a ``RefineStats`` with eq. (43)'s costs, i.e. twice ``bundle_adjust``'s), at a cost linear in
    the number of observations instead of F x P. The mirror of ``init`` is not refined.

    Args:
        tracks: ``(F, P, 2)`` normalized coordinates, NaN where missing (host arrays: the observation list
            is built on the host).
        init: the starting reconstruction.
        mask: optional ``(F, P)`` bool of observed entries.
        loss: as ``sj.refine``.
        loss_scale: as ``sj.refine`` (normalized units).
        max_steps: LM step limit.
        rtol: relative cost decrease that ends the solve.
        atol: gradient tolerance.
        xtol: step tolerance.
        linear_solver: ``bundle_adjust``'s.
        throw: raise when not successful.
    """
    from ..refinement import RefineStats, canonical_gauge

    t = np.asarray(tracks, float)
    obs_mask = np.all(np.isfinite(t), axis=-1)
    if mask is not None:
        obs_mask &= np.asarray(mask, bool)
    f_idx, p_idx = np.nonzero(obs_mask)
    prob = make_problem(
        t[f_idx, p_idx],
        f_idx,
        p_idx,
        init.rotations,
        init.positions,
        init.points,
        np.zeros((0,)),
        "normalized",
    )
    res = bundle_adjust(
        prob,
        loss=loss,
        loss_scale=loss_scale,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        xtol=xtol,
        linear_solver=linear_solver,
        behind="keep",
        throw=False,
    )
    p = res.problem
    R, T, S = canonical_gauge(p.rotations, p.translations, p.points)
    st = res.stats
    result = RESULTS.where(st.num_behind > 0, RESULTS.behind_camera, res.result)
    n = jnp.asarray(len(f_idx))
    stats = RefineStats(
        initial_cost=2.0 * st.initial_cost,
        final_cost=2.0 * st.final_cost,
        initial_rms=st.initial_rms,
        rms=st.rms,
        num_steps=st.num_steps,
        num_accepted=st.num_accepted,
        num_rejected=st.num_rejected,
        cg_iterations=st.cg_iterations,
        num_observations=n,
        result=result,
        method="joint",
        linear_solver=st.linear_solver,
    )
    positions = -jnp.einsum("fji,fj->fi", R, T)
    z = T[:, 2]
    zs = jnp.where(z != 0, z, 1.0)
    x, y = T[:, 0] / zs, T[:, 1] / zs
    m = (R[:, 0] - x[:, None] * R[:, 2]) / zs[:, None]  # eq. (21)
    nn = (R[:, 1] - y[:, None] * R[:, 2]) / zs[:, None]
    rec = Reconstruction(
        rotations=R,
        positions=positions,
        points=S,
        depths=z,
        M=jnp.concatenate([m, nn], axis=0),
        T=jnp.concatenate([x, y], axis=0),
        singular_values=jnp.asarray(init.singular_values),
        Q=jnp.asarray(init.Q),
        result=result,
        model="perspective",
        mirror=None,
        stats=stats,
    )
    from .._results import raise_if_failed

    return raise_if_failed(rec, result, throw)
