"""The perspective refinement problem of Poelman & Kanade 1997 section 5 (eqs. 40-43).

Parameters ``y = (omega, trans, points)``:

* ``omega`` ``(F, 3)``: axis-angle vectors of the rotations relative to the initial ones,
  ``R_f = exp([omega_f]_x) R0_f`` (no gimbal singularity, differentiable at zero; eq. 44's Euler angles
  are not used);
* ``trans`` ``(F, 3)``: the translation ``(x_f, y_f, z_f) = -R_f t_f`` of eq. (42);
* ``points`` ``(P, 3)``: the points s_p.

Camera coordinates ``X_c = R_f s_p + trans_f`` and the residuals of eq. (43) (with unit focal length,
eq. 41) ``u_fp - X/Z``, ``v_fp - Y/Z`` are written component-wise on ``(F, P)`` arrays (no per-observation
``stack``, ``@`` or ``einsum``: XLA:CPU fuses these into a few loops). Missing observations have weight 0.
Robust losses rescale each observation's residual pair (see :mod:`._losses`).

The solvers linearise around the current rotations with increments ``delta`` (``R <- exp([delta]_x) R``),
so every Jacobian is taken at zero rotation increment. :func:`jacobian_blocks` gives the explicit
per-observation Jacobian blocks from nine forward-mode products (one tangent per parameter component, shared
by all frames or all points, which is exact because each residual depends on one frame and one point only);
the grid system uses the cheaper factored form of :mod:`._grid_system` (tested against it). The dense
``2FP x (6F + 3P)`` Jacobian is never formed.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._levenberg_marquardt import relative_axis_angle as relative_axis_angle
from ._levenberg_marquardt import rotate as rotate
from ._losses import scale_factor


class Problem(eqx.Module):
    """Observations and fixed data of one refinement problem (the ``args`` of the optimistix solve)."""

    u: jax.Array
    """``(F, P)`` observed u_fp (0 where missing)."""
    v: jax.Array
    """``(F, P)`` observed v_fp (0 where missing)."""
    w: jax.Array
    """``(F, P)`` observation weights: 1 observed, 0 missing."""
    R0: jax.Array
    """``(F, 3, 3)`` the initial rotations that ``omega`` is relative to."""
    scale: jax.Array
    """Scalar scale of the robust loss (normalized image units); unused for the squared loss."""
    loss: str = eqx.field(static=True, default="squared")
    """``"squared"``, ``"huber"`` or ``"cauchy"``."""


def camera_coords(R, T, S):
    """Camera coordinates ``(X, Y, Z)``, each ``(F, P)``: ``R_f s_p + T_f`` written component-wise."""
    out = []
    for k in range(3):
        out.append(
            R[:, k, 0][:, None] * S[None, :, 0]
            + R[:, k, 1][:, None] * S[None, :, 1]
            + R[:, k, 2][:, None] * S[None, :, 2]
            + T[:, k][:, None]
        )
    return out


def raw_errors(R, T, S, prob: Problem):
    """Weighted reprojection errors ``(eu, ev)`` ``(F, P)`` of eq. (41) and the observed-behind mask."""
    X, Y, Z = camera_coords(R, T, S)
    return errors_from_camera(X, Y, Z, prob)


def errors_from_camera(X, Y, Z, prob: Problem):
    """:func:`raw_errors` from the camera coordinates ``X, Y, Z`` ``(F, P)``."""
    valid = Z > 0
    Zs = jnp.where(valid, Z, jnp.ones_like(Z))
    eu = prob.w * (X / Zs - prob.u)
    ev = prob.w * (Y / Zs - prob.v)
    behind = (prob.w > 0) & ~valid
    return eu, ev, behind


def robust_residuals(R, T, S, prob: Problem):
    """Residual pairs after the robust rescaling; their squared sum is the cost sum_fp rho(|e_fp|^2)."""
    X, Y, Z = camera_coords(R, T, S)
    return residuals_from_camera(X, Y, Z, prob)


def residuals_from_camera(X, Y, Z, prob: Problem):
    """:func:`robust_residuals` from the camera coordinates ``X, Y, Z`` ``(F, P)``."""
    eu, ev, behind = errors_from_camera(X, Y, Z, prob)
    if prob.loss == "squared":
        return eu, ev, behind
    f = scale_factor(prob.loss, eu * eu + ev * ev, prob.scale)
    return f * eu, f * ev, behind


def residuals(y, prob: Problem):
    """The residual function handed to optimistix: ``y -> (ru, rv)`` with ``R_f = exp(omega_f) R0_f``."""
    omega, T, S = y
    R = rotate(omega, prob.R0)
    ru, rv, _ = robust_residuals(R, T, S, prob)
    return ru, rv


def half_cost(R, T, S, prob: Problem):
    """``0.5 * sum rho``; ``inf`` if an observed point is behind its camera or the value is not finite."""
    ru, rv, behind = robust_residuals(R, T, S, prob)
    c = 0.5 * jnp.sum(ru * ru + rv * rv)
    bad = jnp.any(behind) | ~jnp.isfinite(c)
    return jnp.where(bad, jnp.inf, c)


def _first_order_rotate(delta, R):
    """``(I + [delta]_x) R``: ``exp([delta]_x) R`` to first order, so its Jacobian at zero is exact."""
    out = []
    for k in range(3):
        # row k of [delta]_x R: (delta x R[:, :, j]) component k, written out
        a, b = (k + 1) % 3, (k + 2) % 3
        out.append(R[:, k] + delta[:, a][:, None] * R[:, b] - delta[:, b][:, None] * R[:, a])
    return jnp.stack(out, axis=1)


def _local(delta, T, S, R, prob):
    ru, rv, _ = robust_residuals(_first_order_rotate(delta, R), T, S, prob)
    return jnp.stack([ru, rv])


def jacobian_blocks(R, T, S, prob: Problem, *, cameras: bool = True, points: bool = True):
    """Residuals and their per-observation Jacobian blocks at zero rotation increment.

    Returns:
        ``(r, J)``: residuals ``(2, F, P)`` (u then v) and Jacobians ``(2, K, F, P)`` whose second axis
        runs over the camera parameters ``(delta_1..3, x, y, z)`` (if ``cameras``) then the point
        coordinates (if ``points``).
    """
    F, P = prob.u.shape
    dtype = S.dtype
    zero_c = jnp.zeros((F, 3), dtype)
    r, lin = jax.linearize(lambda d, t, s: _local(d, t, s, R, prob), zero_c, T, S)
    eye3 = jnp.eye(3, dtype=dtype)
    tangents = []
    if cameras:
        for k in range(3):
            tangents.append((jnp.broadcast_to(eye3[k], (F, 3)), zero_c, jnp.zeros((P, 3), dtype)))
        for k in range(3):
            tangents.append((zero_c, jnp.broadcast_to(eye3[k], (F, 3)), jnp.zeros((P, 3), dtype)))
    if points:
        for k in range(3):
            tangents.append((zero_c, zero_c, jnp.broadcast_to(eye3[k], (P, 3))))
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *tangents)
    J = jax.vmap(lin, out_axes=1)(*stacked)
    return r, J


def apply_step(R, T, S, dc, dp):
    """Update ``R <- exp(dc[:, :3]) R``, ``T <- T + dc[:, 3:]``, ``S <- S + dp``."""
    return rotate(dc[:, :3], R), T + dc[:, 3:], S + dp


def observation_counts(w):
    """Observations per frame ``(F,)`` and per point ``(P,)``."""
    obs = w > 0
    return jnp.sum(obs, axis=1), jnp.sum(obs, axis=0)
