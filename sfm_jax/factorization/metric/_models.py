"""The metric step per projection model: the constraints, their solve for Q and A, motion and depths."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..._checks import MODELS_AFFINE, AffineModel, check_option
from ..._results import RESULTS
from . import _orthographic, _paraperspective, _scaled_orthographic
from ._common import MetricSolution, psd_factor, solve_least_squares, sym_from_vec

__all__ = ["MODELS", "PSD_RTOL", "constraints", "depths", "recover_motion", "solve"]

MODELS = MODELS_AFFINE
"""The models with metric constraints: orthographic, scaled orthographic, paraperspective."""

PSD_RTOL = 1e-10
"""Q counts as not positive definite when its smallest eigenvalue is at most ``PSD_RTOL`` times its
largest (in magnitude); the eigenvalues are then clipped at that floor (the nearest positive
semi-definite matrix, kept invertible)."""

_MODULES = {
    "orthographic": _orthographic,
    "scaled_orthographic": _scaled_orthographic,
    "paraperspective": _paraperspective,
}


def constraints(
    Mhat: Float[Array, "2*F 3"], T: Float[Array, " 2*F"], model: AffineModel
) -> tuple[Float[Array, "n 6"], Float[Array, " n"]]:
    """The model's metric constraints as a linear system ``C q = b`` in ``q = vec_from_sym(Q)``.

    Args:
        Mhat: ``(2F, 3)`` affine motion matrix M̂ (rows m̂_1..m̂_F, then n̂_1..n̂_F).
        T: ``(2F,)`` registration vector (x_1..x_F, y_1..y_F; eq. 25), used by paraperspective.
        model: ``"orthographic"``, ``"scaled_orthographic"`` or ``"paraperspective"``.

    Returns:
        ``(C, b)`` with ``C`` of shape ``(3F, 6)`` (orthographic) or ``(2F + 1, 6)``.
    """
    check_option("metric.constraints", "model", model, MODELS)
    return _MODULES[model].constraints(Mhat, T)


def solve(
    Mhat: Float[Array, "2*F 3"], T: Float[Array, " 2*F"], model: AffineModel, *, psd_rtol: float = PSD_RTOL
) -> MetricSolution:
    """Solve the metric constraints for Q by least squares and factor it as Q = A A^T (section 4.3).

    A is ``L Lambda^{1/2}`` from the eigendecomposition ``Q = L Lambda L^T`` (the paper's Jacobi
    transformation). When Q is not positive definite its eigenvalues are clipped at ``psd_rtol`` times
    the largest (the nearest positive semi-definite matrix, kept invertible) and ``result`` is
    ``RESULTS.not_positive_definite``. ``jax.grad`` through Q and A is finite also when eigenvalues repeat.

    Args:
        Mhat: ``(2F, 3)`` affine motion matrix.
        T: ``(2F,)`` registration vector.
        model: ``"orthographic"``, ``"scaled_orthographic"`` or ``"paraperspective"``.
        psd_rtol: relative eigenvalue floor (see :data:`PSD_RTOL`).

    Returns:
        A :class:`MetricSolution`.
    """
    C, b = constraints(Mhat, T, model)
    q = solve_least_squares(C, b)
    Q_raw = sym_from_vec(q)
    res = C @ q - b
    residual = jnp.sqrt(jnp.mean(res * res))
    lam = jnp.linalg.eigvalsh(jax.lax.stop_gradient(Q_raw))
    scale = jnp.maximum(jnp.max(jnp.abs(lam)), jnp.finfo(Mhat.dtype).tiny)
    floor = jnp.maximum(psd_rtol * scale, jnp.sqrt(jnp.finfo(Mhat.dtype).tiny))
    A, eigenvalues = psd_factor(Q_raw, floor)
    result = RESULTS.where(eigenvalues[0] > floor, RESULTS.successful, RESULTS.not_positive_definite)
    return MetricSolution(
        Q=A @ A.T, Q_raw=Q_raw, A=A, eigenvalues=eigenvalues, residual=residual, result=result
    )


def recover_motion(
    M: Float[Array, "2*F 3"], T: Float[Array, " 2*F"], model: AffineModel
) -> tuple[Float[Array, "F 3 3"], Float[Array, " F"]]:
    """Camera rotations and depths from the metric motion matrix ``M = M̂ A`` (world frame of M).

    Args:
        M: ``(2F, 3)`` metric motion matrix.
        T: ``(2F,)`` registration vector.
        model: ``"orthographic"`` (eq. 4), ``"scaled_orthographic"`` (eqs. 59, 55) or
            ``"paraperspective"`` (eqs. 35-39, closest orthonormals, Gauss-Newton fit to eq. 33; eq. 29).

    Returns:
        ``(rotations (F, 3, 3) with rows i_f, j_f, k_f, depths (F,))``; orthographic depths are ones.
    """
    check_option("metric.recover_motion", "model", model, MODELS)
    return _MODULES[model].recover_motion(M, T)


def depths(M: Float[Array, "2*F 3"], T: Float[Array, " 2*F"], model: AffineModel) -> Float[Array, " F"]:
    """Depths z_f of the centroid from M: eq. (29) (paraperspective), (55) (scaled), ones (orthographic)."""
    check_option("metric.depths", "model", model, MODELS)
    if model == "orthographic":
        return jnp.ones((M.shape[0] // 2,), M.dtype)
    return _MODULES[model].depths(M, T)
