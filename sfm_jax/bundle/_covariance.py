"""First-order (Gauss-Newton) uncertainty of the intrinsics at a bundle-adjustment optimum."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from ..camera_models import get_model
from ..solve._list_linearize import linearize, normal_equations
from ..solve._list_reduced import reduced_system
from ._adjust import _spec
from ._layout import analyze
from ._problem import BundleProblem, check_problem

__all__ = ["IntrinsicsCovariance", "intrinsics_covariance"]


class IntrinsicsCovariance(eqx.Module):
    """First-order covariance of the free intrinsics, gauge fixed.

    The Gauss-Newton information ``J^T J / sigma^2`` is reduced to cameras and shared intrinsics by the
    Schur complement of the points (the marginal information of those parameters); its Moore-Penrose
    inverse is the covariance in the minimum-norm gauge. The intrinsics are invariant under the
    7-parameter similarity gauge, so their variances do not depend on how the gauge is fixed.
    """

    names: tuple = eqx.field(static=True)
    """The free intrinsics' names."""
    values: jax.Array
    """``(nf,)`` shared or ``(C, nf)`` per camera: their values."""
    std: jax.Array
    """Same shape: first-order standard deviations."""
    cov: jax.Array
    """``(nf, nf)`` (shared) or ``(C, nf, nf)`` (per camera): covariance blocks."""
    sigma: jax.Array
    """The noise standard deviation used (given, or ``sqrt(2 cost / (2N - n + 7))``)."""
    rank_deficiency: jax.Array
    """Number of eigenvalues of the Jacobi-scaled reduced information below 1e-12 of the largest (7
    expected: the gauge; more means directions the data do not determine)."""


def intrinsics_covariance(
    problem: BundleProblem,
    *,
    shared_intrinsics: bool | None = None,
    fixed: str | Sequence[str] = (),
    sigma: float | Float[ArrayLike, ""] | None = None,
    behind: str = "drop",
) -> IntrinsicsCovariance:
    """The first-order covariance of the free intrinsics of ``problem`` at an optimum.

    Pass ``bundle_adjust(...).problem`` with the same ``shared_intrinsics`` and ``fixed`` as the solve.

    Args:
        problem: the refined problem.
        shared_intrinsics: as in ``bundle_adjust``.
        fixed: as in ``bundle_adjust``.
        sigma: the observation noise (pixels); default estimated from the residuals.
        behind: as in ``bundle_adjust``.
    """
    check_problem(problem, "intrinsics_covariance")
    model = get_model(problem.camera_model)
    if isinstance(fixed, str):
        fixed = (fixed,)
    spec, base = _spec(problem, model, shared_intrinsics, fixed, "squared", behind)
    free = spec.free
    lay = analyze(problem, pairs=True)
    names = tuple(model.names[j] for j in free)
    return _cov(problem, base, spec, lay, None if sigma is None else jnp.asarray(sigma), tuple(free), names)


@eqx.filter_jit
def _cov(problem, base, spec, lay, sigma, free, names):
    C = problem.num_cameras
    idx = jnp.asarray(free, jnp.int32)
    if spec.shared:
        kc, ks = jnp.zeros((C, 0)), base[idx]
    else:
        kc, ks = base[:, idx], jnp.zeros((0,))
    obs = problem.observations[lay.order]
    one = jnp.asarray(1.0, problem.points.dtype)
    b = linearize(problem.rotations, problem.translations, kc, ks, problem.points, base, obs, spec, lay, one)
    ne = normal_equations(b, lay)
    zeros = (jnp.zeros_like(ne.gc), jnp.zeros_like(ne.gp), jnp.zeros_like(ne.gs))
    S, _ = reduced_system(b, ne, lay, 0.0, zeros)
    # Jacobi scaling, then drop the 7 smallest eigenvalues (the similarity gauge); a direction the data do
    # not determine beyond the gauge shows as a huge variance rather than being dropped.
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.diagonal(S), 1e-300))
    w, Q = jnp.linalg.eigh(S * d[:, None] * d[None, :])
    keep = jnp.arange(w.shape[0]) >= 7
    winv = jnp.where(keep, 1.0 / jnp.where(keep & (w > 0), w, jnp.finfo(w.dtype).tiny), 0.0)
    Sinv = ((Q * winv[None, :]) @ Q.T) * d[:, None] * d[None, :]
    tol = jnp.max(w) * 1e-12
    N = obs.shape[0]
    n_par = S.shape[0] + 3 * problem.num_points
    dof = jnp.maximum(2 * N - n_par + 7, 1)
    if sigma is None:
        sigma = jnp.sqrt(jnp.sum(b.r * b.r) / dof)
    dc = spec.dc
    nf = len(free)
    if spec.shared:
        cov = sigma**2 * Sinv[C * dc :, C * dc :]
        values = ks
        std = jnp.sqrt(jnp.diagonal(cov))
    else:
        blocks = Sinv[: C * dc, : C * dc].reshape(C, dc, C, dc)
        cc = jnp.arange(C)
        cov = sigma**2 * blocks[cc, 6:, cc, 6:]
        values = kc
        std = jnp.sqrt(jnp.diagonal(cov, axis1=1, axis2=2))
    del nf
    return IntrinsicsCovariance(
        names=names, values=values, std=std, cov=cov, sigma=sigma, rank_deficiency=jnp.sum(w <= tol)
    )
