"""The joint Levenberg-Marquardt driver of ``refine`` and ``bundle_adjust``, as an optimistix solver.

:class:`LevenbergMarquardt` plugs into ``optimistix.least_squares`` (its loop, step limit and the implicit
adjoint) and computes its steps through a linear-system backend, an :class:`AbstractSystem`:
:class:`~sfm_jax.solve.GridSystem` (observations on ``(F, P)`` grids) or
:class:`~sfm_jax.solve.ListSystem` (observation lists). The backend linearises, solves the damped system
``(J^T J + mu D) d = -g`` by the Schur complement of the points, applies the step and evaluates the half
cost ``0.5 sum rho`` (Ceres' and BAL's convention); the driver owns the trust-region rules.

The parameters are ``x = (R, *rest)``: the ``(C, 3, 3)`` rotations, moved by increments
``R <- exp([delta]_x) R`` and so kept in the solver state, and the other blocks (translations,
intrinsics, points), which optimistix carries as ``y = (omega, *rest)`` with ``omega`` the axis-angle of
``R`` relative to ``args.R0``.

Damping and acceptance follow Ceres' Levenberg-Marquardt strategy: ``D`` is the clamped diagonal of
``J^T J``; a step is accepted when the ratio ``rho`` of actual to predicted reduction exceeds 1e-3, after
which ``mu <- mu * max(1/3, 1 - (2 rho - 1)^3)`` and ``nu <- 2``; otherwise ``mu <- mu * nu`` and
``nu <- 2 nu``. Termination is tested after every step, accepted or rejected (optimistix's Gauss-Newton
family tests only on accepted steps): the relative cost decrease of an accepted step is at most ``rtol``
(Ceres' ``function_tolerance``), or the largest gradient component is at most ``atol``
(``gradient_tolerance``), or the step is below ``xtol (|x| + xtol)`` (``parameter_tolerance``, ``|x|``
without the rotations), or the damping has exceeded 1e32. A :attr:`~AbstractSystem.phased` system
linearises in a lower precision until the first three tests pass, and in the problem's dtype from there
until they pass again: the cheap steps do the descent, the precise ones end at the optimum.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from .._results import RESULTS, from_optimistix
from ..rotations import axis_angle_from_rotation, rotation_from_axis_angle
from ._options import LMOptions

__all__ = ["AbstractSystem", "LevenbergMarquardt", "LMState", "Solution", "least_squares", "rotate"]


def rotate(delta, R):
    """``exp([delta_c]_x) R_c`` for ``delta`` ``(C, 3)`` and ``R`` ``(C, 3, 3)``."""
    E = jax.vmap(rotation_from_axis_angle)(delta)
    return jnp.einsum("fij,fjk->fik", E, R)


def relative_axis_angle(R, R0):
    """``omega`` with ``exp([omega_c]_x) R0_c = R_c``."""
    return jax.vmap(axis_angle_from_rotation)(jnp.einsum("fij,fkj->fik", R, R0))


class AbstractSystem(eqx.Module):
    """The protocol of a linear-system backend: linearise, solve the damped system, apply, half cost.

    A system holds static configuration only; the problem's arrays are the ``args`` of the solve (so that
    the implicit adjoint differentiates them), with ``args.R0`` the rotations that ``omega`` is relative
    to.
    """

    @abc.abstractmethod
    def residuals(self, y, args) -> Any:
        """The residuals as a function of optimistix's ``y = (omega, *rest)`` (for the adjoint)."""

    @abc.abstractmethod
    def half_cost(self, x, args) -> jax.Array:
        """``0.5 sum rho`` at ``x = (R, *rest)``; ``inf`` where the cost is not defined or not finite."""

    #: Whether the solve runs in two phases: Jacobian blocks in a lower precision until the termination test
    #: passes, then in the problem's dtype until it passes again (:meth:`linearize`'s ``low_precision``).
    phased = False

    @abc.abstractmethod
    def linearize(self, x, args, low_precision: bool = True) -> Any:
        """The Gauss-Newton blocks at ``x`` (any pytree the other methods read).

        ``low_precision``: evaluate the blocks in the system's lower Jacobian precision, if it has one
        (False in the second phase of a :attr:`phased` system; the pytree's types are the same either way).
        """

    @abc.abstractmethod
    def gradient_max(self, lin) -> jax.Array:
        """The largest absolute gradient component of the linearisation."""

    @abc.abstractmethod
    def solve(self, lin, mu, args) -> tuple[tuple, jax.Array, Any]:
        """``(step, cg_iterations, aux)`` for the damping ``mu``; ``aux`` is handed to the decrease."""

    @abc.abstractmethod
    def predicted_decrease(self, lin, step, aux, args) -> jax.Array:
        """``-(g . d) - 0.5 |J d|^2``, the decrease the Gauss-Newton model predicts for ``step``."""

    @abc.abstractmethod
    def apply(self, x, step) -> tuple:
        """``x`` moved by ``step`` (rotations by increments)."""


