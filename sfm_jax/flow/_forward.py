"""Forward model: flow parameters of a moving plane and the flow they induce (Kanatani 1987, section 2)."""

from __future__ import annotations

import functools
from typing import Literal, get_args

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, ScalarLike

from .._checks import check_option
from ._types import FlowParameters, PlanarMotion

__all__ = ["flow_parameters", "flow_parameters_from_motion", "flow_field", "image_velocity"]

Projection = Literal["perspective", "pseudo_orthographic", "orthographic"]
"""The projections of the flow model (Kanatani 1988: perspective, and its two approximations)."""
PROJECTIONS: tuple[Projection, ...] = get_args(Projection)


def _check_omega(fn: str, omega) -> jax.Array:
    omega = jnp.asarray(omega)
    if omega.ndim < 1 or omega.shape[-1] != 3:
        raise ValueError(f"`{fn}(omega=...)` must have shape (..., 3); got {omega.shape}")
    return omega


@functools.partial(jax.jit, static_argnames=("projection",))
def flow_parameters(
    p: Float[ArrayLike, "*batch"],
    q: Float[ArrayLike, "*batch"],
    r: Float[ArrayLike, "*batch"],
    a: Float[ArrayLike, "*batch"],
    b: Float[ArrayLike, "*batch"],
    c: Float[ArrayLike, "*batch"],
    omega: Float[ArrayLike, "*batch 3"],
    focal: ScalarLike,
    *,
    projection: Projection = "perspective",
) -> FlowParameters:
    """Flow parameters of the plane z = p x + q y + r moving rigidly (Kanatani 1987, eqs. 2.3-2.5).

    Conventions (Fig. 1): image plane z = 0, viewpoint (0, 0, -f); the plane translates with (a, b, c) at
    its point (0, 0, r) and rotates with ``omega`` (rad/s) about that point.

    Args:
        p: gradient component p of the plane z = p x + q y + r (scalars, or arrays that broadcast).
        q: gradient component q.
        r: absolute depth r (distance of the plane from the image plane along the z-axis).
        a: translation velocity component along x at (0, 0, r).
        b: translation velocity component along y.
        c: translation velocity component along z.
        omega: ``(..., 3)`` rotation velocity (omega_1, omega_2, omega_3) in rad/s.
        focal: focal length f (the viewpoint's distance from the image plane).
        projection: ``"perspective"`` (eq. 2.3), ``"pseudo_orthographic"`` (eq. 2.5: E = omega_2 / f,
            F = -omega_1 / f, the rest as eq. 2.3) or ``"orthographic"`` (eq. 2.4, the limit f -> oo;
            ``focal`` is ignored).

    Returns:
        The :class:`FlowParameters`.
    """
    check_option("flow_parameters", "projection", projection, PROJECTIONS)
    omega = _check_omega("flow_parameters", omega)
    p, q, r, a, b, c = (jnp.asarray(t) for t in (p, q, r, a, b, c))
    w1, w2, w3 = omega[..., 0], omega[..., 1], omega[..., 2]
    if projection == "orthographic":
        zero = jnp.zeros_like(p * w1)
        return FlowParameters(a + zero, b + zero, p * w2, q * w2 - w3, -p * w1 + w3, -q * w1, zero, zero)
    f = jnp.asarray(focal)
    g = f + r
    u0, v0 = f * a / g, f * b / g
    A = p * w2 - (p * a + c) / g
    B = q * w2 - w3 - q * a / g
    C = -p * w1 + w3 - p * b / g
    D = -q * w1 - (q * b + c) / g
    if projection == "perspective":
        E = (w2 + p * c / g) / f
        F = (-w1 + q * c / g) / f
    else:
        E = w2 / f + jnp.zeros_like(p * c / g)
        F = -w1 / f + jnp.zeros_like(q * c / g)
    return FlowParameters(u0, v0, A, B, C, D, E, F)


@jax.jit
def flow_parameters_from_motion(motion: PlanarMotion, focal: ScalarLike) -> FlowParameters:
    """Flow parameters (eq. 2.3) of a :class:`PlanarMotion`, in terms of its ratios (a, b, c) / (f + r).

    Works on the pair returned by ``recover`` (leading axis 2): both solutions give the same flow
    parameters, which is the ambiguity of Theorem 2.
    """
    f = jnp.asarray(focal)
    p, q = motion.p, motion.q
    w1, w2, w3 = motion.omega[..., 0], motion.omega[..., 1], motion.omega[..., 2]
    ta, tb, tc = (motion.translation_ratio[..., i] for i in range(3))
    return FlowParameters(*eq23_from_ratios(p, q, w1, w2, w3, ta, tb, tc, f))


