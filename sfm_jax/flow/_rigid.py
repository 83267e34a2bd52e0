"""Rigid interpretation of several planar patches: the common rotation, Theorem 3 (Kanatani 1987, sec. 6)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ScalarLike

from .._results import RESULTS, jit_throw, raise_if_failed
from ._adjacency import adjacency, relative_depth
from ._recover import recover
from ._safe import real_dtype, safe_div, safe_sqrt
from ._types import FlowParameters

__all__ = ["RigidInterpretation", "rigid_interpretation"]


class RigidInterpretation(eqx.Module):
    """Structure and motion of an object made of planar faces, up to one absolute depth r (Theorem 3).

    Patch 0 is the reference: its absolute depth r is the single free parameter. Patch i's plane is
    z = p_i x + q_i y + r_i with f + r_i = depth_ratio_i (f + r) (Lemma 4).
    """

    omega: jax.Array
    """``(3,)`` the common rotation velocity (rad/s), the mean over the patches' chosen solutions."""
    p: jax.Array
    """``(n,)`` gradient p of each patch, from the solution that shares the common rotation."""
    q: jax.Array
    """``(n,)`` gradient q of each patch."""
    translation_ratio: jax.Array
    """``(n, 3)`` each patch's (a_i, b_i, c_i) / (f + r_i), translation at its own (0, 0, r_i)."""
    solution_index: jax.Array
    """``(n,)`` which of ``recover``'s two solutions was chosen for each patch."""
    depth_ratio: jax.Array
    """``(n,)`` (f + r_i) / (f + r); 1 for patch 0."""
    lines: jax.Array
    """``(n, 3)`` intersection line of patch i with patch 0 (``adjacency``), zeros for patch 0."""
    omega_spread: jax.Array
    """RMS distance of the chosen per-patch rotations from the common one, relative to the flow's rate
    scale (0 for an exactly rigid object)."""
    adjacency_residual: jax.Array
    """``(n,)`` adjacency residual of patch i with patch 0 (0 for patch 0)."""
    translation_residual: jax.Array
    """``(n,)`` rigidity check of the translations: |(1 + kappa_i) t_i - t_0 - kappa_i omega x e3|
    relative to the rate scale, with t = (a, b, c)/(f + r) and kappa_i = depth_ratio_i - 1; 0 if rigid."""
    result: RESULTS
    """``successful``; ``not_rigid`` when no common rotation exists within ``rtol`` or a pair is not
    adjacent; the first failing patch's recovery result (e.g. ``uninformative``) otherwise."""
    focal: jax.Array
    """The focal length f used."""

    def planes(self, r) -> jax.Array:
        """``(n, 3)`` rows (p_i, q_i, r_i) of every plane for the chosen absolute depth ``r`` of patch 0."""
        r = jnp.asarray(r)
        ri = self.depth_ratio * (self.focal + r) - self.focal
        return jnp.stack([self.p, self.q, ri], axis=-1)

    def translations(self, r) -> jax.Array:
        """``(n, 3)`` translation velocities (a_i, b_i, c_i) at each plane's (0, 0, r_i) for depth ``r``."""
        s = self.depth_ratio * (self.focal + jnp.asarray(r))
        return self.translation_ratio * s[:, None]


