"""The implicit-function adjoint of ``refine`` and ``bundle_adjust``, without a host callback.

``optimistix.ImplicitAdjoint`` solves the tangent system with ``lineax.linear_solve``, which puts an
``eqx.error_if`` (a host callback) into every program that differentiates the solve: its tangent solve
throws by default, and lineax's reverse-mode and higher-order rules throw unconditionally. JAX never writes
a program with a host callback to its persistent compilation cache, so every gradient through ``refine``
was compiled again in every process (the test suite, the CLI, a notebook kernel).

:class:`ImplicitAdjoint` computes the same tangents as ``optimistix.ImplicitAdjoint(lineax.SVD())``: the
minimum-norm solution ``-H^+ (d rewrite / d inputs) t`` of the implicit function theorem, ``H`` the
Jacobian of the optimality condition at the root (for least squares the Gauss-Newton Hessian, with the
gauge null space), with lineax's default cutoff ``2 eps n`` of the largest singular value. It
materialises ``H`` (as ``lineax.SVD`` does) and applies ``jnp.linalg.pinv``, whose derivative is JAX's own
rule (no callback), so first- and second-order derivatives (``jax.grad``, ``jax.jacfwd`` of a covariance)
compile to programs that persist. The pseudo-inverse has no failure mode: a non-finite ``H`` gives NaN
tangents, where optimistix raised at run time.
"""

from __future__ import annotations

import functools as ft

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import optimistix as optx
from jax.flatten_util import ravel_pytree

__all__ = ["ImplicitAdjoint", "default_adjoint", "DENSE_ADJOINT_MAX"]

DENSE_ADJOINT_MAX = 3000
"""Largest number of unknowns for which the default adjoint materialises the optimality Jacobian."""


class ImplicitAdjoint(optx.AbstractAdjoint):
    """Implicit-function adjoint through a dense pseudo-inverse (no host callback); see the module."""

    rcond: float | None = None
    """Singular values below ``rcond`` times the largest are treated as zero; default ``2 eps n``."""

    def apply(self, primal_fn, rewrite_fn, inputs, tags):  # noqa: D102 (optimistix's AbstractAdjoint.apply)
        del tags  # the pseudo-inverse needs no structure
        inputs = inputs + (ft.partial(eqxi.while_loop, kind="lax"),)
        root, residual = _implicit(primal_fn, rewrite_fn, inputs, self.rcond)
        return root, jtu.tree_map(eqxi.nondifferentiable_backward, residual)


@eqx.filter_custom_jvp
def _implicit(fn_primal, fn_rewrite, inputs, rcond):
    del fn_rewrite, rcond
    return jtu.tree_map(jnp.asarray, fn_primal(inputs))


def _none(x) -> bool:
    return x is None


@_implicit.def_jvp
def _implicit_jvp(primals, tangents):
    fn_primal, fn_rewrite, inputs, rcond = primals
    t_fn_primal, t_fn_rewrite, t_inputs, t_rcond = tangents
    if jtu.tree_leaves((t_fn_primal, t_fn_rewrite, t_rcond)):
        raise ValueError("ImplicitAdjoint differentiates only with respect to the solve's inputs")
    no_tangent = jtu.tree_map(_none, t_inputs, is_leaf=_none)
    nondiff, diff = eqx.partition(inputs, no_tangent, is_leaf=_none)
    root, residual = _implicit(fn_primal, fn_rewrite, inputs, rcond)

    flat_root, unravel = ravel_pytree(root)

    def condition(flat):  # the optimality condition as a function of the (flattened) root
        return ravel_pytree(fn_rewrite(unravel(flat), residual, inputs))[0]

    def condition_of_inputs(d):
        return fn_rewrite(root, residual, eqx.combine(d, nondiff))

    _, t_condition = jax.jvp(condition_of_inputs, (diff,), (t_inputs,))
    b = ravel_pytree(t_condition)[0]
    H = jax.jacfwd(condition)(flat_root)
    n = flat_root.size
    cutoff = 2 * jnp.finfo(H.dtype).eps * n if rcond is None else rcond
    t_root = unravel(-(jnp.linalg.pinv(H, rtol=cutoff) @ b))
    return (root, residual), (t_root, _zeros_like(residual))


def _zeros_like(tree):
    if hasattr(jax.custom_derivatives, "zero_from_primal"):
        return jax.custom_derivatives.zero_from_primal(tree, symbolic_zeros=True)  # pyright: ignore
    return jtu.tree_map(jnp.zeros_like, tree)


def default_adjoint(num_unknowns: int) -> optx.AbstractAdjoint:
    """The default adjoint of ``refine`` and ``bundle_adjust`` for a solve with ``num_unknowns`` unknowns.

    :class:`ImplicitAdjoint` (dense pseudo-inverse, no host callback) up to :data:`DENSE_ADJOINT_MAX`;
    beyond, optimistix's implicit adjoint with conjugate gradients (``rtol`` 1e-10, ``atol`` 1e-14, at most
    10 n steps), whose step limit must still raise.
    """
    if num_unknowns <= DENSE_ADJOINT_MAX:
        return ImplicitAdjoint()
    return optx.ImplicitAdjoint(linear_solver=lx.CG(rtol=1e-10, atol=1e-14, max_steps=10 * num_unknowns))
