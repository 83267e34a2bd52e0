"""Synthetic scenes: the sequences of Poelman & Kanade 1997 section 6.1, and random test scenes.

:func:`poelman_kanade_scene` builds the paper's benchmark sequence exactly as section 6.1 describes it
(an object of unit size with about 60 points, 60 frames rotating through 30 degrees each of roll, pitch
and yaw, depth of the object's front in the first frame given in object sizes, translation across the
field of view by one object size horizontally and vertically and away from the camera by half its initial
distance, perspective projection with the largest focal length that keeps every point inside a 512 x 512
image, Gaussian image noise in pixels). :func:`random_scene` draws generic scenes under any projection
model for tests.

Both return a :class:`Scene` and are pure functions of a PRNG key: ``jax.jit`` and ``jax.vmap`` over keys
work (shape options such as ``object``, ``num_frames`` and ``num_points`` are static Python values; the
depth and the noise level may be traced).

Conventions are the package's (see :mod:`sfm_jax.camera`): rotations ``(F, 3, 3)`` with rows i_f, j_f,
k_f, positions ``(F, 3)`` the focal points t_f, camera coordinates ``X_c = R_f (s - t_f)``, points
``(P, 3)`` with their centroid at the world origin, tracks ``(F, P, 2)`` in normalized image units.
"""

from __future__ import annotations

import functools
from typing import Literal, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, DTypeLike, Float, PRNGKeyArray, ScalarLike

from ._checks import MODELS_ALL, Model, check_option
from .camera import project
from .rotations import rotation_from_axis_angle, rotation_from_euler

__all__ = ["Scene", "OBJECTS", "object_points", "poelman_kanade_scene", "random_scene"]

ObjectName = Literal["cube", "cloud", "sphere"]
"""The three unit-size objects of section 6.1."""
OBJECTS: tuple[ObjectName, ...] = get_args(ObjectName)
"""The three object shapes of :func:`poelman_kanade_scene` (the paper tested three, unnamed):

* ``"cube"``: points drawn uniformly on the surface of a unit cube (side 1);
* ``"cloud"``: points drawn uniformly inside a unit cube (a random 3-D cloud);
* ``"sphere"``: points drawn uniformly on a sphere of unit diameter (a shell).

All are drawn from the scene's key (a fresh object per key), then translated so that their centroid is
exactly at the world origin."""

IMAGE_SIZE_PX = 512.0
"""Side of the square image of section 6.1, in pixels (principal point at its centre)."""


class Scene(eqx.Module):
    """A synthetic image sequence with its ground truth, in the package conventions.

    Every field is an array (batched under ``jax.vmap`` over keys) except :attr:`model`, which is static.
    """

    tracks: jax.Array
    """``(F, P, 2)`` observed image coordinates in normalized units (unit focal length, principal point
    at 0), including the noise."""
    tracks_clean: jax.Array
    """``(F, P, 2)`` the same projections without noise."""
    rotations: jax.Array
    """``(F, 3, 3)`` true camera rotations; rows are i_f, j_f, k_f in world coordinates."""
    positions: jax.Array
    """``(F, 3)`` true focal points t_f in world coordinates."""
    points: jax.Array
    """``(P, 3)`` true world points s_p; their centroid is the world origin."""
    focal_px: jax.Array
    """Scalar focal length in pixels that converts the normalized tracks to pixels (for
    :func:`poelman_kanade_scene`, the largest that keeps all points inside the 512 x 512 image)."""
    noise: jax.Array
    """Scalar standard deviation of the Gaussian image noise in normalized units (``noise_px /
    focal_px``)."""
    depth: jax.Array
    """Scalar depth parameter of the scene: for :func:`poelman_kanade_scene` the distance from the focal
    point to the object's front (nearest point) in the first frame, in object sizes; for
    :func:`random_scene` the depth of the centroid in the first frame."""
    model: Model = eqx.field(static=True, default="perspective")
    """The projection model that produced :attr:`tracks` (``"perspective"`` for the paper's scenes)."""


