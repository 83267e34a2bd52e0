"""The paper's alternating refinement (Poelman & Kanade 1997 section 5.2) as an optimistix solver.

One step of :class:`AlternatingLevenbergMarquardt` is one sweep: with the shape held fixed, a 6-parameter
Levenberg-Marquardt fit per frame (three rotation increments and ``(x_f, y_f, z_f)``), all frames at once
with ``jax.vmap``; then, with the motion held fixed, a 3-parameter fit per point, all points at once. Each
fit runs ``inner_steps`` damped Gauss-Newton iterations (the paper reports about six to convergence) with
Ceres' damping update, keeping its damping from sweep to sweep. Sweeps repeat until one produces no
significant reduction of the total error: a relative decrease of at most ``rtol``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from . import _grid_problem as pb


class AltState(eqx.Module):
    """State of :class:`AlternatingLevenbergMarquardt` between sweeps."""

    R: jax.Array
    """``(F, 3, 3)`` rotations at the current iterate."""
    cost: jax.Array
    """Half the cost at the current iterate."""
    initial_cost: jax.Array
    """Half the cost at the start."""
    mu_frames: jax.Array
    """``(F,)`` damping of each frame's fit."""
    mu_points: jax.Array
    """``(P,)`` damping of each point's fit."""
    num_accepted: jax.Array
    """Sweeps that lowered the cost."""
    num_rejected: jax.Array
    """Sweeps that did not."""
    cg_iterations: jax.Array
    """Always 0 (no conjugate gradients here); kept for a uniform interface."""
    terminate: jax.Array
    """Whether the termination test has passed."""
    result: optx.RESULTS
    """The optimistix result so far."""


def _small_lm(res_fn, x0, mu0, steps):
    """``steps`` Ceres-style LM iterations on a small problem ``res_fn: (d,) -> (n,)``; inf cost rejects."""

    def cost(x):
        r, bad = res_fn(x)
        c = 0.5 * jnp.sum(r * r)
        return jnp.where(bad | ~jnp.isfinite(c), jnp.inf, c)

    def body(_, carry):
        x, c, mu, nu = carry
        r, J = _res_and_jac(res_fn, x)
        H = J.T @ J
        g = J.T @ r
        D = jnp.clip(jnp.diagonal(H), 1e-6, 1e32)
        d = jnp.linalg.solve(H + jnp.diag(mu * D), -g)
        d = jnp.where(jnp.all(jnp.isfinite(d)), d, 0.0)
        c_new = cost(x + d)
        pred = -(g @ d) - 0.5 * (d @ (H @ d))
        gain = jnp.where(pred > 0, (c - c_new) / jnp.where(pred > 0, pred, 1.0), -jnp.inf)
        accept = jnp.isfinite(c_new) & (gain > 1e-3)
        factor = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
        x = jnp.where(accept, x + d, x)
        c = jnp.where(accept, c_new, c)
        mu = jnp.clip(jnp.where(accept, mu * factor, mu * nu), 1e-16, 1e32)
        nu = jnp.where(accept, 2.0, 2.0 * nu)
        return x, c, mu, nu

    c0 = cost(x0)
    x, c, mu, _ = jax.lax.fori_loop(0, steps, body, (x0, c0, mu0, jnp.asarray(2.0, x0.dtype)))
    return x, c, mu


def _res_and_jac(res_fn, x):
    r, lin = jax.linearize(lambda x: res_fn(x)[0], x)
    J = jax.vmap(lin, out_axes=1)(jnp.eye(x.shape[0], dtype=x.dtype))
    return r, J


def _mini(u, v, w, R, scale, loss):
    return pb.Problem(u=u, v=v, w=w, R0=R, scale=scale, loss=loss)