class LMState(eqx.Module):
    """State of :class:`LevenbergMarquardt` between steps."""

    x: tuple
    """The current (accepted) iterate ``(R, *rest)``."""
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
    precise: jax.Array
    """Whether the Jacobian blocks are evaluated in the problem's dtype (always, unless the system is
    :attr:`~AbstractSystem.phased` and in its first phase)."""
    result: optx.RESULTS
    """The optimistix result so far."""


def max_abs(*xs):
    """The largest absolute entry of the arrays ``xs`` (0 for empty ones)."""
    return jnp.max(jnp.stack([jnp.max(jnp.abs(x), initial=0.0) for x in xs]))


def _norm(xs):
    return jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree.leaves(xs)))


def _where(c, a, b):
    return jax.tree.map(lambda u, v: jnp.where(c, u, v), a, b)


def _point(y, R0):
    return (rotate(y[0], R0), *y[1:])


class LevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg-Marquardt with Ceres' trust-region rules over an :class:`AbstractSystem`."""

    system: AbstractSystem
    rtol: float
    atol: float
    xtol: float = 1e-8
    initial_mu: float = 1e-4
    norm: Any = optx.max_norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        """Evaluate the initial cost; a non-finite start terminates at once."""
        del fn, options, f_struct, aux_struct, tags
        x = _point(y, args.R0)
        cost = self.system.half_cost(x, args)
        mu = jnp.asarray(self.initial_mu, cost.dtype)
        return LMState(
            x=x,
            cost=cost,
            initial_cost=cost,
            mu=mu,
            nu=jnp.asarray(2.0, mu.dtype),
            num_accepted=jnp.array(0),
            num_rejected=jnp.array(0),
            cg_iterations=jnp.array(0),
            terminate=~jnp.isfinite(cost),
            precise=jnp.array(not self.system.phased),
            result=optx.RESULTS.successful,
        )

    def step(self, fn, y, args, options, state: LMState, tags):
        """Linearise, solve the damped system, accept by the gain ratio, test termination."""
        del fn, y, options, tags
        sys, x = self.system, state.x
        # Linearise at the current iterate every step: rejected steps are rare with Ceres' damping
        # update, and not carrying the Jacobians in the loop state halves the memory and avoids copies.
        if sys.phased:
            lin = jax.lax.cond(
                state.precise, lambda: sys.linearize(x, args, False), lambda: sys.linearize(x, args, True)
            )
        else:
            lin = sys.linearize(x, args)
        g_test = sys.gradient_max(lin) <= self.atol
        step, iters, aux = sys.solve(lin, state.mu, args)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(step)]))
        step, aux = jax.tree.map(lambda v: jnp.where(finite, v, 0.0), (step, aux))
        x_new = sys.apply(x, step)
        new_cost = sys.half_cost(x_new, args)
        predicted = sys.predicted_decrease(lin, step, aux, args)
        actual = state.cost - new_cost
        gain = jnp.where(predicted > 0, actual / jnp.where(predicted > 0, predicted, 1.0), -jnp.inf)
        accept = finite & jnp.isfinite(new_cost) & (gain > 1e-3) & ~g_test
        x_out = _where(accept, x_new, x)
        cost_out = jnp.where(accept, new_cost, state.cost)
        factor = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
        mu = jnp.where(accept, state.mu * factor, state.mu * state.nu)
        nu = jnp.where(accept, jnp.asarray(2.0, state.nu.dtype), 2.0 * state.nu)
        f_test = accept & (actual <= self.rtol * state.cost)
        x_test = _norm(step) <= self.xtol * (_norm(x[1:]) + self.xtol)
        # a phased system's first phase ends where the tests pass; the second phase ends the solve
        tests = f_test | g_test | x_test
        terminate = (tests & state.precise) | (mu > 1e32) | (cost_out == 0)
        new_state = LMState(
            x=x_out,
            cost=cost_out,
            initial_cost=state.initial_cost,
            mu=mu,
            nu=nu,
            num_accepted=state.num_accepted + jnp.where(accept, 1, 0),
            num_rejected=state.num_rejected + jnp.where(accept | g_test, 0, 1),
            cg_iterations=state.cg_iterations + iters,
            terminate=terminate,
            precise=state.precise | tests,
            result=optx.RESULTS.successful,
        )
        # the rotations live in the state (see postprocess)
        return (jnp.zeros_like(x_out[1]), *x_out[1:]), new_state, None

    def terminate(self, fn, y, args, options, state: LMState, tags):
        """Report the termination flag computed in :meth:`step`."""
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state: LMState, tags, result):
        """Express the final rotations as axis-angle vectors relative to ``args.R0``."""
        return (relative_axis_angle(state.x[0], args.R0), *y[1:]), aux, {}


