"""The bundle-adjustment problem over observation lists, and its constructors."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._checks import is_concrete
from ..intrinsics import get_model
from ..reconstruction import Reconstruction
from ..solve._options import Behind
from ..tracks import Tracks

__all__ = [
    "BundleProblem",
    "problem_from_tracks",
    "problem_from_reconstruction",
    "reprojection_errors",
    "cost",
    "count_behind",
]


class BundleProblem(eqx.Module):
    """A bundle-adjustment problem: cameras, intrinsics, points and a list of observations.

    Conventions are the package's (``sfm_jax.camera``): the rows of ``rotations[c]`` are camera ``c``'s axes
    in world coordinates, ``+z`` is the viewing direction and the camera coordinates of a world point ``s``
    are ``X_c = R_c s + T_c`` with ``T_c = translations[c] = -R_c t_c`` (``t_c`` the camera centre,
    :attr:`positions`). The pixel of observation ``i`` is
    ``intrinsics.MODELS[camera_model].project(X_c, intrinsics)`` with ``X_c`` the camera coordinates of
    point ``point_index[i]`` in camera ``camera_index[i]``.
    """

    observations: jax.Array
    """``(N, 2)`` observed image coordinates (pixels; normalized units for ``"normalized"``)."""
    camera_index: jax.Array
    """``(N,)`` int: the camera of each observation, in ``[0, C)``."""
    point_index: jax.Array
    """``(N,)`` int: the point of each observation, in ``[0, P)``."""
    rotations: jax.Array
    """``(C, 3, 3)`` camera rotations (rows are the camera axes)."""
    translations: jax.Array
    """``(C, 3)`` ``T_c = -R_c t_c``: the world origin in camera coordinates."""
    intrinsics: jax.Array
    """``(C, K)`` per camera, or ``(K,)`` shared by all cameras; K and order from the camera model."""
    points: jax.Array
    """``(P, 3)`` world points."""
    camera_model: str = eqx.field(static=True, default="normalized")
    """The camera model's name (a key of ``sfm_jax.intrinsics.MODELS``)."""

    @property
    def num_cameras(self) -> int:
        """C."""
        return int(self.rotations.shape[0])

    @property
    def num_points(self) -> int:
        """P."""
        return int(self.points.shape[0])

    @property
    def num_observations(self) -> int:
        """N."""
        return int(self.observations.shape[0])

    @property
    def shared_intrinsics(self) -> bool:
        """Whether one set of intrinsics is shared by all cameras (``intrinsics`` is 1-D)."""
        return self.intrinsics.ndim == 1

    @property
    def positions(self) -> jax.Array:
        """``(C, 3)`` camera centres ``t_c = -R_c^T T_c``."""
        return -jnp.einsum("cji,cj->ci", self.rotations, self.translations)

    def per_camera_intrinsics(self) -> jax.Array:
        """``(C, K)`` intrinsics, broadcasting shared ones."""
        if self.intrinsics.ndim == 1:
            return jnp.broadcast_to(self.intrinsics, (self.num_cameras, self.intrinsics.shape[0]))
        return self.intrinsics


def check_problem(problem, fn: str = "bundle_adjust") -> BundleProblem:
    """Static validation of shapes, index ranges (when concrete) and the camera model."""
    if not isinstance(problem, BundleProblem):
        raise ValueError(f"`{fn}(problem=...)` must be a BundleProblem; got {type(problem).__name__}")
    model = get_model(problem.camera_model, f"{fn}(problem.camera_model=...)")
    N = problem.observations.shape[0] if problem.observations.ndim == 2 else -1
    C = problem.rotations.shape[0]
    P = problem.points.shape[0]
    K = len(model.names)
    checks = {
        "observations": (problem.observations.shape, (N, 2)),
        "camera_index": (problem.camera_index.shape, (N,)),
        "point_index": (problem.point_index.shape, (N,)),
        "rotations": (problem.rotations.shape, (C, 3, 3)),
        "translations": (problem.translations.shape, (C, 3)),
        "points": (problem.points.shape, (P, 3)),
    }
    for name, (got, want) in checks.items():
        if tuple(got) != want or N < 1:
            raise ValueError(f"`{fn}(problem.{name}=...)` must have shape {want}; got {tuple(got)}")
    if tuple(problem.intrinsics.shape) not in ((C, K), (K,)):
        raise ValueError(
            f"`{fn}(problem.intrinsics=...)` must have shape ({C}, {K}) or ({K},) for camera_model="
            f"{problem.camera_model!r} {model.names}; got {tuple(problem.intrinsics.shape)}"
        )
    for name in ("camera_index", "point_index"):
        idx = getattr(problem, name)
        if not jnp.issubdtype(idx.dtype, jnp.integer):
            raise ValueError(f"`{fn}(problem.{name}=...)` must be integers; got dtype {idx.dtype}")
        if is_concrete(idx):
            a = np.asarray(idx)
            hi = C if name == "camera_index" else P
            bad = (a < 0) | (a >= hi)
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(
                    f"`{fn}(problem.{name}=...)` must lie in [0, {hi}); got {int(bad.sum())} out of range, "
                    f"the first at observation {i}: {int(a[i])}"
                )
    return problem


def _camera_coords(R, T, S, cam, pt):
    """``(X, Y, Z)`` each ``(N,)`` for the observations ``(cam, pt)``, written component-wise."""
    Rc = R[cam]
    s = S[pt]
    t = T[cam]
    return [Rc[:, k, 0] * s[:, 0] + Rc[:, k, 1] * s[:, 1] + Rc[:, k, 2] * s[:, 2] + t[:, k] for k in range(3)]


