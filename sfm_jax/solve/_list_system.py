"""The list system: observation lists, per-observation Jacobian blocks, the Schur complement by segments.

:class:`ListSystem` is the linear-system backend of :class:`~sfm_jax.solve.LevenbergMarquardt` over ``N``
observations ``(camera, point)`` in the index :class:`~sfm_jax.solve.Layout` of
:func:`~sfm_jax.solve.observation_layout`, with any camera model (``Spec.project``) and free intrinsics per
camera or shared: time and memory ``O(N)`` (``O(sum_p n_p^2)`` for the formed reduced system).

Parameters: per camera a rotation increment ``delta`` (3, ``R <- exp([delta]_x) R``), the translation
``T`` (3) and its free per-camera intrinsics; one block of free shared intrinsics; per point ``s`` (3).
Camera coordinates ``X_i = R_c s_p + T_c`` for observation ``i = (c, p)``.

Per observation the residual pair ``r_i`` (robust rescaling included) is differentiated by forward mode
with respect to ``X_i`` (``A_i = dr/dX``, 2 x 3) and to the free intrinsics; the rigid-motion chain rule
gives the camera block ``Jc_i = [A_i [e_a x q_i]_a | A_i | dr/dk]`` (``q_i = R_c s_p``), the point block
``Jp_i = A_i R_c`` (2 x 3) and the shared block ``Js_i`` (2 x ns) (:mod:`._list_linearize`). Normal
equations ``[[U, Ucs, W], [Ucs^T, Uss, Ws], [W^T, Ws^T, V]]``: eliminating the ``3 x 3`` point blocks
gives the reduced system over cameras and shared intrinsics,

    S = [[U, Ucs], [Ucs^T, Uss]] + damping - [W; Ws] V^{-1} [W; Ws]^T,

solved either directly (``"cholesky"``: ``S`` formed from camera-pair blocks prepared once on the host,
a dense Cholesky) or by preconditioned conjugate gradients with ``S`` applied implicitly
(``"pcg"``), in :mod:`._list_reduced`.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.lax import optimization_barrier

from ._levenberg_marquardt import AbstractSystem, Solution, least_squares, max_abs, rotate
from ._list_linearize import Spec, damping, half_cost, linearize, normal_equations, residuals
from ._list_reduced import model_decrease, solve
from ._observation_layout import Layout
from ._options import LMOptions

__all__ = ["ListArgs", "ListSystem", "default_loss_scale", "solve_list"]


class ListArgs(eqx.Module):
    """The problem's arrays for :class:`ListSystem` (the ``args`` of the optimistix solve)."""

    base: jax.Array
    """The intrinsics, fixed values included: ``(K,)`` shared or ``(C, K)`` per camera."""
    obs: jax.Array
    """``(N, 2)`` observations, in the layout's order (sorted by point)."""
    R0: jax.Array
    """``(C, 3, 3)`` the rotations that ``omega`` is relative to."""
    scale: jax.Array
    """Scale of the robust loss (observation units); unused for the squared loss."""
    lay: Layout
    """The index layout of the observations."""
    spec: Spec
    """Camera model, free intrinsics, loss and the rule for points behind a camera."""


