"""The compiled program of one start of :func:`sfm_jax.refine`, in either layout.

:func:`refine_start` orthonormalizes the start, runs the Levenberg-Marquardt engine (:mod:`sfm_jax.solve`:
:class:`~sfm_jax.solve.GridSystem` on ``(F, P)`` grids, :class:`~sfm_jax.solve.ListSystem` on the list of
observed entries) or the paper's alternating method (grids only), classifies the outcome
(:class:`~sfm_jax.RESULTS`), moves the solution into the gauge of section 5.2 and builds the
:class:`~sfm_jax.Reconstruction`; :func:`pick` keeps the better of a mirror pair. What depends on the
layout (the errors, the counts per frame and point, the collapse test) is a :class:`GridObservations` or a
:class:`ListObservations`; the rest is written once.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import gauge as _gauge
from .._checks import is_concrete
from .._results import RESULTS, is_hard_failure
from ..reconstruction import Reconstruction
from ..rotations import nearest_orthonormal_pair
from ..runtime import filter_jit_quick_when_small
from ..solve import GridProblem, GridSystem, Layout, ListSystem, Solution, SolverStats, Spec, least_squares
from ..solve import _grid_problem as pb
from ..solve._alternating import AlternatingLevenbergMarquardt
from ..solve._levenberg_marquardt import run_optimistix, solution_from
from ..solve._list_system import default_loss_scale, solve_list

__all__ = ["COLLAPSE_TOL", "STATIC_TOL", "GridObservations", "ListObservations", "pick", "refine_start"]

#: Below this (normalized image units for the points' images; the gauge of section 5.2, first frame's depth =
#: 1, for the cameras' motion) the solution counts as collapsed: ``RESULTS.collapsed``.
COLLAPSE_TOL = 1e-9
#: Cameras whose rotations and translations (gauge units) all differ from the first frame's by less than this
#: do not move.
STATIC_TOL = 1e-7


def _spread_or_static(px, py, obs, n_frame, R, T):
    """The collapse test on the images ``px, py`` of the observed entries (see :func:`_collapsed`)."""
    del n_frame
    spread = jnp.sqrt(jnp.sum(jnp.where(obs, px * px + py * py, 0.0)) / jnp.maximum(jnp.sum(obs), 1))
    motion = jnp.max(jnp.sqrt(jnp.sum((R - R[:1]) ** 2, axis=(1, 2)) + jnp.sum((T - T[:1]) ** 2, axis=1)))
    return (spread <= COLLAPSE_TOL) | ((R.shape[0] > 1) & (motion <= STATIC_TOL))


class GridObservations(eqx.Module):
    """The observations on ``(F, P)`` grids: ``u``, ``v`` and the weights ``w`` (0 where missing)."""

    u: jax.Array
    v: jax.Array
    w: jax.Array

    def problem(self, R0, scale, loss) -> GridProblem:
        """The grid system's ``args``."""
        return GridProblem(u=self.u, v=self.v, w=self.w, R0=R0, scale=scale, loss=loss)

    def errors(self, R, T, S):
        """Weighted reprojection errors ``(eu, ev)`` (0 where missing) and the at-or-behind flags."""
        return pb.raw_errors(R, T, S, self.problem(R, jnp.asarray(1.0, R.dtype), "squared"))

    def observed(self):
        """Which entries enter the cost."""
        return self.w > 0

    def counts(self):
        """Observations per frame ``(F,)`` and per point ``(P,)``."""
        return pb.observation_counts(self.w)

    def collapsed(self, R, T, S):
        """True when the points' images collapse onto one point in every frame, or no camera moves.

        Images, not the points themselves: all points on one ray is as degenerate as all points at one
        place. Written component-wise on ``(F, P)`` arrays and reduced in two passes (frame centres, then
        deviations from them).
        """
        X, Y, Z = pb.camera_coords(R, T, S)
        Zs = jnp.where(jnp.abs(Z) > 0, Z, 1.0)
        obs = self.observed()
        px = jnp.where(obs, X / Zs, 0.0)
        py = jnp.where(obs, Y / Zs, 0.0)
        n = jnp.maximum(jnp.sum(obs, axis=1), 1)
        cx, cy = jnp.sum(px, axis=1) / n, jnp.sum(py, axis=1) / n
        return _spread_or_static(px - cx[:, None], py - cy[:, None], obs, n, R, T)