def reprojection_errors(problem: BundleProblem) -> tuple[Float[Array, "N 2"], Bool[Array, " N"]]:
    """``(N, 2)`` predicted minus observed image coordinates, and ``(N,)`` bool: point behind its camera.

    Computed directly from the problem's arrays (no linearisation); the projection uses ``X/Z`` whatever
    the sign of ``Z`` (BAL's formula), ``Z = 0`` gives ``inf``.
    """
    m = get_model(problem.camera_model)
    X, Y, Z = _camera_coords(
        problem.rotations, problem.translations, problem.points, problem.camera_index, problem.point_index
    )
    K = problem.per_camera_intrinsics()[problem.camera_index]
    k = tuple(K[:, j] for j in range(len(m.names)))
    u, v = m.project(X, Y, Z, k)
    e = jnp.stack([u, v], axis=-1) - problem.observations
    return e, Z <= 0


def cost(problem: BundleProblem, behind: Behind = "drop") -> Float[Array, ""]:
    """``0.5 * sum |e_i|^2`` in (pixel) units squared: BAL's and Ceres' cost.

    ``behind="drop"`` leaves out observations with ``Z <= 0`` (COLMAP / Ceres), ``"keep"`` includes them.
    """
    e, b = reprojection_errors(problem)
    if behind == "drop":
        e = jnp.where(b[:, None], 0.0, e)
    return 0.5 * jnp.sum(e * e)


def count_behind(problem: BundleProblem) -> int:
    """Number of observations whose point is at or behind its camera (``Z <= 0``)."""
    return int(jnp.sum(reprojection_errors(problem)[1]))


def problem_from_tracks(
    tracks: Tracks,
    rotations: Float[ArrayLike, "F 3 3"],
    positions: Float[ArrayLike, "F 3"],
    points: Float[ArrayLike, "P 3"],
    *,
    camera_model: str = "pinhole",
    intrinsics: Float[ArrayLike, " K"] | Float[ArrayLike, "F K"] | None = None,
) -> BundleProblem:
    """A :class:`BundleProblem` from ``sj.io.Tracks`` (pixels) and initial cameras and points.

    Args:
        tracks: ``sfm_jax.io.Tracks``: its observed entries become the observation list (frame-major).
        rotations: ``(F, 3, 3)`` initial rotations.
        positions: ``(F, 3)`` initial camera centres ``t_f``.
        points: ``(P, 3)`` initial points.
        camera_model: the camera model (``"normalized"`` uses ``tracks.normalized()`` as observations).
        intrinsics: initial intrinsics ``(K,)`` (shared) or ``(F, K)``; default from the tracks' focal
            length and principal point where the model has them, else the model's defaults.
    """
    m = get_model(camera_model, "problem_from_tracks(camera_model=...)")
    mask = np.asarray(tracks.mask, bool)
    f_idx, p_idx = np.nonzero(mask)
    if camera_model == "normalized":
        obs = np.asarray(tracks.normalized(fill=0.0))[f_idx, p_idx]
    else:
        obs = np.asarray(tracks.pixels)[f_idx, p_idx]
    if intrinsics is None:
        vals = dict(zip(m.names, m.default, strict=True))
        if tracks.focal is not None:
            for name in ("f", "fx"):
                vals[name] = float(tracks.focal)
            if "fy" in vals:
                vals["fy"] = float(tracks.focal) * float(tracks.aspect)
        if "cx" in vals:
            vals["cx"], vals["cy"] = (float(c) for c in tracks.principal_point)
        intrinsics = np.array([vals[n] for n in m.names], float)
    return make_problem(obs, f_idx, p_idx, rotations, positions, points, intrinsics, camera_model)


def problem_from_reconstruction(
    recon: Reconstruction,
    tracks: Tracks,
    *,
    camera_model: str = "pinhole",
    intrinsics: Float[ArrayLike, " K"] | Float[ArrayLike, "F K"] | None = None,
) -> BundleProblem:
    """A :class:`BundleProblem` from a ``Reconstruction`` (cameras and points) and ``sj.io.Tracks``."""
    return problem_from_tracks(
        tracks,
        recon.rotations,
        recon.positions,
        recon.points,
        camera_model=camera_model,
        intrinsics=intrinsics,
    )


def make_problem(
    observations: Float[ArrayLike, "N 2"],
    camera_index: Int[ArrayLike, " N"],
    point_index: Int[ArrayLike, " N"],
    rotations: Float[ArrayLike, "C 3 3"],
    positions: Float[ArrayLike, "C 3"],
    points: Float[ArrayLike, "P 3"],
    intrinsics: Float[ArrayLike, " K"] | Float[ArrayLike, "C K"],
    camera_model: str,
) -> BundleProblem:
    """A :class:`BundleProblem` from arrays, cameras given by their centres ``positions`` (``t_f``)."""
    R = jnp.asarray(rotations, float)
    T = -jnp.einsum("cij,cj->ci", R, jnp.asarray(positions, float))
    return BundleProblem(
        observations=jnp.asarray(observations, float),
        camera_index=jnp.asarray(camera_index, jnp.int32),
        point_index=jnp.asarray(point_index, jnp.int32),
        rotations=R,
        translations=T,
        intrinsics=jnp.asarray(intrinsics, float),
        points=jnp.asarray(points, float),
        camera_model=camera_model,
    )
