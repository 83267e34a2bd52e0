"""Projection models, pixel normalization and the measurement matrix (Poelman & Kanade 1997).

Conventions used throughout sfm_jax:

* **Tracks** are an array ``(F, P, 2)`` of image coordinates ``(u, v)`` in *normalized* units: unit
  focal length, principal point at the origin, unit aspect ratio. :func:`normalize_tracks` converts
  pixels (eq. 15's ``l``, ``a``, ``o_x``, ``o_y``).
* **Cameras**: ``rotations`` ``(F, 3, 3)`` whose rows are i_f, j_f, k_f, the camera axes in world
  coordinates; ``positions`` ``(F, 3)``, the focal point t_f in world coordinates. Camera coordinates of
  a world point s are ``X_c = R_f (s - t_f)``.
* **Points** ``(P, 3)`` in world coordinates; the reconstructions put the world origin at their centroid.
* **Measurement matrix** W ``(2F, P)`` in the paper's layout (eq. 5): the u rows of all frames, then the v
  rows.
"""

from __future__ import annotations

from typing import overload

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, ScalarLike

from ._checks import MODELS_ALL, Model, check_option
from ._numeric import array_module

__all__ = [
    "project",
    "normalize_tracks",
    "denormalize_tracks",
    "measurement_matrix",
    "tracks_from_measurement_matrix",
]


def _dot3(d, r):
    """``d @ r`` for ``d`` ``(P, 3)`` and ``r`` ``(3,)``, written out: a K = 3 dot is slow on XLA:CPU."""
    return d[:, 0] * r[0] + d[:, 1] * r[1] + d[:, 2] * r[2]


def _project_one(points, R, t, c, model: Model):
    d = points - t[None, :]  # (P, 3): s_p - t_f
    x = _dot3(d, R[0])
    y = _dot3(d, R[1])
    if model == "orthographic":  # eq. (1)
        return jnp.stack([x, y], axis=-1)
    if model == "perspective":  # eq. (40) with l = 1
        z = _dot3(d, R[2])
        return jnp.stack([x / z, y / z], axis=-1)
    ct = c - t
    zf = jnp.dot(ct, R[2])  # depth of the centroid, eqs. (14), (49)
    if model == "scaled_orthographic":  # eq. (50)
        return jnp.stack([x / zf, y / zf], axis=-1)
    # paraperspective, eq. (15) with l = 1, a = 1, o = 0 and a general centroid c
    sc = points - c[None, :]
    xi = jnp.dot(R[0], ct) / zf
    yj = jnp.dot(R[1], ct) / zf
    u = (_dot3(sc, R[0] - xi * R[2]) + jnp.dot(ct, R[0])) / zf
    v = (_dot3(sc, R[1] - yj * R[2]) + jnp.dot(ct, R[1])) / zf
    return jnp.stack([u, v], axis=-1)


def project(
    points: Float[ArrayLike, "P 3"],
    rotations: Float[ArrayLike, "F 3 3"],
    positions: Float[ArrayLike, "F 3"],
    model: Model,
) -> Float[Array, "F P 2"]:
    """Project world points into every frame under one of the four camera models.

    Args:
        points: ``(P, 3)`` world points s_p.
        rotations: ``(F, 3, 3)``, rows i_f, j_f, k_f (camera axes in world coordinates).
        positions: ``(F, 3)``, focal points t_f in world coordinates.
        model: ``"orthographic"`` (eq. 1), ``"scaled_orthographic"`` (eq. 50), ``"paraperspective"``
            (eq. 15, with the centroid c of ``points`` as the reference point) or ``"perspective"``
            (eq. 40), all with unit focal length.

    Returns:
        Tracks ``(F, P, 2)`` in normalized image coordinates.

    Raises:
        ValueError: for an unknown ``model`` or mismatched shapes.
    """
    check_option("project", "model", model, MODELS_ALL)
    points = jnp.asarray(points)
    rotations = jnp.asarray(rotations)
    positions = jnp.asarray(positions)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"`project(points=...)` must have shape (P, 3); got {points.shape}")
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3):
        raise ValueError(f"`project(rotations=...)` must have shape (F, 3, 3); got {rotations.shape}")
    if positions.shape != (rotations.shape[0], 3):
        raise ValueError(
            f"`project(positions=...)` must have shape ({rotations.shape[0]}, 3) to match rotations; "
            f"got {positions.shape}"
        )
    c = jnp.mean(points, axis=0)
    return jax.vmap(lambda R, t: _project_one(points, R, t, c, model))(rotations, positions)