class ListSystem(AbstractSystem):
    """The list backend (see the module docstring); ``args`` is a :class:`ListArgs`.

    ``y = (omega, T, kc, ks, S)``, ``x = (R, T, kc, ks, S)`` with ``kc`` ``(C, free per camera)`` and
    ``ks`` ``(free shared,)`` intrinsics; steps ``(xc (C, dc), xs (ns,), dp (P, 3))``.
    """

    linear_solver: str = eqx.field(static=True, default="cholesky")
    """``"cholesky"`` or ``"pcg"``."""
    preconditioner: str = eqx.field(static=True, default="schur_jacobi")
    """PCG's block-Jacobi preconditioner: ``"schur_jacobi"`` or ``"jacobi"``."""
    cg_rtol: float = eqx.field(static=True, default=0.1)
    """Ceres' ``eta`` of the Nash-Sofer test."""
    cg_max_iter: int = eqx.field(static=True, default=100)
    """CG's iteration limit per LM step."""
    schur_precision: str | None = eqx.field(static=True, default=None)
    """A dtype for the per-observation products of the Schur complement, or None (the input dtype)."""
    phased: bool = eqx.field(static=True, default=False)
    """Whether the Jacobian blocks are evaluated in ``spec.jacobian_dtype`` only until the termination test
    passes, and then in the input dtype until it passes again (:class:`~sfm_jax.solve.LMState`'s
    ``precise``); False: in ``spec.jacobian_dtype`` throughout."""

    def residuals(self, y, args: ListArgs):  # noqa: D102 (AbstractSystem)
        omega, T, kc, ks, S = y
        R = rotate(omega, args.R0)
        return residuals(R, T, kc, ks, S, args.base, args.obs, args.spec, args.lay, args.scale)

    def half_cost(self, x, args: ListArgs):  # noqa: D102
        R, T, kc, ks, S = x
        return half_cost(R, T, kc, ks, S, args.base, args.obs, args.spec, args.lay, args.scale)

    def linearize(self, x, args: ListArgs, low_precision: bool = True):  # noqa: D102
        R, T, kc, ks, S = x
        spec = args.spec if low_precision else dataclasses.replace(args.spec, jacobian_dtype=None)
        b = linearize(R, T, kc, ks, S, args.base, args.obs, spec, args.lay, args.scale)
        if self.phased:  # both phases' blocks in the input dtype (casting costs nothing measurable)
            b = jax.tree.map(lambda v: v.astype(S.dtype), b)
        # materialise the blocks once: without the barrier XLA:CPU fuses the linearisation into its many
        # consumers and recomputes it there (a third more CPU per PCG step on problem-49)
        b = optimization_barrier(b)
        # the Cholesky path forms the reduced system's diagonal blocks without U (one Gram product less)
        ne = normal_equations(b, args.lay, camera_blocks=self.linear_solver == "pcg")
        return b, ne, damping(ne)

    def gradient_max(self, lin):  # noqa: D102
        ne = lin[1]
        return max_abs(ne.gc, ne.gp, ne.gs)

    def solve(self, lin, mu, args: ListArgs):  # noqa: D102
        b, ne, diag = lin
        xc, xs, dp, iters, e = solve(
            b,
            ne,
            args.lay,
            mu,
            diag,
            self.linear_solver,
            self.cg_rtol,
            self.cg_max_iter,
            self.schur_precision,
            self.preconditioner,
        )
        return (xc, xs, dp), iters, e

    def predicted_decrease(self, lin, step, aux, args: ListArgs):  # noqa: D102
        b, ne, _ = lin
        xc, xs, dp = step
        return model_decrease(b, ne, args.lay, xc, xs, dp, aux)

    def apply(self, x, step):  # noqa: D102
        R, T, kc, ks, S = x
        xc, xs, dp = step
        return rotate(xc[:, :3], R), T + xc[:, 3:6], kc + xc[:, 6:], ks + xs, S + dp


def default_loss_scale(norms):
    """2.5 sigma with the robust ``sigma = median(norms) / 1.1774`` (Rayleigh median); 1 if not positive.

    ``norms``: the error norms at the start (NaN for entries to leave out). No gradient flows through it.
    """
    sigma = jnp.nanmedian(norms) / 1.1774
    return jax.lax.stop_gradient(jnp.where(jnp.isfinite(sigma) & (sigma > 0), 2.5 * sigma, 1.0))


def solve_list(
    system: ListSystem,
    obs_sorted,
    x0: tuple,
    base,
    lay: Layout,
    spec: Spec,
    loss_scale,
    *,
    max_steps: int,
    options: LMOptions,
    adjoint,
) -> Solution:
    """Solve over observation lists from ``x0 = (R0, T0, kc0, ks0, S0)``: the engine's list entry.

    ``obs_sorted``: ``(N, 2)`` observations in the layout's order. ``loss_scale``: the robust loss's scale,
    or None for :func:`default_loss_scale` of the squared residuals at the start.
    """
    R0, T0, kc0, ks0, S0 = x0
    dtype = S0.dtype
    one = jnp.asarray(1.0, dtype)
    if spec.loss != "squared" and loss_scale is None:
        sq = dataclasses.replace(spec, loss="squared")
        r = residuals(R0, T0, kc0, ks0, S0, base, obs_sorted, sq, lay, one)
        loss_scale = default_loss_scale(jnp.sqrt(jnp.sum(r * r, axis=-1)))
    scale = one if spec.loss == "squared" else jnp.asarray(loss_scale, dtype)
    args = ListArgs(base=base, obs=obs_sorted, R0=R0, scale=scale, lay=lay, spec=spec)
    y0 = (jnp.zeros((R0.shape[0], 3), dtype), T0, kc0, ks0, S0)
    return least_squares(system, y0, args, max_steps=max_steps, options=options, adjoint=adjoint)
