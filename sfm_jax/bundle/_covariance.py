"""First-order (Gauss-Newton) uncertainty at a bundle-adjustment optimum: intrinsics and camera poses.

The Gauss-Newton information ``J^T J / sigma^2`` reduced to the cameras and shared intrinsics by the
Schur complement of the points is singular along the 7 similarity (gauge) directions. The intrinsics are
gauge invariant (:func:`intrinsics_covariance`); camera poses are not, so :func:`camera_covariance` fixes
the gauge by 7 linear constraints ``G^T dx = 0`` and gives the covariance of the constrained solution,
``P S^- P^T`` with ``S^-`` any generalized inverse and ``P = I - N (G^T N)^{-1} G^T`` (``N``: the null
space), the first-order covariance of the gauge-fixed estimate (Triggs et al., "Bundle adjustment: a
modern synthesis", 2000, section 9; Kanatani and Morris, "Gauges and gauge transformations for
uncertainty description of geometric structure with indeterminacy", IEEE Trans. IT 2001).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from ..intrinsics import get_model
from ..solve._list_linearize import linearize, normal_equations
from ..solve._list_reduced import reduced_system
from ..solve._options import Behind
from ._adjust import _base_intrinsics, _free_intrinsics, _spec
from ._layout import analyze
from ._problem import BundleProblem, check_problem

__all__ = [
    "IntrinsicsCovariance",
    "intrinsics_covariance",
    "CameraCovariance",
    "camera_covariance",
    "GAUGES",
    "Gauge",
]

#: ``camera_covariance(gauge=...)``: ``"cameras"`` holds the camera centres' centroid, their orientation
#: about it and their scale (inner constraints on the centres: the gauge in which the centres' covariance
#: has the smallest trace, as a least-squares similarity alignment of the centres gives); ``"first_camera"``
#: holds the first camera's pose and its distance to the second (COLMAP's convention).
Gauge = Literal["cameras", "first_camera"]
GAUGES: tuple[Gauge, ...] = get_args(Gauge)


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
    fixed: str | Sequence[str] | None = None,
    sigma: float | Float[ArrayLike, ""] | None = None,
    behind: Behind = "drop",
) -> IntrinsicsCovariance:
    """The first-order covariance of the free intrinsics of ``problem`` at an optimum.

    Pass ``bundle_adjust(...).problem`` with the same ``shared_intrinsics`` and ``fixed`` as the solve.

    Args:
        problem: the refined problem.
        shared_intrinsics: as in ``bundle_adjust``.
        fixed: as in ``bundle_adjust`` (None: the camera model's default).
        sigma: the observation noise (pixels); default estimated from the residuals.
        behind: as in ``bundle_adjust``.
    """
    check_problem(problem, "intrinsics_covariance")
    model = get_model(problem.camera_model)
    spec = _spec(problem, model, shared_intrinsics, fixed, "squared", behind)
    base = _base_intrinsics(jnp.asarray(problem.intrinsics), spec, problem.num_cameras)
    free = spec.free
    lay = analyze(problem, pairs=True)
    names = tuple(model.names[j] for j in free)
    return _cov(problem, base, spec, lay, None if sigma is None else jnp.asarray(sigma), tuple(free), names)


def _information(problem, base, spec, lay, kc, ks):
    """The reduced information ``S`` (cameras and shared intrinsics) and the linearisation's blocks."""
    obs = problem.observations[lay.order]
    one = jnp.asarray(1.0, problem.points.dtype)
    b = linearize(problem.rotations, problem.translations, kc, ks, problem.points, base, obs, spec, lay, one)
    ne = normal_equations(b, lay)
    zeros = (jnp.zeros_like(ne.gc), jnp.zeros_like(ne.gp), jnp.zeros_like(ne.gs))
    S, _ = reduced_system(b, ne, lay, 0.0, zeros)
    return S, b


def _gauge_inverse(S):
    """A generalized inverse of ``S``, the null space ``(n, 7)`` and the Jacobi-scaled spectrum.

    Jacobi scaling, then the 7 smallest eigenvalues (the similarity gauge) are dropped; a direction the
    data do not determine beyond the gauge shows as a huge variance rather than being dropped.
    """
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.diagonal(S), 1e-300))
    w, Q = jnp.linalg.eigh(S * d[:, None] * d[None, :])
    keep = jnp.arange(w.shape[0]) >= 7
    winv = jnp.where(keep, 1.0 / jnp.where(keep & (w > 0), w, jnp.finfo(w.dtype).tiny), 0.0)
    Sinv = ((Q * winv[None, :]) @ Q.T) * d[:, None] * d[None, :]
    return Sinv, Q[:, :7] * d[:, None], w