def eq23_from_ratios(
    p: Float[Array, "*batch"],
    q: Float[Array, "*batch"],
    w1: Float[Array, "*batch"],
    w2: Float[Array, "*batch"],
    w3: Float[Array, "*batch"],
    ta: Float[Array, "*batch"],
    tb: Float[Array, "*batch"],
    tc: Float[Array, "*batch"],
    f: Float[Array, ""],
) -> tuple[Float[Array, "*batch"], ...]:
    """Eq. (2.3) with the translation as ratios ta, tb, tc = (a, b, c) / (f + r): (u0, v0, A, ..., F)."""
    return (
        f * ta,
        f * tb,
        p * w2 - p * ta - tc,
        q * w2 - w3 - q * ta,
        -p * w1 + w3 - p * tb,
        -q * w1 - q * tb - tc,
        (w2 + p * tc) / f,
        (-w1 + q * tc) / f,
    )


@jax.jit
def flow_field(params: FlowParameters, xy: Float[ArrayLike, "*batch 2"]) -> Float[Array, "*batch 2"]:
    """The flow (u, v) that ``params`` induce at image points ``xy`` (eq. 2.2).

    Args:
        params: scalar :class:`FlowParameters` (vmap for several).
        xy: ``(..., 2)`` image points (x, y).

    Returns:
        ``(..., 2)`` velocities (u, v).
    """
    xy = jnp.asarray(xy)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise ValueError(f"`flow_field(xy=...)` must have shape (..., 2); got {xy.shape}")
    x, y = xy[..., 0], xy[..., 1]
    fan = params.E * x + params.F * y
    u = params.u0 + params.A * x + params.B * y + fan * x
    v = params.v0 + params.C * x + params.D * y + fan * y
    return jnp.stack([u, v], axis=-1)


@jax.jit
def image_velocity(
    xy: Float[ArrayLike, "*batch 2"],
    p: ScalarLike,
    q: ScalarLike,
    r: ScalarLike,
    a: ScalarLike,
    b: ScalarLike,
    c: ScalarLike,
    omega: Float[ArrayLike, " 3"],
    focal: ScalarLike,
) -> Float[Array, "*batch 2"]:
    """Image velocity of the moving plane at image points ``xy`` from the 3-D model (Appendix A).

    An independent route to eq. (2.2): back-project (x, y) onto the plane (eq. A.2), move the scene point
    rigidly (eq. A.3) and differentiate the perspective projection (eqs. 2.1, A.5). No quadratic form is
    assumed, so this checks eqs. (2.2)-(2.3).

    Args:
        xy: ``(..., 2)`` image points.
        p: gradient component p of the plane z = p x + q y + r.
        q: gradient component q.
        r: absolute depth r.
        a: translation velocity along x at (0, 0, r).
        b: translation velocity along y.
        c: translation velocity along z.
        omega: ``(3,)`` rotation velocity in rad/s.
        focal: focal length f.

    Returns:
        ``(..., 2)`` image velocities.
    """
    xy = jnp.asarray(xy)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise ValueError(f"`image_velocity(xy=...)` must have shape (..., 2); got {xy.shape}")
    omega = _check_omega("image_velocity", omega)
    f = jnp.asarray(focal)
    x, y = xy[..., 0], xy[..., 1]
    den = f - p * x - q * y
    X = (f + r) * x / den
    Y = (f + r) * y / den
    Z = f * (p * x + q * y + r) / den  # eq. (A.2)
    rel = jnp.stack([X, Y, Z - r], axis=-1)
    trans = jnp.broadcast_to(jnp.stack(jnp.broadcast_arrays(a, b, c), axis=-1), rel.shape)
    vel = trans + jnp.cross(jnp.broadcast_to(omega, rel.shape), rel)  # eq. (A.3)
    g = f + Z
    xd = f * vel[..., 0] / g - f * X * vel[..., 2] / g**2  # eq. (A.5)
    yd = f * vel[..., 1] / g - f * Y * vel[..., 2] / g**2
    return jnp.stack([xd, yd], axis=-1)
