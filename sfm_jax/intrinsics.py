"""Camera models: pure functions from camera coordinates and intrinsics to image coordinates.

Camera coordinates follow the package convention (``sfm_jax.camera``): ``X_c = R_f (s_p - t_f)``, the rows
of ``R_f`` are the camera axes, ``+z`` is the viewing direction, and the normalized image point is
``p = (X/Z, Y/Z)``. Each model maps ``p`` to pixels with a small vector of intrinsics:

=================  ===========================  ===================================================
model              intrinsics                   pixel
=================  ===========================  ===================================================
``normalized``     (none)                       ``p`` (unit focal length: today's ``sj.refine``)
``pinhole``        ``f, cx, cy``                ``f p + c``
``pinhole_fxfy``   ``fx, fy, cx, cy``           ``(fx p_x + cx, fy p_y + cy)``
``radial``         ``f, cx, cy, k1, k2``        ``f (1 + k1 |p|^2 + k2 |p|^4) p + c``
``bal``            ``f, k1, k2``                ``f (1 + k1 |p|^2 + k2 |p|^4) p`` (``radial`` with c = 0)
=================  ===========================  ===================================================

``bal`` is the Snavely / Bundler model of BAL (Agarwal et al., ECCV 2010) once the camera is expressed in
the package convention (y and z flipped; see ``sfm_jax.io.load_bal``).

Each model is a function ``project(X, Y, Z, k) -> (u, v)`` written component-wise: ``X, Y, Z`` arrays of
any (common) shape and ``k`` a tuple of intrinsic arrays broadcastable against them (one entry per name in
``MODELS[name].names``). No stacking or matrix products per observation, so that XLA fuses a whole pass
over the observations into one loop. ``Z`` must be nonzero (the caller guards it); the sign of ``Z`` is not
tested here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from jaxtyping import Array, ArrayLike, Float

__all__ = ["CameraModel", "MODELS", "get_model", "project_points"]


def _normalized(X, Y, Z, k):
    del k
    return X / Z, Y / Z


def _pinhole(X, Y, Z, k):
    f, cx, cy = k
    return f * (X / Z) + cx, f * (Y / Z) + cy


def _pinhole_fxfy(X, Y, Z, k):
    fx, fy, cx, cy = k
    return fx * (X / Z) + cx, fy * (Y / Z) + cy


def _radial(X, Y, Z, k):
    f, cx, cy, k1, k2 = k
    x, y = X / Z, Y / Z
    r2 = x * x + y * y
    d = f * (1.0 + r2 * (k1 + k2 * r2))
    return d * x + cx, d * y + cy


def _bal(X, Y, Z, k):
    f, k1, k2 = k
    x, y = X / Z, Y / Z
    r2 = x * x + y * y
    d = f * (1.0 + r2 * (k1 + k2 * r2))
    return d * x, d * y


class CameraModel(NamedTuple):
    """One camera model: its name, the names of its intrinsics and its projection function."""

    name: str
    """The model's name (a key of :data:`MODELS`)."""
    names: tuple[str, ...]
    """The intrinsics, in the order ``project`` takes them."""
    project: Callable
    """``(X, Y, Z, k) -> (u, v)``, component-wise (see the module docstring)."""
    default: tuple[float, ...]
    """Default intrinsics (for building problems without them)."""


MODELS: dict[str, CameraModel] = {
    "normalized": CameraModel("normalized", (), _normalized, ()),
    "pinhole": CameraModel("pinhole", ("f", "cx", "cy"), _pinhole, (1.0, 0.0, 0.0)),
    "pinhole_fxfy": CameraModel(
        "pinhole_fxfy", ("fx", "fy", "cx", "cy"), _pinhole_fxfy, (1.0, 1.0, 0.0, 0.0)
    ),
    "radial": CameraModel("radial", ("f", "cx", "cy", "k1", "k2"), _radial, (1.0, 0.0, 0.0, 0.0, 0.0)),
    "bal": CameraModel("bal", ("f", "k1", "k2"), _bal, (1.0, 0.0, 0.0)),
}
"""The camera models by name."""


def get_model(name: str, fn: str = "camera_model") -> CameraModel:
    """The :class:`CameraModel` called ``name``; ``ValueError`` naming the choices otherwise."""
    if name not in MODELS:
        raise ValueError(f"`{fn}` must be one of {sorted(MODELS)}; got {name!r}")
    return MODELS[name]


def project_points(
    model: str, Xc: Float[ArrayLike, "*batch 3"], intrinsics: Float[ArrayLike, "*batch K"]
) -> Float[Array, "*batch 2"]:
    """Pixels ``(..., 2)`` of camera coordinates ``Xc`` ``(..., 3)`` with ``intrinsics`` ``(..., K)``.

    A convenience over ``MODELS[model].project`` for array inputs (stacked layout).
    """
    import jax.numpy as jnp

    m = get_model(model)
    Xc = jnp.asarray(Xc)
    intrinsics = jnp.asarray(intrinsics)
    k = tuple(intrinsics[..., i] for i in range(len(m.names)))
    u, v = m.project(Xc[..., 0], Xc[..., 1], Xc[..., 2], k)
    return jnp.stack([u, v], axis=-1)