def normalize_tracks(
    pixels: Float[ArrayLike, "*batch 2"],
    focal: ScalarLike,
    principal_point: Float[ArrayLike, " 2"] | tuple[float, float] = (0.0, 0.0),
    aspect: ScalarLike = 1.0,
) -> Float[Array, "*batch 2"]:
    """Convert pixel coordinates to normalized units (inverse of eq. 15's camera parameters).

    ``u = (u_px - o_x) / l`` and ``v = (v_px - o_y) / (l a)``.

    Args:
        pixels: ``(..., 2)`` pixel coordinates (e.g. tracks ``(F, P, 2)``).
        focal: focal length ``l`` in pixels (scalar).
        principal_point: ``(o_x, o_y)`` in pixels.
        aspect: aspect ratio ``a`` (v pixels per u pixel).

    Returns:
        Array of the same shape, in normalized image units.
    """
    pixels = jnp.asarray(pixels)
    if pixels.shape[-1:] != (2,):
        raise ValueError(f"`normalize_tracks(pixels=...)` must have shape (..., 2); got {pixels.shape}")
    if not jnp.issubdtype(pixels.dtype, jnp.floating):
        pixels = pixels.astype(jnp.result_type(float))
    o = jnp.asarray(principal_point, dtype=pixels.dtype)
    scale = jnp.stack([jnp.asarray(focal, pixels.dtype), jnp.asarray(focal * aspect, pixels.dtype)])
    lead = (1,) * (pixels.ndim - 1)
    return (pixels - o.reshape(lead + (2,))) / scale.reshape(lead + (2,))


def denormalize_tracks(
    tracks: Float[ArrayLike, "*batch 2"],
    focal: ScalarLike,
    principal_point: Float[ArrayLike, " 2"] | tuple[float, float] = (0.0, 0.0),
    aspect: ScalarLike = 1.0,
) -> Float[Array, "*batch 2"]:
    """Inverse of :func:`normalize_tracks`: normalized ``(..., 2)`` coordinates to pixels."""
    tracks = jnp.asarray(tracks)
    o = jnp.asarray(principal_point, dtype=tracks.dtype)
    scale = jnp.stack([jnp.asarray(focal, tracks.dtype), jnp.asarray(focal * aspect, tracks.dtype)])
    lead = (1,) * (tracks.ndim - 1)
    return tracks * scale.reshape(lead + (2,)) + o.reshape(lead + (2,))


@overload
def measurement_matrix(tracks: Float[np.ndarray, "F P 2"]) -> Float[np.ndarray, "2*F P"]: ...
@overload
def measurement_matrix(tracks: Float[ArrayLike, "F P 2"]) -> Float[Array, "2*F P"]: ...
def measurement_matrix(tracks: Float[ArrayLike, "F P 2"]) -> Float[np.ndarray | Array, "2*F P"]:
    """The measurement matrix W ``(2F, P)`` of eq. (5) from tracks ``(F, P, 2)``.

    Rows ``0..F-1`` hold u_fp, rows ``F..2F-1`` hold v_fp. Inverse: :func:`tracks_from_measurement_matrix`.
    A NumPy array gives a NumPy array (host-level code keeps its precision without x64); anything else a
    JAX array.
    """
    xp = array_module(tracks)
    arr = xp.asarray(tracks)
    if arr.ndim != 3 or arr.shape[-1] != 2:
        raise ValueError(f"`measurement_matrix(tracks=...)` must have shape (F, P, 2); got {arr.shape}")
    return xp.concatenate([arr[..., 0], arr[..., 1]], axis=0)


def tracks_from_measurement_matrix(W: Float[ArrayLike, "2*F P"]) -> Float[Array, "F P 2"]:
    """Tracks ``(F, P, 2)`` from a measurement matrix W ``(2F, P)`` in the layout of eq. (5)."""
    W = jnp.asarray(W)
    if W.ndim != 2 or W.shape[0] % 2:
        raise ValueError(f"`tracks_from_measurement_matrix(W=...)` must have shape (2F, P); got {W.shape}")
    F = W.shape[0] // 2
    return jnp.stack([W[:F], W[F:]], axis=-1)