def _in_front(X, Y, Z, k):
    """``(X / Z, Y / Z)``, infinite unless ``Z > 0``: a point at or behind its camera costs ``inf``.

    The grid problem's rule (``half_cost``); the list system's ``behind="keep"`` handles ``Z = 0``, this the
    sign.
    """
    del k
    front = Z > 0
    Zs = jnp.where(front, Z, 1.0)
    inf = jnp.asarray(jnp.inf, X.dtype)
    return jnp.where(front, X / Zs, inf), jnp.where(front, Y / Zs, inf)


class ListObservations(eqx.Module):
    """The ``N`` observed entries: ``(N, 2)`` coordinates, their frame and point, the index layout."""

    obs: jax.Array
    cam: jax.Array
    pt: jax.Array
    lay: Layout

    def _coords(self, R, T, S):
        Rc, s, t = R[self.cam], S[self.pt], T[self.cam]
        return [
            Rc[:, k, 0] * s[:, 0] + Rc[:, k, 1] * s[:, 1] + Rc[:, k, 2] * s[:, 2] + t[:, k] for k in range(3)
        ]

    def errors(self, R, T, S):
        """Reprojection errors ``(eu, ev)`` ``(N,)`` and the at-or-behind flags."""
        X, Y, Z = self._coords(R, T, S)
        valid = Z > 0
        Zs = jnp.where(valid, Z, 1.0)
        return X / Zs - self.obs[:, 0], Y / Zs - self.obs[:, 1], ~valid

    def observed(self):
        """Every listed entry enters the cost."""
        return jnp.ones(self.cam.shape, bool)

    def counts(self):
        """Observations per frame and per point (entries with none are ignored)."""
        ones = jnp.ones_like(self.cam)
        F, P = self.lay.num_cameras, self.lay.num_points
        return jax.ops.segment_sum(ones, self.cam, F), jax.ops.segment_sum(ones, self.pt, P)

    def collapsed(self, R, T, S):
        """:meth:`GridObservations.collapsed` over the observation list."""
        X, Y, Z = self._coords(R, T, S)
        Zs = jnp.where(jnp.abs(Z) > 0, Z, 1.0)
        proj = jnp.stack([X / Zs, Y / Zs], axis=-1)
        F = R.shape[0]
        n = jnp.maximum(jax.ops.segment_sum(jnp.ones_like(Z), self.cam, F), 1.0)
        dev = proj - (jax.ops.segment_sum(proj, self.cam, F) / n[:, None])[self.cam]
        return _spread_or_static(dev[:, 0], dev[:, 1], self.observed(), n, R, T)


def orthonormalize(R):
    """The rotation with rows (i, j, i x j), (i, j) the orthonormal pair nearest R's first two rows."""
    i, j = nearest_orthonormal_pair(R[0], R[1])
    return jnp.stack([i, j, jnp.cross(i, j)])


def reconstruction_from(R, T, S, singular_values, Q, result, stats) -> Reconstruction:
    """The :class:`Reconstruction` of cameras ``(R, T)`` and points ``S`` (eqs. 20, 21 for ``M``, ``T``)."""
    positions = -jnp.einsum("fji,fj->fi", R, T)
    z = T[:, 2]
    zs = jnp.where(z != 0, z, 1.0)
    x = T[:, 0] / zs
    y = T[:, 1] / zs
    m = (R[:, 0] - x[:, None] * R[:, 2]) / zs[:, None]  # eq. (21)
    n = (R[:, 1] - y[:, None] * R[:, 2]) / zs[:, None]
    return Reconstruction(
        rotations=R,
        positions=positions,
        points=S,
        depths=z,
        M=jnp.concatenate([m, n], axis=0),
        T=jnp.concatenate([x, y], axis=0),
        singular_values=singular_values,
        Q=Q,
        result=result,
        model="perspective",
        mirror=None,
        stats=stats,
    )