def _sigma(b, S, problem, sigma):
    N = b.r.shape[0]
    n_par = S.shape[0] + 3 * problem.num_points
    dof = jnp.maximum(2 * N - n_par + 7, 1)
    return jnp.sqrt(jnp.sum(b.r * b.r) / dof) if sigma is None else sigma


@eqx.filter_jit
def _cov(problem, base, spec, lay, sigma, free, names):
    C = problem.num_cameras
    kc, ks = _free_intrinsics(base, spec, C)
    S, b = _information(problem, base, spec, lay, kc, ks)
    Sinv, _, w = _gauge_inverse(S)
    tol = jnp.max(w) * 1e-12
    sigma = _sigma(b, S, problem, sigma)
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


class CameraCovariance(eqx.Module):
    """First-order covariance of every camera's centre and orientation, the gauge fixed by ``gauge``.

    Orientation errors are the small rotation ``delta`` (radians, world axes) with ``R = exp([delta]_x)
    R_hat``; centres are ``t = -R^T T``.
    """

    gauge: Gauge = eqx.field(static=True)
    """How the 7-parameter similarity gauge is fixed (:data:`GAUGES`)."""
    centers: jax.Array
    """``(C, 3)`` the camera centres."""
    center_cov: jax.Array
    """``(C, 3, 3)`` their covariances (world units squared)."""
    center_std: jax.Array
    """``(C, 3)`` standard deviations of the centres' x, y, z."""
    rotation_cov: jax.Array
    """``(C, 3, 3)`` covariances of the orientation errors ``delta`` (radians squared)."""
    rotation_std: jax.Array
    """``(C, 3)`` standard deviations of ``delta`` about the world x, y, z axes (radians)."""
    sigma: jax.Array
    """The noise standard deviation used (given, or ``sqrt(2 cost / (2N - n + 7))``)."""
    rank_deficiency: jax.Array
    """Number of eigenvalues of the Jacobi-scaled reduced information below 1e-12 of the largest (7
    expected: the gauge; more means directions the data do not determine)."""


def camera_covariance(
    problem: BundleProblem,
    *,
    shared_intrinsics: bool | None = None,
    fixed: str | Sequence[str] | None = None,
    sigma: float | Float[ArrayLike, ""] | None = None,
    behind: Behind = "drop",
    gauge: Gauge = "cameras",
) -> CameraCovariance:
    """The first-order covariance of each camera's centre and orientation at an optimum, gauge fixed.

    Pass ``bundle_adjust(...).problem`` with the same ``shared_intrinsics`` and ``fixed`` as the solve;
    the free intrinsics are marginalised (their uncertainty is included). The reduced camera system is
    formed and inverted densely: ``O((C dc)^3)``.

    Args:
        problem: the refined problem (at least 2 cameras).
        shared_intrinsics: as in ``bundle_adjust``.
        fixed: as in ``bundle_adjust`` (None: the camera model's default).
        sigma: the observation noise (pixels); default estimated from the residuals.
        behind: as in ``bundle_adjust``.
        gauge: ``"cameras"`` (default) or ``"first_camera"`` (:data:`GAUGES`; docs/colmap.md).
    """
    from .._checks import check_option

    check_problem(problem, "camera_covariance")
    check_option("camera_covariance", "gauge", gauge, GAUGES)
    if problem.num_cameras < 2:
        raise ValueError(
            f"`camera_covariance(problem=...)` must have at least 2 cameras; got {problem.num_cameras}"
        )
    model = get_model(problem.camera_model)
    spec = _spec(problem, model, shared_intrinsics, fixed, "squared", behind)
    base = _base_intrinsics(jnp.asarray(problem.intrinsics), spec, problem.num_cameras)
    free = spec.free
    lay = analyze(problem, pairs=True)
    return _camera_cov(
        problem, base, spec, lay, None if sigma is None else jnp.asarray(sigma), tuple(free), gauge
    )