def _frame_fit(R_f, T_f, S, u_f, v_f, w_f, mu, scale, loss, steps):
    def res_fn(x):
        R = pb.rotate(x[None, :3], R_f[None])
        ru, rv, behind = pb.robust_residuals(
            R, T_f[None] + x[None, 3:], S, _mini(u_f[None], v_f[None], w_f[None], R, scale, loss)
        )
        return jnp.concatenate([ru[0], rv[0]]), jnp.any(behind)

    x, c, mu = _small_lm(res_fn, jnp.zeros(6, S.dtype), mu, steps)
    return pb.rotate(x[None, :3], R_f[None])[0], T_f + x[3:], mu, c


def _point_fit(s_p, R, T, u_p, v_p, w_p, mu, scale, loss, steps):
    def res_fn(x):
        ru, rv, behind = pb.robust_residuals(
            R, T, (s_p + x)[None], _mini(u_p[:, None], v_p[:, None], w_p[:, None], R, scale, loss)
        )
        return jnp.concatenate([ru[:, 0], rv[:, 0]]), jnp.any(behind)

    x, c, mu = _small_lm(res_fn, jnp.zeros(3, s_p.dtype), mu, steps)
    return s_p + x, mu, c


class AlternatingLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Alternating motion / shape Levenberg-Marquardt for ``fn = sfm_jax._refine._problem.residuals``."""

    rtol: float
    atol: float
    inner_steps: int = 5
    initial_mu: float = 1e-4
    norm: Callable = optx.max_norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        """Evaluate the initial cost."""
        del fn, options, f_struct, aux_struct, tags
        omega, T, S = y
        R = pb.rotate(omega, args.R0)
        cost = pb.half_cost(R, T, S, args)
        F, P = args.u.shape
        dtype = S.dtype
        return AltState(
            R=R,
            cost=cost,
            initial_cost=cost,
            mu_frames=jnp.full((F,), self.initial_mu, dtype),
            mu_points=jnp.full((P,), self.initial_mu, dtype),
            num_accepted=jnp.array(0),
            num_rejected=jnp.array(0),
            cg_iterations=jnp.array(0),
            terminate=~jnp.isfinite(cost),
            result=optx.RESULTS.successful,
        )

    def step(self, fn, y, args, options, state: AltState, tags):
        """One sweep: all frames with the shape fixed, then all points with the motion fixed."""
        del fn, options, tags
        prob = args
        _, T, S = y
        n = self.inner_steps
        R, T_new, mu_f, _ = jax.vmap(
            lambda R_f, T_f, u, v, w, mu: _frame_fit(R_f, T_f, S, u, v, w, mu, prob.scale, prob.loss, n)
        )(state.R, T, prob.u, prob.v, prob.w, state.mu_frames)
        S_new, mu_p, _ = jax.vmap(
            lambda s, u, v, w, mu: _point_fit(s, R, T_new, u, v, w, mu, prob.scale, prob.loss, n)
        )(S, prob.u.T, prob.v.T, prob.w.T, state.mu_points)
        cost = pb.half_cost(R, T_new, S_new, prob)
        decrease = state.cost - cost
        improved = decrease > 0
        terminate = (decrease <= self.rtol * state.cost) | (cost <= 0) | ~jnp.isfinite(cost)
        omega = jnp.zeros_like(T_new)  # the rotations live in the state; see postprocess
        new_state = AltState(
            R=R,
            cost=cost,
            initial_cost=state.initial_cost,
            mu_frames=mu_f,
            mu_points=mu_p,
            num_accepted=state.num_accepted + jnp.where(improved, 1, 0),
            num_rejected=state.num_rejected + jnp.where(improved, 0, 1),
            cg_iterations=state.cg_iterations,
            terminate=terminate,
            result=optx.RESULTS.successful,
        )
        return (omega, T_new, S_new), new_state, None

    def terminate(self, fn, y, args, options, state: AltState, tags):
        """Report the termination flag computed in :meth:`step`."""
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result) -> tuple[Any, Any, dict]:
        """Express the final rotations as axis-angle vectors relative to ``args.R0``."""
        _, T, S = y
        return (pb.relative_axis_angle(state.R, args.R0), T, S), aux, {}