def _alternating(prob: GridProblem, y0, *, max_steps, options, adjoint) -> Solution:
    """The paper's alternating method (section 5.2) through optimistix, as an engine :class:`Solution`."""
    solver = AlternatingLevenbergMarquardt(rtol=float(options.rtol), atol=float(options.atol))
    sol = run_optimistix(pb.residuals, solver, y0, prob, max_steps, adjoint)
    omega, T, S = sol.value
    R = pb.rotate(omega, prob.R0)
    return solution_from(sol, (R, T, S), pb.half_cost(R, T, S, prob))


def _solve(data, system, R0, T0, S0, scale, *, method, loss, max_steps, options, adjoint):
    dtype = S0.dtype
    opts = dict(max_steps=max_steps, options=options, adjoint=adjoint)
    if isinstance(data, ListObservations):
        F = R0.shape[0]
        spec = Spec(
            project=_in_front,
            num_intrinsics=0,
            free=(),
            shared=True,
            loss=loss,
            behind="keep",
            jacobian_dtype=system.jacobian_dtype,
        )
        empty = jnp.zeros((0,), dtype)
        sol = solve_list(
            system.list_system,
            data.obs[data.lay.order],
            (R0, T0, jnp.zeros((F, 0), dtype), empty, S0),
            empty,
            data.lay,
            spec,
            scale,
            **opts,
        )
        return eqx.tree_at(lambda s: s.x, sol, (sol.x[0], sol.x[1], sol.x[4]))
    prob = data.problem(R0, jnp.asarray(1.0, dtype) if scale is None else scale, loss)
    y0 = (jnp.zeros((R0.shape[0], 3), dtype), T0, S0)
    if method == "alternating":
        return _alternating(prob, y0, **opts)
    return least_squares(system.grid_system, y0, prob, **opts)


class Systems(eqx.Module):
    """The engine's backends as configured by ``refine``'s options (static)."""

    grid_system: GridSystem
    list_system: ListSystem
    jacobian_dtype: str | None = eqx.field(static=True, default=None)