def _skew(v):
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -v[..., 2], v[..., 1]], -1),
            jnp.stack([v[..., 2], z, -v[..., 0]], -1),
            jnp.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


@eqx.filter_jit
def _camera_cov(problem, base, spec, lay, sigma, free, gauge):
    C = problem.num_cameras
    kc, ks = _free_intrinsics(base, spec, C)
    S, b = _information(problem, base, spec, lay, kc, ks)
    Sinv, Nul, w = _gauge_inverse(S)
    n, dc = S.shape[0], spec.dc
    R, T = problem.rotations, problem.translations
    t = problem.positions
    # d t_c = Jt_c [d delta_c; d T_c] with Jt_c = [-R^T [T]_x, -R^T] (R <- exp([delta]_x) R)
    Rt = jnp.swapaxes(R, 1, 2)
    Jt = jnp.concatenate([-Rt @ _skew(T), -Rt], axis=2)  # (C, 3, 6)
    if gauge == "cameras":
        tc = t - jnp.mean(t, axis=0, keepdims=True)
        A = jnp.concatenate(
            [jnp.broadcast_to(jnp.eye(3), (C, 3, 3)), _skew(tc), tc[:, None, :]], axis=1
        )  # (C, 7, 3): sum dt, sum tc x dt, sum tc . dt
        Gc = A @ Jt  # (C, 7, 6)
    else:
        u = (t[1] - t[0]) / jnp.linalg.norm(t[1] - t[0])
        Gc = jnp.zeros((C, 7, 6), S.dtype)
        Gc = Gc.at[0, :6, :].set(jnp.eye(6))
        Gc = Gc.at[1, 6, :].set(u @ Jt[1])
    blocks = jnp.zeros((C, 7, dc), S.dtype).at[:, :, :6].set(Gc)
    Gt = jnp.zeros((7, n), S.dtype).at[:, : C * dc].set(jnp.transpose(blocks, (1, 0, 2)).reshape(7, C * dc))
    P = jnp.eye(n, dtype=S.dtype) - Nul @ jnp.linalg.solve(Gt @ Nul, Gt)
    sigma = _sigma(b, S, problem, sigma)
    cov = sigma**2 * (P @ Sinv @ P.T)
    cc = jnp.arange(C)
    pose = cov[: C * dc, : C * dc].reshape(C, dc, C, dc)[cc, :6, cc, :6]  # (C, 6, 6)
    center_cov = Jt @ pose @ jnp.swapaxes(Jt, 1, 2)
    rot_cov = pose[:, :3, :3]
    std = lambda M: jnp.sqrt(jnp.maximum(jnp.diagonal(M, axis1=1, axis2=2), 0.0))  # noqa: E731
    return CameraCovariance(
        gauge=gauge,
        centers=t,
        center_cov=center_cov,
        center_std=std(center_cov),
        rotation_cov=rot_cov,
        rotation_std=std(rot_cov),
        sigma=sigma,
        rank_deficiency=jnp.sum(w <= jnp.max(w) * 1e-12),
    )
