"""Robust losses rho(s) of the squared residual norm s, applied as a rescaling of the residual.

A residual 2-vector e with s = |e|^2 is replaced by ``sqrt(rho(s) / s) * e`` so that its squared norm is
rho(s): the robust problem stays an ordinary least-squares problem (Gauss-Newton, the Schur complement and
implicit differentiation apply unchanged). Every rho has rho(s) ~ s near zero; the factor is computed with
the double-``where`` idiom so that it and its derivatives are finite at s = 0.
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp

Loss = Literal["squared", "huber", "cauchy"]
LOSSES = ("squared", "huber", "cauchy")


def rho(loss: str, s, c):
    """Evaluate the loss of a squared norm ``s`` with scale ``c`` (same units as the residual)."""
    if loss == "squared":
        return s
    c2 = c * c
    if loss == "huber":
        safe = jnp.where(s > c2, s, c2)
        return jnp.where(s > c2, 2.0 * c * jnp.sqrt(safe) - c2, s)
    if loss == "cauchy":
        return c2 * jnp.log1p(s / c2)
    raise ValueError(f"unknown loss {loss!r}")


def scale_factor(loss: str, s, c):
    """``sqrt(rho(s) / s)``, equal to 1 for the squared loss and at ``s = 0``; finite gradients everywhere."""
    if loss == "squared":
        return jnp.ones_like(s)
    c2 = c * c
    if loss == "huber":
        big = s > c2
        safe = jnp.where(big, s, c2)
        ratio = jnp.where(big, 2.0 * c / jnp.sqrt(safe) - c2 / safe, jnp.ones_like(s))
        return jnp.sqrt(ratio)
    if loss == "cauchy":
        x = s / c2
        small = x < 1e-6
        safe = jnp.where(small, jnp.ones_like(x), x)
        ratio = jnp.where(small, 1.0 - 0.5 * x + x * x / 3.0, jnp.log1p(safe) / safe)
        return jnp.sqrt(ratio)
    raise ValueError(f"unknown loss {loss!r}")
