"""The flow parameters of a planar patch and the structure-and-motion result (Kanatani 1987)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._results import RESULTS

__all__ = ["FlowParameters", "PlanarMotion"]

_NAMES = ("u0", "v0", "A", "B", "C", "D", "E", "F")


class FlowParameters(eqx.Module):
    """The eight flow parameters of a moving plane (Kanatani 1987, eqs. 2.2 and 2.3).

    The flow at image point (x, y) is ``u = u0 + A x + B y + (E x + F y) x``,
    ``v = v0 + C x + D y + (E x + F y) y`` (eq. 2.2). Footnote 3: they are u, v, du/dx, du/dy, dv/dx, dv/dy,
    (1/2) d2u/dx2 and (1/2) d2v/dy2 at the image origin. Every field is an array of the same shape (scalars
    for one patch; a leading batch axis under ``jax.vmap`` or for several patches). Units: u0, v0 are image
    lengths per second, A..D are rates (1/s), E, F are 1/(length s).
    """

    u0: jax.Array = eqx.field(converter=jnp.asarray)
    """Translation component u of the flow at the origin."""
    v0: jax.Array = eqx.field(converter=jnp.asarray)
    """Translation component v of the flow at the origin."""
    A: jax.Array = eqx.field(converter=jnp.asarray)
    """du/dx at the origin."""
    B: jax.Array = eqx.field(converter=jnp.asarray)
    """du/dy at the origin."""
    C: jax.Array = eqx.field(converter=jnp.asarray)
    """dv/dx at the origin."""
    D: jax.Array = eqx.field(converter=jnp.asarray)
    """dv/dy at the origin."""
    E: jax.Array = eqx.field(converter=jnp.asarray)
    """Fanning coefficient along x: (1/2) d2u/dx2 = d2v/dxdy at the origin."""
    F: jax.Array = eqx.field(converter=jnp.asarray)
    """Fanning coefficient along y: (1/2) d2v/dy2 = d2u/dxdy at the origin."""

    def as_array(self) -> jax.Array:
        """Stack the parameters along a new last axis in the order (u0, v0, A, B, C, D, E, F)."""
        return jnp.stack([getattr(self, n) for n in _NAMES], axis=-1)

    @classmethod
    def from_array(cls, x) -> FlowParameters:
        """Build from an array ``(..., 8)`` in the order (u0, v0, A, B, C, D, E, F)."""
        x = jnp.asarray(x)
        if x.ndim < 1 or x.shape[-1] != 8:
            raise ValueError(f"`FlowParameters.from_array(x=...)` must have shape (..., 8); got {x.shape}")
        return cls(*(x[..., i] for i in range(8)))


class PlanarMotion(eqx.Module):
    """Structure and motion of a planar patch recovered from its flow parameters (Kanatani 1987).

    Conventions (Kanatani's, Fig. 1): image plane z = 0, viewpoint (0, 0, -f), plane z = p x + q y + r, the
    plane translating with velocity (a, b, c) at its point (0, 0, r) and rotating with (omega_1, omega_2,
    omega_3) about it. The absolute depth r is not determined by the flow (Theorems 1, 2): the translation
    is returned as ``translation_ratio = (a, b, c) / (f + r)``; pick r and multiply by ``f + r`` (see
    :meth:`translation`).

    ``sfm_jax.flow.recover`` returns it with a leading axis of 2 on every field (the two perspective
    solutions, Theorem 2); ``sfm_jax.flow.pseudo_orthographic`` without it (the unique solution of
    Theorem 1).
    """

    p: jax.Array
    """Gradient component p of the plane z = p x + q y + r (dimensionless)."""
    q: jax.Array
    """Gradient component q of the plane."""
    omega: jax.Array
    """``(..., 3)`` rotation velocity (omega_1, omega_2, omega_3) in rad/s about (0, 0, r)."""
    translation_ratio: jax.Array
    """``(..., 3)`` the determinable (a, b, c) / (f + r) in 1/s; the same for both perspective solutions
    (to rounding: each is polished separately)."""
    pseudo_orthographic_index: jax.Array
    """Index (0 or 1) of the perspective solution that corresponds to the pseudo-orthographic solution
    (the one whose gradient is nearest Theorem 1's; the surface far away, small projective distortion).
    Repeated along the leading axis by ``recover`` so every field has it; 0 for ``pseudo_orthographic``."""
    result: RESULTS
    """Outcome per solution: ``RESULTS.successful``; ``uninformative`` (footnote 10); ``no_second_solution``
    (c' = 0, Lemma 1: the solution is unique and the second entry repeats it); ``degenerate`` (a gradient
    is infinite: the plane contains the line of sight); ``nonfinite`` (input not finite)."""

    @property
    def gradient(self) -> jax.Array:
        """``(..., 2)`` the gradient (p, q)."""
        return jnp.stack([self.p, self.q], axis=-1)

    def translation(self, r, focal) -> jax.Array:
        """``(..., 3)`` translation velocity (a, b, c) at (0, 0, r) for a chosen absolute depth ``r``."""
        s = jnp.asarray(focal) + jnp.asarray(r)
        return self.translation_ratio * jnp.expand_dims(s, -1)

    def as_array(self) -> jax.Array:
        """``(..., 8)`` the recovered quantities (p, q, omega_1, omega_2, omega_3, a', b', c') stacked."""
        return jnp.concatenate(
            [self.p[..., None], self.q[..., None], self.omega, self.translation_ratio], axis=-1
        )