class Solution(eqx.Module):
    """What a front end reads from one solve (see :func:`least_squares`)."""

    x: tuple
    """The solution ``(R, *rest)``."""
    initial_cost: jax.Array
    """``0.5 sum rho`` at the start."""
    final_cost: jax.Array
    """``0.5 sum rho`` at the solution, differentiable through the optimum."""
    num_steps: jax.Array
    """LM iterations (accepted + rejected)."""
    num_accepted: jax.Array
    """Accepted steps."""
    num_rejected: jax.Array
    """Rejected steps."""
    cg_iterations: jax.Array
    """Conjugate-gradient iterations summed over all steps."""
    result: RESULTS
    """The engine's outcome: ``successful``, ``not_converged`` (step limit), ``stagnated`` or
    ``degenerate`` (the optimistix solve's own failure), or ``nonfinite`` (a non-finite solution, or
    optimistix's own non-finite code)."""
    optimistix_result: optx.RESULTS
    """The optimistix solve's own code."""


@jax.custom_jvp
def _cost_with_derivative(cost, x, args, system):
    """``cost`` (the state's half cost at ``x``), differentiated as ``system.half_cost(x, args)``.

    The solver state carries no derivative; this gives ``jax.grad`` of the final cost through the optimum
    without evaluating the cost again when nothing is differentiated.
    """
    del x, args, system
    return cost


@_cost_with_derivative.defjvp
def _cost_with_derivative_jvp(primals, tangents):
    cost, x, args, system = primals
    _, dx, dargs, _ = tangents
    _, dcost = jax.jvp(lambda x_, a_: system.half_cost(x_, a_), (x, args), (dx, dargs))
    return cost, jnp.where(jnp.isfinite(cost), dcost, 0.0)


def least_squares(
    system: AbstractSystem,
    y0: tuple,
    args,
    *,
    max_steps: int,
    options: LMOptions,
    adjoint: optx.AbstractAdjoint,
) -> Solution:
    """Run :class:`LevenbergMarquardt` over ``system`` from ``y0 = (omega0, *rest0)`` with ``args``.

    ``options``: the tolerances ``rtol``, ``atol``, ``xtol`` are read (the system holds the rest).

    Returns:
        A :class:`Solution` (the engine's one mapping of the optimistix outcome to
        :class:`~sfm_jax.RESULTS`).
    """
    solver = LevenbergMarquardt(
        system=system, rtol=float(options.rtol), atol=float(options.atol), xtol=float(options.xtol)
    )
    sol = run_optimistix(system.residuals, solver, y0, args, max_steps, adjoint)
    x = _point(sol.value, args.R0)
    return solution_from(sol, x, _cost_with_derivative(sol.state.cost, x, args, system))


def run_optimistix(fn, solver, y0, args, max_steps: int, adjoint) -> optx.Solution:
    """``optimistix.least_squares`` as the engine calls it: no throw, the normal equations' tags."""
    return optx.least_squares(
        fn,
        solver,
        y0,
        args,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
        tags=frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag}),
    )


def solution_from(sol: optx.Solution, x: tuple, final_cost) -> Solution:
    """The :class:`Solution` of an optimistix solve whose state counts steps as :class:`LMState` does."""
    st = sol.state
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(x)]))
    result = from_optimistix(sol.result)  # the solver's own failure (step limit, stagnation, ...)
    result = RESULTS.where(~finite | (sol.result == optx.RESULTS.nonfinite), RESULTS.nonfinite, result)
    return Solution(
        x=x,
        initial_cost=st.initial_cost,
        final_cost=final_cost,
        num_steps=sol.stats["num_steps"],
        num_accepted=st.num_accepted,
        num_rejected=st.num_rejected,
        cg_iterations=st.cg_iterations,
        result=result,
        optimistix_result=sol.result,
    )