@jit_throw()
def rigid_interpretation(
    params: FlowParameters,
    focal: ScalarLike,
    *,
    rtol: ScalarLike = 1e-6,
    adjacency_rtol: ScalarLike | None = None,
    lemma1_rtol: ScalarLike | None = None,
    recover_rtol: ScalarLike | None = None,
    throw: bool = True,
) -> RigidInterpretation:
    """Interpret n >= 2 planar patches as faces of one rigid object (Kanatani 1987, section 6).

    Each patch has two solutions (Theorem 2); rigid motion requires the same rotation for all. For each
    of patch 0's two solutions every other patch takes its solution with the nearest rotation; the choice
    with the smaller total squared distance wins (this finds the common rotation whenever one exists).
    Relative depths follow from each patch's intersection line with patch 0 (Lemmas 2-4), so all planes
    are determined up to patch 0's absolute depth r (Theorem 3).

    Args:
        params: :class:`FlowParameters` with a leading axis of n >= 2 patches.
        focal: focal length f.
        rtol: threshold on ``omega_spread`` (and on the translation residual) for rigidity.
        adjacency_rtol: threshold on the adjacency residual; default ``rtol``.
        throw: raise at run time unless the result is successful (``False``: read ``result``; under
            ``vmap`` and in studies).
        lemma1_rtol: ``recover``'s ``lemma1_rtol``.
        recover_rtol: ``recover``'s ``rtol``.

    Returns:
        A :class:`RigidInterpretation`.
    """
    u0 = jnp.asarray(params.u0)
    if u0.ndim != 1 or u0.shape[0] < 2:
        raise ValueError(
            "`rigid_interpretation(params=...)` must have a leading axis of n >= 2 patches; "
            f"got fields of shape {u0.shape}"
        )
    adj_tol = rtol if adjacency_rtol is None else adjacency_rtol
    dt = real_dtype(u0)
    f = jnp.asarray(focal, dt)
    sols = jax.vmap(lambda fp: recover(fp, f, lemma1_rtol=lemma1_rtol, rtol=recover_rtol, throw=False))(
        params
    )  # fields (n, 2, ...)
    om = sols.omega  # (n, 2, 3)
    n = om.shape[0]

    def choose(s0):
        ref = om[0, s0]
        d2 = jnp.sum((om - ref[None, None]) ** 2, axis=-1)  # (n, 2)
        idx = jnp.argmin(d2, axis=-1).at[0].set(s0)
        return idx, jnp.sum(jnp.take_along_axis(d2, idx[:, None], axis=-1))

    idx0, cost0 = choose(0)
    idx1, cost1 = choose(1)
    idx = jnp.where(cost1 < cost0, idx1, idx0).astype(jnp.int32)
    take = jax.vmap(lambda a, i: a[i])
    om_sel = take(om, idx)  # (n, 3)
    p = take(sols.p, idx)
    q = take(sols.q, idx)
    tau = sols.translation_ratio[:, 0]  # (n, 3), identical for both solutions
    res_sel = jax.vmap(lambda r, i: jax.tree.map(lambda v: v[i], r))(sols.result, idx)

    omega = jnp.mean(om_sel, axis=0)
    rate = jax.lax.stop_gradient(
        safe_sqrt(jnp.mean(jnp.sum(om_sel**2, -1)) + jnp.mean(jnp.sum(tau**2, -1)))
        + jnp.finfo(dt).tiny ** 0.5
    )
    spread = safe_sqrt(jnp.mean(jnp.sum((om_sel - omega[None]) ** 2, axis=-1))) / rate

    first = jax.tree.map(lambda v: v[0], params)
    rest = jax.tree.map(lambda v: v[1:], params)
    adj = jax.vmap(lambda fp: adjacency(first, fp))(rest)
    kappa = jax.vmap(lambda ln, pi, qi: relative_depth(ln, p[0], q[0], pi, qi, f))(adj.line, p[1:], q[1:])
    zero3 = jnp.zeros((1, 3), dt)
    lines = jnp.concatenate([zero3, adj.line], axis=0)
    depth_ratio = jnp.concatenate([jnp.ones((1,), dt), 1 + kappa])
    adj_res = jnp.concatenate([jnp.zeros((1,), dt), adj.residual])
    ez = jnp.cross(omega, jnp.array([0.0, 0.0, 1.0], dt))
    k_all = depth_ratio - 1
    trans_err = depth_ratio[:, None] * tau - tau[0][None, :] - k_all[:, None] * ez[None, :]
    trans_res = safe_div(safe_sqrt(jnp.sum(trans_err**2, -1)), rate)

    rigid = (spread <= rtol) & jnp.all(adj_res <= adj_tol) & jnp.all(trans_res <= rtol)
    result = RESULTS.where(rigid, RESULTS.successful, RESULTS.not_rigid)
    for i in reversed(range(n)):
        ri = jax.tree.map(lambda v, i=i: v[i], res_sel)
        ok = (ri == RESULTS.successful) | (ri == RESULTS.no_second_solution)
        result = RESULTS.where(ok, result, ri)
    out = RigidInterpretation(
        omega=omega,
        p=p,
        q=q,
        translation_ratio=tau,
        solution_index=idx,
        depth_ratio=depth_ratio,
        lines=lines,
        omega_spread=spread,
        adjacency_residual=adj_res,
        translation_residual=trans_res,
        result=result,
        focal=f,
    )
    return raise_if_failed(out, result, throw)