def object_points(
    key: PRNGKeyArray, object: ObjectName = "cube", num_points: int = 60, dtype: DTypeLike | None = None
) -> Float[Array, "P 3"]:
    """Draw one of the three unit-size objects of section 6.1 (see :data:`OBJECTS`).

    Args:
        key: PRNG key.
        object: ``"cube"`` (surface of a unit cube), ``"cloud"`` (inside a unit cube) or ``"sphere"``
            (surface of a sphere of unit diameter).
        num_points: number of points P (static).
        dtype: floating dtype (default: JAX's default float, float64 under x64).

    Returns:
        ``(P, 3)`` points with their centroid at the origin.
    """
    check_option("object_points", "object", object, OBJECTS)
    if not isinstance(num_points, int) or num_points < 4:
        raise ValueError(f"`object_points(num_points=...)` must be an int >= 4; got {num_points!r}")
    dtype = jnp.result_type(float) if dtype is None else dtype
    k1, k2 = jax.random.split(key)
    if object == "cloud":
        pts = jax.random.uniform(k1, (num_points, 3), dtype, -0.5, 0.5)
    elif object == "cube":
        uv = jax.random.uniform(k1, (num_points, 2), dtype, -0.5, 0.5)
        face = jax.random.randint(k2, (num_points,), 0, 6)
        axis = face // 2
        side = jnp.where(face % 2 == 0, -0.5, 0.5).astype(dtype)
        # Coordinate `axis` is +-0.5; the other two take uv[:, 0] and uv[:, 1] in increasing order.
        out = []
        for a in range(3):
            slot = jnp.clip(jnp.where(axis < a, a - 1, a), 0, 1)
            free_val = jnp.take_along_axis(uv, slot[:, None], axis=1)[:, 0]
            out.append(jnp.where(axis == a, side, free_val))
        pts = jnp.stack(out, axis=-1)
    else:  # sphere
        g = jax.random.normal(k1, (num_points, 3), dtype)
        pts = 0.5 * g / jnp.linalg.norm(g, axis=-1, keepdims=True)
    return pts - jnp.mean(pts, axis=0, keepdims=True)


def poelman_kanade_scene(
    key: PRNGKeyArray,
    depth: ScalarLike,
    noise_px: ScalarLike = 2.0,
    num_frames: int = 60,
    num_points: int = 60,
    object: ObjectName = "cube",
) -> Scene:
    """The synthetic sequence of Poelman & Kanade 1997 section 6.1.

    * The object: ``num_points`` points of a unit-size shape (:data:`OBJECTS`), drawn from ``key``,
      centroid at the world origin.
    * The motion: over ``num_frames`` frames the object's orientation relative to the camera turns
      linearly through 30 degrees each of roll, pitch and yaw (the eq. 44 angles alpha, beta, gamma go
      from 0 to 30 degrees; the first camera has ``rotations[0] = I``). Its centroid moves, in camera
      coordinates, linearly from ``(-1/2, -1/2, z_1)`` to ``(1/2, 1/2, z_1 + depth/2)``: one object size
      across the field of view horizontally and vertically, and away from the camera by half of the
      initial distance (front depth 3 in the first frame -> 4.5 in the last, as in the paper's example).
      ``z_1`` is chosen so that the nearest point (the object's front) is at depth ``depth`` in the
      first frame.
    * The images: perspective projection (eq. 40) with the largest focal length that keeps every point
      inside a 512 x 512 image (principal point at its centre) throughout the sequence, plus Gaussian
      noise of ``noise_px`` pixels; the tracks are returned in normalized units (divided by that focal
      length).

    Args:
        key: PRNG key; it draws the object and the noise.
        depth: depth of the object's front in the first frame, in object sizes (the paper used 3 to 60);
            may be traced.
        noise_px: standard deviation of the image noise in pixels (2 in the paper); may be traced.
        num_frames: F (static, 60 in the paper).
        num_points: P (static, about 60 in the paper).
        object: one of :data:`OBJECTS` (static).

    Returns:
        A :class:`Scene` with ``model="perspective"``.
    """
    check_option("poelman_kanade_scene", "object", object, OBJECTS)
    if not isinstance(num_frames, int) or num_frames < 2:
        raise ValueError(f"`poelman_kanade_scene(num_frames=...)` must be an int >= 2; got {num_frames!r}")
    if not isinstance(num_points, int) or num_points < 4:
        raise ValueError(f"`poelman_kanade_scene(num_points=...)` must be an int >= 4; got {num_points!r}")
    return _poelman_kanade_scene(key, depth, noise_px, num_frames, num_points, object)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _poelman_kanade_scene(key, depth, noise_px, num_frames, num_points, object):
    dtype = jnp.result_type(float)
    k_obj, k_noise = jax.random.split(key)
    points = object_points(k_obj, object, num_points, dtype)
    depth = jnp.asarray(depth, dtype)
    tau = jnp.linspace(0.0, 1.0, num_frames, dtype=dtype)
    angle = jnp.deg2rad(jnp.asarray(30.0, dtype)) * tau
    rotations = jax.vmap(rotation_from_euler)(angle, angle, angle)  # rows i_f, j_f, k_f; R_1 = I
    # Front (nearest point) depth in frame 1 = depth: the centroid is at depth + (c_z - min z) = depth -
    # min_p (k_1 . s_p) since the centroid is the origin and R_1 = I.
    z1 = depth - jnp.min(points @ rotations[0, 2])
    centre_cam = jnp.stack([tau - 0.5, tau - 0.5, z1 + 0.5 * depth * tau], axis=-1)  # (F, 3)
    # R_f (0 - t_f) = centre_cam  =>  t_f = -R_f^T centre_cam
    positions = -jnp.einsum("fij,fi->fj", rotations, centre_cam)
    clean = project(points, rotations, positions, "perspective")
    focal_px = (IMAGE_SIZE_PX / 2.0) / jnp.max(jnp.abs(clean))
    noise = jnp.asarray(noise_px, dtype) / focal_px
    tracks = clean + noise * jax.random.normal(k_noise, clean.shape, dtype)
    return Scene(
        tracks=tracks,
        tracks_clean=clean,
        rotations=rotations,
        positions=positions,
        points=points,
        focal_px=focal_px,
        noise=noise,
        depth=depth,
        model="perspective",
    )


