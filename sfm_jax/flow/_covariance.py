"""First-order covariance of the recovered structure and motion under velocity noise (autodiff)."""

from __future__ import annotations

import functools
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float, ScalarLike

from .._checks import check_option
from .._results import RESULTS
from ._fit import fit
from ._recover import pseudo_orthographic, recover

__all__ = ["MotionCovariance", "covariance"]


class MotionCovariance(eqx.Module):
    """First-order (delta-method) covariance of the recovered quantities (p, q, omega, t) and of the fit.

    The order of the 8 quantities is that of ``PlanarMotion.as_array``: p, q, omega_1, omega_2, omega_3,
    a/(f+r), b/(f+r), c/(f+r). For ``projection="perspective"`` every field but ``params_covariance`` has a
    leading axis of 2 (the two solutions, in ``recover``'s order).
    """

    values: jax.Array
    """``([2,] 8)`` the recovered quantities at the observed velocities."""
    covariance: jax.Array
    """``([2,] 8, 8)`` their first-order covariance J Sigma J^T, J the Jacobian of fit-then-recover with
    respect to the velocity samples and Sigma = diag(noise^2)."""
    params_covariance: jax.Array
    """``(8, 8)`` first-order covariance of the fitted flow parameters (u0, v0, A, B, C, D, E, F)."""
    pseudo_orthographic_index: jax.Array
    """As in :class:`PlanarMotion` (which solution corresponds to the pseudo-orthographic one)."""
    result: RESULTS
    """``recover``'s (or ``pseudo_orthographic``'s) result at the observed velocities, or the fit's
    result when the fit itself failed."""

    @property
    def std(self) -> jax.Array:
        """``([2,] 8)`` standard deviations (square roots of the covariance's diagonal)."""
        return jnp.sqrt(jnp.maximum(jnp.diagonal(self.covariance, axis1=-2, axis2=-1), 0))


@functools.partial(jax.jit, static_argnames=("projection",))
def covariance(
    xy: Float[ArrayLike, "N 2"],
    uv: Float[ArrayLike, "N 2"],
    noise: Float[ArrayLike, ""] | Float[ArrayLike, " N"] | Float[ArrayLike, "N 2"],
    focal: ScalarLike,
    *,
    weights: Float[ArrayLike, " N"] | None = None,
    projection: Literal["perspective", "pseudo_orthographic"] = "perspective",
) -> MotionCovariance:
    """First-order covariance of (p, q, omega, translation ratios) given noise on the velocity samples.

    The map velocities -> :func:`fit` -> :func:`recover` (or :func:`pseudo_orthographic`) is linearised by
    ``jax.jacfwd`` at the observed ``uv``; with independent zero-mean noise of standard deviation
    ``noise`` on each velocity component the covariance is J diag(noise^2) J^T. Valid for noise small
    against the flow (check against Monte Carlo; the module's tests do, to 10%).

    Args:
        xy: ``(N, 2)`` image points.
        uv: ``(N, 2)`` observed velocities.
        noise: standard deviation of the noise on each component: a scalar, ``(N,)`` or ``(N, 2)``.
        focal: focal length f.
        weights: optional fit weights ``(N,)`` (as :func:`fit`).
        projection: ``"perspective"`` (both solutions of Theorem 2) or ``"pseudo_orthographic"``
            (Theorem 1).

    Returns:
        A :class:`MotionCovariance`.
    """
    check_option("covariance", "projection", projection, ("perspective", "pseudo_orthographic"))
    xy = jnp.asarray(xy)
    uv = jnp.asarray(uv)
    if xy.ndim != 2 or xy.shape[-1] != 2 or uv.shape != xy.shape:
        raise ValueError(
            f"`covariance(xy=..., uv=...)` must both have shape (N, 2); got xy {xy.shape} and uv {uv.shape}"
        )
    sigma = jnp.asarray(noise)
    try:
        sigma = jnp.broadcast_to(sigma if sigma.ndim != 1 else sigma[:, None], uv.shape)
    except ValueError:
        raise ValueError(
            f"`covariance(noise=...)` must be a scalar, (N,) or (N, 2) with N = {uv.shape[0]}; got "
            f"{sigma.shape}"
        ) from None
    var = (sigma**2).reshape(-1)
    solve = recover if projection == "perspective" else pseudo_orthographic

    def params_of(v):
        return fit(xy, v, weights, throw=False).params.as_array()

    def motion_of(v):
        return solve(fit(xy, v, weights, throw=False).params, focal, throw=False).as_array()

    Jp = jax.jacfwd(params_of)(uv).reshape(8, -1)
    Jm = jax.jacfwd(motion_of)(uv)
    Jm = Jm.reshape(*Jm.shape[: Jm.ndim - 2], -1)
    cov = jnp.einsum("...ik,k,...jk->...ij", Jm, var, Jm)
    cov_p = jnp.einsum("ik,k,jk->ij", Jp, var, Jp)
    f = fit(xy, uv, weights, throw=False)
    m = solve(f.params, focal, throw=False)
    fit_ok = f.result == RESULTS.successful
    result = RESULTS.where(fit_ok, m.result, f.result)
    return MotionCovariance(m.as_array(), cov, cov_p, m.pseudo_orthographic_index, result)