@filter_jit_quick_when_small
def refine_start(
    data,
    R_init,
    t_init,
    S_init,
    sv,
    Q,
    loss_scale,
    init_result,
    force,
    *,
    systems: Systems,
    method,
    loss,
    max_steps,
    options,
    adjoint,
) -> Reconstruction:
    """One start: solve, result codes, gauge, ``Reconstruction`` (see ``refine``'s Returns).

    ``data``: a :class:`GridObservations` or a :class:`ListObservations`.
    """
    dtype = S_init.dtype
    init_finite = (
        jnp.all(jnp.isfinite(R_init)) & jnp.all(jnp.isfinite(t_init)) & jnp.all(jnp.isfinite(S_init))
    )
    R0 = jax.vmap(orthonormalize)(jnp.where(init_finite, R_init, jnp.eye(3, dtype=dtype)[None]))
    R0 = jnp.where(init_finite, R0, R_init)
    T0 = -jnp.einsum("fij,fj->fi", R0, t_init)
    observed = data.observed()
    n_obs = jnp.sum(observed)
    eu0, ev0, behind0 = data.errors(R0, T0, S_init)
    if loss != "squared":
        # the default: 2.5 sigma, sigma = median |e| / 1.1774 at the start, over the observed entries
        norms = jnp.where(observed, jnp.sqrt(eu0 * eu0 + ev0 * ev0), jnp.nan)
        loss_scale = default_loss_scale(norms) if loss_scale is None else jnp.asarray(loss_scale, dtype)
    sol = _solve(
        data,
        systems,
        R0,
        T0,
        S_init,
        loss_scale,
        method=method,
        loss=loss,
        max_steps=max_steps,
        options=options,
        adjoint=adjoint,
    )
    R, T, S = sol.x
    eu, ev, behind = data.errors(R, T, S)
    denominator = 2.0 * jnp.maximum(n_obs, 1)
    n_frame, n_point = data.counts()
    # Points / frames with no observation at all are ignored (e.g. features dropped by reject_outliers).
    insufficient = jnp.any((n_frame > 0) & (n_frame < 3)) | jnp.any((n_point > 0) & (n_point < 2))
    any_behind0 = jnp.any(behind0)
    result = RESULTS.where(insufficient, RESULTS.insufficient_data, sol.result)
    result = RESULTS.where(any_behind0 | jnp.any(behind), RESULTS.behind_camera, result)
    # a non-finite start cost without a point behind a camera: a NaN among the observations
    engine_nonfinite = (sol.result == RESULTS.nonfinite) | (~jnp.isfinite(sol.initial_cost) & ~any_behind0)
    result = RESULTS.where(~init_finite | engine_nonfinite, RESULTS.nonfinite, result)
    grid = isinstance(data, GridObservations)
    stats = SolverStats(
        initial_cost=sol.initial_cost,
        final_cost=sol.final_cost,
        initial_rms=jnp.sqrt(jnp.sum(eu0 * eu0 + ev0 * ev0) / denominator),
        rms=jnp.sqrt(jnp.sum(eu * eu + ev * ev) / denominator),
        num_steps=sol.num_steps,
        num_accepted=sol.num_accepted,
        num_rejected=sol.num_rejected,
        cg_iterations=sol.cg_iterations,
        num_observations=n_obs,
        num_behind_initial=jnp.sum(behind0),
        num_behind=jnp.sum(behind),
        result=result,
        init_result=init_result,
        method=method,
        linear_solver=(
            "none"
            if method != "joint"
            else (systems.grid_system if grid else systems.list_system).linear_solver
        ),
        layout="dense" if grid else "sparse",
    )
    R, T, S = _gauge.canonical_gauge(R, T, S)
    usable = (result == RESULTS.successful) | (result == RESULTS.not_converged)
    result = RESULTS.where(usable & data.collapsed(R, T, S), RESULTS.collapsed, result)
    if not force:
        result = RESULTS.where(is_hard_failure(init_result), RESULTS.bad_init, result)
    stats = eqx.tree_at(lambda s: s.result, stats, result)
    return reconstruction_from(R, T, S, sv, Q, result, stats)


def pick(main: Reconstruction, other: Reconstruction) -> Reconstruction:
    """The better-explaining of the refined pair, the other on ``.mirror``.

    Decided on the host when the pair is concrete (two scalars: no program is compiled for the choice),
    else inside the caller's trace (:func:`_pick_traced`).
    """
    if not all(is_concrete(x) for x in jax.tree.leaves((main, other))):
        return _pick_traced(main, other)
    best, second = (main, other) if _host_score(main) <= _host_score(other) else (other, main)
    return eqx.tree_at(lambda r: r.mirror, best, second, is_leaf=lambda x: x is None)


def _host_score(rec) -> float:
    """The final cost of a concrete refined start, ``inf`` when it failed or is not finite."""
    failed = int(np.asarray(rec.result._value)) != int(RESULTS.successful._value)
    cost = float(np.asarray(rec.stats.final_cost))
    return np.inf if failed or not np.isfinite(cost) else cost


@filter_jit_quick_when_small
def _pick_traced(main: Reconstruction, other: Reconstruction) -> Reconstruction:
    """:func:`pick` as array operations (for traced pairs)."""

    def score(rec):
        failed = rec.result != RESULTS.successful
        return jnp.where(failed | ~jnp.isfinite(rec.stats.final_cost), jnp.inf, rec.stats.final_cost)

    pick_main = score(main) <= score(other)
    best = jax.tree.map(lambda a, b: jnp.where(pick_main, a, b), main, other)
    second = jax.tree.map(lambda a, b: jnp.where(pick_main, b, a), main, other)
    return eqx.tree_at(lambda r: r.mirror, best, second, is_leaf=lambda x: x is None)