def random_scene(
    key: PRNGKeyArray,
    model: Model = "perspective",
    num_frames: int = 8,
    num_points: int = 12,
    depth: ScalarLike = 5.0,
    noise: ScalarLike = 0.0,
    rotation_scale: ScalarLike = 0.5,
    offset_scale: ScalarLike = 0.3,
    depth_spread: ScalarLike = 0.5,
    planar: bool = False,
) -> Scene:
    """A generic random scene for tests, projected under any of the four camera models.

    Points are uniform in a unit cube (or, with ``planar=True``, in the unit square of the plane z = 0),
    centroid at the origin. Each camera has a random rotation ``exp([w_f]_x)`` with w_f ~ N(0,
    rotation_scale^2 I) (``rotation_scale=0`` gives no rotation at all, a degenerate sequence), and
    the centroid in camera coordinates at ``(x_f, y_f, z_f)`` with ``x_f, y_f ~ U(-1, 1) offset_scale
    depth`` and ``z_f = depth (1 + U(0, depth_spread))`` (the first frame at exactly ``depth``).

    Args:
        key: PRNG key.
        model: projection model used to make the tracks (any of ``sfm_jax.project``'s).
        num_frames: F (static).
        num_points: P (static).
        depth: depth of the centroid in the first frame (may be traced).
        noise: standard deviation of additive Gaussian noise in normalized units (may be traced).
        rotation_scale: scale of the random rotation vectors, radians (may be traced).
        offset_scale: lateral offset of the centroid relative to the depth (may be traced).
        depth_spread: relative spread of the depths (may be traced).
        planar: put every point on a plane (static).

    Returns:
        A :class:`Scene` with ``focal_px = 1`` and ``model=model``.
    """
    check_option("random_scene", "model", model, MODELS_ALL)
    return _random_scene(
        key, model, num_frames, num_points, depth, noise, rotation_scale, offset_scale, depth_spread, planar
    )


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 9))
def _random_scene(
    key, model, num_frames, num_points, depth, noise, rotation_scale, offset_scale, depth_spread, planar
):
    dtype = jnp.result_type(float)
    kp, kr, kx, kz, kn = jax.random.split(key, 5)
    points = jax.random.uniform(kp, (num_points, 3), dtype, -0.5, 0.5)
    if planar:
        points = points.at[:, 2].set(0.0)
    points = points - jnp.mean(points, axis=0, keepdims=True)
    w = jnp.asarray(rotation_scale, dtype) * jax.random.normal(kr, (num_frames, 3), dtype)
    rotations = jax.vmap(rotation_from_axis_angle)(w)
    depth = jnp.asarray(depth, dtype)
    xy = jnp.asarray(offset_scale, dtype) * depth * jax.random.uniform(kx, (num_frames, 2), dtype, -1.0, 1.0)
    zs = depth * (1.0 + jnp.asarray(depth_spread, dtype) * jax.random.uniform(kz, (num_frames,), dtype))
    zs = zs.at[0].set(depth)
    centre_cam = jnp.concatenate([xy, zs[:, None]], axis=-1)
    positions = -jnp.einsum("fij,fi->fj", rotations, centre_cam)
    clean = project(points, rotations, positions, model)
    noise = jnp.asarray(noise, dtype)
    tracks = clean + noise * jax.random.normal(kn, clean.shape, dtype)
    return Scene(
        tracks=tracks,
        tracks_clean=clean,
        rotations=rotations,
        positions=positions,
        points=points,
        focal_px=jnp.ones((), dtype),
        noise=noise,
        depth=depth,
        model=model,
    )
