"""Least-squares flow parameters of a planar patch and the planarity residual (Kanatani 1987, eq. 2.6)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._checks import check_weights
from .._results import RESULTS, jit_throw, raise_if_failed
from ..runtime import uses_compilation_cache
from ._safe import real_dtype, safe_div, safe_sqrt
from ._types import FlowParameters

__all__ = ["FlowFit", "fit", "design_rows"]


class FlowFit(eqx.Module):
    """Result of :func:`fit`: the least-squares flow parameters of one patch (eq. 2.6)."""

    params: FlowParameters
    """The fitted :class:`FlowParameters`."""
    residual: jax.Array
    """The planarity criterion M of eq. (2.6): the (weighted) sum of squared velocity residuals
    sum_i w_i [(u_i - u(x_i, y_i))^2 + (v_i - v(x_i, y_i))^2]. Zero for an exact planar flow."""
    rms: jax.Array
    """sqrt(M / (2 sum_i w_i)): the root-mean-square residual per velocity component, in the units of the
    velocities (a threshold on it does not depend on the number of points)."""
    num_points: jax.Array
    """Number of points with positive weight."""
    result: RESULTS
    """``successful``; ``insufficient_data`` (fewer than 4 points with positive weight: 8 unknowns);
    ``degenerate`` (the points do not determine the eight parameters, e.g. three of four collinear; a tiny
    ridge keeps the output finite); ``nonfinite``."""


def design_rows(xy: Float[Array, "*batch 2"]) -> tuple[Float[Array, "*batch 8"], Float[Array, "*batch 8"]]:
    """Rows of the linear model eq. (2.2) in the parameters (u0, v0, A, B, C, D, E, F).

    Args:
        xy: ``(..., 2)`` image points.

    Returns:
        ``(Ju, Jv)``, each ``(..., 8)``: u = Ju . theta and v = Jv . theta.
    """
    x, y = xy[..., 0], xy[..., 1]
    one, zero = jnp.ones_like(x), jnp.zeros_like(x)
    Ju = jnp.stack([one, zero, x, y, zero, zero, x * x, x * y], axis=-1)
    Jv = jnp.stack([zero, one, zero, zero, x, y, x * y, y * y], axis=-1)
    return Ju, Jv


def solve_normal(
    N: Float[Array, "*batch 8 8"], b: Float[Array, "*batch 8"]
) -> tuple[Float[Array, "*batch 8"], Float[Array, "*batch"]]:
    """Solve the 8x8 normal equations N theta = b with Jacobi scaling; returns (theta, ill_conditioned).

    Ill-conditioned systems (reciprocal condition number below eps^(3/4) after scaling) get a tiny ridge so
    that the output and its gradient stay finite; the flag reports it.
    """
    dt = real_dtype(N)
    d = jnp.diagonal(N)
    dpos = d > 0
    sc = jnp.where(dpos, 1 / jnp.sqrt(jnp.where(dpos, d, 1)), 0)
    Ns = N * sc[:, None] * sc[None, :]
    ev = jax.lax.stop_gradient(jnp.linalg.eigvalsh(Ns))
    rcond = safe_div(ev[0], ev[-1])
    bad = (rcond < jnp.finfo(dt).eps ** 0.75) | ~jnp.all(dpos)
    ridge = jnp.where(bad, jnp.finfo(dt).eps ** 0.5, 0.0)
    eye = jnp.eye(8, dtype=dt)
    Ns = Ns + ridge * eye + jnp.where(dpos, 0.0, 1.0)[:, None] * eye
    theta = sc * jnp.linalg.solve(Ns, sc * b)
    return theta, bad


@uses_compilation_cache
@jit_throw()
def fit(
    xy: Float[ArrayLike, "*batch 2"],
    uv: Float[ArrayLike, "*batch 2"],
    weights: Float[ArrayLike, "*batch"] | None = None,
    *,
    throw: bool = True,
) -> FlowFit:
    """Fit the flow parameters of eq. (2.2) to observed velocities by least squares (eq. 2.6).

    Args:
        xy: ``(..., 2)`` image points (sparse ``(N, 2)``, or a dense grid ``(H, W, 2)``).
        uv: velocities at ``xy``, same shape.
        weights: optional non-negative weights of the shape ``xy.shape[:-1]`` (0 excludes a point; masks
            of a dense field select a patch this way).
        throw: raise at run time unless the result is successful (``False``: read ``result``; under
            ``vmap`` and in studies).

    Returns:
        A :class:`FlowFit`; ``.residual`` is the planarity criterion M (a patch is planar when it is below
        a threshold, section 2).

    Raises:
        ValueError: shapes that do not match, or fewer than 4 points.
    """
    xy = jnp.asarray(xy)
    uv = jnp.asarray(uv)
    if xy.ndim < 2 or xy.shape[-1] != 2 or uv.shape != xy.shape:
        raise ValueError(
            f"`fit(xy=..., uv=...)` must both have shape (..., 2) with at least one point axis and equal "
            f"shapes; got xy {xy.shape} and uv {uv.shape}"
        )
    shape = xy.shape
    dt = jnp.result_type(xy.dtype, uv.dtype, float)
    xy = xy.reshape(-1, 2).astype(dt)
    uv = uv.reshape(-1, 2).astype(dt)
    n = xy.shape[0]
    if n < 4:
        raise ValueError(f"`fit(xy=...)` must hold at least 4 points (8 unknowns); got {n}")
    if weights is None:
        w = jnp.ones((n,), dt)
    else:
        w = check_weights("fit", weights, shape[:-1], dt).reshape(n)
    finite = jnp.all(jnp.isfinite(xy), axis=-1) & jnp.all(jnp.isfinite(uv), axis=-1) & jnp.isfinite(w)
    all_finite = jnp.all(finite | (w == 0))
    w = jnp.where(finite, w, 0.0)
    xy0 = jnp.where(finite[:, None], xy, 0.0)
    uv0 = jnp.where(finite[:, None], uv, 0.0)
    Ju, Jv = design_rows(xy0)
    N = jnp.einsum("n,ni,nj->ij", w, Ju, Ju) + jnp.einsum("n,ni,nj->ij", w, Jv, Jv)
    b = jnp.einsum("n,ni->i", w * uv0[:, 0], Ju) + jnp.einsum("n,ni->i", w * uv0[:, 1], Jv)
    theta, bad = solve_normal(N, b)
    ru = Ju @ theta - uv0[:, 0]
    rv = Jv @ theta - uv0[:, 1]
    M = jnp.sum(w * (ru * ru + rv * rv))
    wsum = jnp.sum(w)
    rms = safe_sqrt(safe_div(M, 2 * wsum))
    count = jnp.sum(w > 0)
    result = RESULTS.where(bad, RESULTS.degenerate, RESULTS.successful)
    result = RESULTS.where(count < 4, RESULTS.insufficient_data, result)
    result = RESULTS.where(all_finite, result, RESULTS.nonfinite)
    out = FlowFit(FlowParameters.from_array(theta), M, rms, count, result)
    return raise_if_failed(out, result, throw)
