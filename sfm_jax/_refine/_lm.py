"""Joint Levenberg-Marquardt over all 6F + 3P parameters, as an optimistix least-squares solver.

:class:`SchurLevenbergMarquardt` plugs into ``optimistix.least_squares`` (its loop, step limit, ``throw``
and ``ImplicitAdjoint``) but computes its own steps, because it knows the structure of the problem in
:mod:`._problem`: the per-observation Jacobian blocks (in the factored form of :mod:`._schur`), the Schur
complement of the point blocks and rotation increments folded into the current rotations.

Damping and acceptance follow Ceres' Levenberg-Marquardt strategy: the system ``(J^T J + mu D) d = -g``
with ``D`` the clamped diagonal of ``J^T J``; a step is accepted when the ratio ``rho`` of actual to
predicted reduction exceeds 1e-3, after which ``mu <- mu * max(1/3, 1 - (2 rho - 1)^3)`` and ``nu <- 2``;
otherwise ``mu <- mu * nu`` and ``nu <- 2 nu``. This rejects far fewer steps than optimistix's
``ClassicalTrustRegion``.

Termination is tested after every step, accepted or rejected (optimistix's Gauss-Newton family tests only
on accepted steps): the relative cost decrease of an accepted step is at most ``rtol`` (Ceres'
``function_tolerance``), or the largest gradient component is at most ``atol`` (``gradient_tolerance``),
or the step is below ``xtol (|x| + xtol)`` (``parameter_tolerance``), or the damping has exceeded 1e32.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from . import _problem as pb
from ._schur import damping_diagonals, linearize, quadratic_form, solve_damped


class LMState(eqx.Module):
    """State of :class:`SchurLevenbergMarquardt` between steps."""

    R: jax.Array
    """``(F, 3, 3)`` rotations at the current (accepted) iterate."""
    cost: jax.Array
    """Half the cost, ``0.5 sum rho``, at the current iterate."""
    initial_cost: jax.Array
    """Half the cost at the start."""
    mu: jax.Array
    """Damping (1 / trust-region radius)."""
    nu: jax.Array
    """Damping growth factor after a rejection."""
    num_accepted: jax.Array
    """Accepted steps."""
    num_rejected: jax.Array
    """Rejected steps."""
    cg_iterations: jax.Array
    """Conjugate-gradient iterations, summed over all steps (0 for Cholesky)."""
    terminate: jax.Array
    """Whether a termination test has passed."""
    result: optx.RESULTS
    """The optimistix result so far."""


def initial_state(R, cost, mu) -> LMState:
    """The LM state before the first step: cost at the start, damping ``mu``, no steps taken.

    Shared by :class:`SchurLevenbergMarquardt` and the bundle adjuster's solver; a non-finite starting
    cost terminates at once.
    """
    return LMState(
        R=R,
        cost=cost,
        initial_cost=cost,
        mu=mu,
        nu=jnp.asarray(2.0, mu.dtype),
        num_accepted=jnp.array(0),
        num_rejected=jnp.array(0),
        cg_iterations=jnp.array(0),
        terminate=~jnp.isfinite(cost),
        result=optx.RESULTS.successful,
    )


def _max_abs(*xs):
    return jnp.max(jnp.stack([jnp.max(jnp.abs(x), initial=0.0) for x in xs]))  # 0 for empty blocks


def _norm(*xs):
    return jnp.sqrt(sum(jnp.sum(x * x) for x in xs))


class SchurLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg-Marquardt with the Schur complement, for ``fn = sfm_jax._refine._problem.residuals``."""

    rtol: float
    atol: float
    xtol: float = 1e-8
    linear_solver: str = "cholesky"
    initial_mu: float = 1e-4
    cg_rtol: float = 0.1
    cg_max_iter: int = 100
    preconditioner: str = "jacobi"
    norm: Callable = optx.max_norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        """Evaluate the initial cost (each step linearises, so the graph holds one linearisation)."""
        del fn, options, f_struct, aux_struct, tags
        omega, T, S = y
        R = pb.rotate(omega, args.R0)
        cost = pb.half_cost(R, T, S, args)
        dtype = S.dtype
        return initial_state(R, cost, jnp.asarray(self.initial_mu, dtype))

    def step(self, fn, y, args, options, state: LMState, tags):
        """Linearise, then one damped Gauss-Newton step, accepted by the gain ratio."""
        del fn, options, tags
        prob = args
        _, T, S = y
        R = state.R
        # Linearise at the current iterate every step: rejected steps are rare with Ceres' damping
        # update, and not carrying the Jacobians in the loop state halves the memory and avoids copies.
        blocks = linearize(R, T, S, prob)
        g_test = _max_abs(blocks.gc, blocks.gp) <= self.atol
        dcd, dpd = damping_diagonals(blocks)
        dc, dp, iters = solve_damped(
            blocks,
            state.mu,
            dcd,
            dpd,
            self.linear_solver,
            self.cg_rtol,
            self.cg_max_iter,
            self.preconditioner,
        )
        finite_step = jnp.all(jnp.isfinite(dc)) & jnp.all(jnp.isfinite(dp))
        dc = jnp.where(finite_step, dc, 0.0)
        dp = jnp.where(finite_step, dp, 0.0)
        R_new, T_new, S_new = pb.apply_step(R, T, S, dc, dp)
        new_cost = pb.half_cost(R_new, T_new, S_new, prob)
        predicted = -(jnp.sum(blocks.gc * dc) + jnp.sum(blocks.gp * dp)) - 0.5 * quadratic_form(
            blocks, dc, dp
        )
        actual = state.cost - new_cost
        safe_pred = jnp.where(predicted > 0, predicted, 1.0)
        gain = jnp.where(predicted > 0, actual / safe_pred, -jnp.inf)
        accept = finite_step & jnp.isfinite(new_cost) & (gain > 1e-3) & ~g_test
        R_out = jnp.where(accept, R_new, R)
        T_out = jnp.where(accept, T_new, T)
        S_out = jnp.where(accept, S_new, S)
        cost_out = jnp.where(accept, new_cost, state.cost)
        factor = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
        mu = jnp.where(accept, state.mu * factor, state.mu * state.nu)
        nu = jnp.where(accept, jnp.asarray(2.0, state.nu.dtype), 2.0 * state.nu)

        # Termination tests on every step, accepted or rejected.
        f_test = accept & (actual <= self.rtol * state.cost)
        x_test = _norm(dc, dp) <= self.xtol * (_norm(T, S) + self.xtol)
        terminate = f_test | g_test | x_test | (mu > 1e32) | (cost_out == 0)
        counted = ~g_test
        new_state = LMState(
            R=R_out,
            cost=cost_out,
            initial_cost=state.initial_cost,
            mu=mu,
            nu=nu,
            num_accepted=state.num_accepted + jnp.where(accept, 1, 0),
            num_rejected=state.num_rejected + jnp.where(accept | ~counted, 0, 1),
            cg_iterations=state.cg_iterations + iters,
            terminate=terminate,
            result=optx.RESULTS.successful,
        )
        omega = jnp.zeros_like(T_out)  # the rotations live in the state; see postprocess
        return (omega, T_out, S_out), new_state, None

    def terminate(self, fn, y, args, options, state: LMState, tags):
        """Report the termination flag computed in :meth:`step`."""
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result) -> tuple[Any, Any, dict]:
        """Express the final rotations as axis-angle vectors relative to ``args.R0``."""
        _, T, S = y
        return (pb.relative_axis_angle(state.R, args.R0), T, S), aux, {}
