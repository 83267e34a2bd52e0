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

COLMAP's models (``src/colmap/sensor/models.h``), under COLMAP's names and parameter names and orders, with
``(x, y) = (X/Z, Y/Z)``, ``r^2 = x^2 + y^2`` and pixel ``(fx x_d + cx, fy y_d + cy)`` (``fx = fy = f`` for
the one-focal models) of the distorted point ``(x_d, y_d)``:

==================  ==========================================  ==============================================
model               intrinsics                                  distorted point ``(x_d, y_d)``
==================  ==========================================  ==============================================
``SIMPLE_PINHOLE``  ``f, cx, cy``                               ``(x, y)``
``PINHOLE``         ``fx, fy, cx, cy``                          ``(x, y)``
``SIMPLE_RADIAL``   ``f, cx, cy, k``                            ``(1 + k r^2) (x, y)``
``RADIAL``          ``f, cx, cy, k1, k2``                       ``(1 + k1 r^2 + k2 r^4) (x, y)``
``OPENCV``          ``fx, fy, cx, cy, k1, k2, p1, p2``          ``(1 + k1 r^2 + k2 r^4) (x, y)`` plus the
                                                                tangential ``(2 p1 x y + p2 (r^2 + 2 x^2),
                                                                p1 (r^2 + 2 y^2) + 2 p2 x y)``
``OPENCV_FISHEYE``  ``fx, fy, cx, cy, k1, k2, k3, k4``          ``theta_d / r (x, y)``, ``theta = atan r``,
                                                                ``theta_d = theta (1 + k1 theta^2 + k2 theta^4
                                                                + k3 theta^6 + k4 theta^8)`` (Kannala and
                                                                Brandt, PAMI 2006, eq. 6)
==================  ==========================================  ==============================================

The principal point of COLMAP's models is held fixed by ``sj.bundle_adjust`` unless asked otherwise
(:attr:`CameraModel.fixed`), as COLMAP's bundle adjuster does (``refine_principal_point = false``). The
pixel convention is the package's (0-based pixel centres): COLMAP's own principal point is ``cx + 0.5``,
``cy + 0.5`` (``sj.io.load_colmap`` converts).

Each model also has an inverse, ``undistort(u, v, k) -> (x, y)``: the normalized image point ``(X/Z, Y/Z)``
of a pixel, closed-form for the pinhole models, else by a fixed number of Newton steps (the radial models
solve for the radius, ``OPENCV`` for the point, the fisheye for ``theta``), as COLMAP's ``CamFromImg``
does iteratively. Inside the models' valid range (distortion monotonic in the radius) it inverts the
projection to rounding.

Each model is a function ``project(X, Y, Z, k) -> (u, v)`` written component-wise: ``X, Y, Z`` arrays of
any (common) shape and ``k`` a tuple of intrinsic arrays broadcastable against them (one entry per name in
``MODELS[name].names``). No stacking or matrix products per observation, so that XLA fuses a whole pass
over the observations into one loop. ``Z`` must be nonzero (the caller guards it); the sign of ``Z`` is not
tested here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["CameraModel", "MODELS", "get_model", "project_points", "undistort_points"]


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


def _simple_radial(X, Y, Z, k):
    f, cx, cy, k1 = k
    x, y = X / Z, Y / Z
    d = f * (1.0 + k1 * (x * x + y * y))
    return d * x + cx, d * y + cy


def _opencv(X, Y, Z, k):
    fx, fy, cx, cy, k1, k2, p1, p2 = k
    x, y = X / Z, Y / Z
    xx, xy, yy = x * x, x * y, y * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + k2 * r2)
    xd = radial * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = radial * y + 2.0 * p2 * xy + p1 * (r2 + 2.0 * yy)
    return fx * xd + cx, fy * yd + cy


#: Below this squared radius the fisheye's ``theta_d / r`` is its series ``1 + (k1 - 1/3) r^2`` (exact to
#: ``r^4 ~ 1e-20``), which keeps the value and its gradient finite at the principal point.
_FISHEYE_R2_SERIES = 1e-10


def _fisheye_scale(r2, k1, k2, k3, k4):
    """``theta_d / r`` of the Kannala-Brandt model at squared radius ``r2`` (NaN-safe at ``r = 0``)."""
    small = r2 < _FISHEYE_R2_SERIES
    r = jnp.sqrt(jnp.where(small, 1.0, r2))
    t = jnp.arctan(r)
    t2 = t * t
    exact = t * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) / r
    return jnp.where(small, 1.0 + (k1 - 1.0 / 3.0) * r2, exact)


def _opencv_fisheye(X, Y, Z, k):
    fx, fy, cx, cy, k1, k2, k3, k4 = k
    x, y = X / Z, Y / Z
    s = _fisheye_scale(x * x + y * y, k1, k2, k3, k4)
    return fx * s * x + cx, fy * s * y + cy


# --------------------------------------------------------------------------------------------------
# Undistortion: pixel -> normalized image point

#: Newton steps of the iterative undistortions (each converges quadratically from the distorted point).
NEWTON_STEPS = 20


def _radial_inverse(rd, poly):
    """The radius ``r >= 0`` with ``r poly(r^2) = rd`` by Newton's method from ``r = rd``."""
    import jax

    def step(r, _):
        g = lambda r: r * poly(r * r) - rd  # noqa: E731
        val, der = jax.jvp(g, (r,), (jnp.ones_like(r),))
        der = jnp.where(der == 0, 1.0, der)
        return r - val / der, None

    r, _ = jax.lax.scan(step, rd, None, length=NEWTON_STEPS)
    return r


def _radial_undistort(xd, yd, poly):
    """Undistort ``(xd, yd)`` of a purely radial model ``x_d = poly(r^2) x`` (NaN-safe at 0)."""
    rd2 = xd * xd + yd * yd
    zero = rd2 == 0
    rd = jnp.sqrt(jnp.where(zero, 1.0, rd2))
    r = _radial_inverse(rd, poly)
    s = jnp.where(zero, 1.0, r / rd)
    return s * xd, s * yd


def _undistort_normalized(u, v, k):
    del k
    return u, v


def _undistort_pinhole(u, v, k):
    f, cx, cy = k
    return (u - cx) / f, (v - cy) / f


def _undistort_pinhole_fxfy(u, v, k):
    fx, fy, cx, cy = k
    return (u - cx) / fx, (v - cy) / fy


def _undistort_radial(u, v, k):
    f, cx, cy, k1, k2 = k
    return _radial_undistort((u - cx) / f, (v - cy) / f, lambda r2: 1.0 + r2 * (k1 + k2 * r2))


def _undistort_bal(u, v, k):
    f, k1, k2 = k
    return _radial_undistort(u / f, v / f, lambda r2: 1.0 + r2 * (k1 + k2 * r2))


def _undistort_simple_radial(u, v, k):
    f, cx, cy, k1 = k
    return _radial_undistort((u - cx) / f, (v - cy) / f, lambda r2: 1.0 + k1 * r2)


def _undistort_opencv(u, v, k):
    import jax

    fx, fy, cx, cy, k1, k2, p1, p2 = k
    xd, yd = (u - cx) / fx, (v - cy) / fy
    unit = (1.0, 1.0, 0.0, 0.0, k1, k2, p1, p2)

    def step(p, _):
        x, y = p
        ex, ey = (a - b for a, b in zip(_opencv(x, y, 1.0, unit), (xd, yd), strict=True))
        # the 2 x 2 Jacobian of the distortion, by forward-mode autodiff, and its inverse in closed form
        _, (a, c) = jax.jvp(lambda x: _opencv(x, y, 1.0, unit), (x,), (jnp.ones_like(x),))
        _, (b, d) = jax.jvp(lambda y: _opencv(x, y, 1.0, unit), (y,), (jnp.ones_like(y),))
        det = a * d - b * c
        det = jnp.where(det == 0, 1.0, det)
        return (x - (d * ex - b * ey) / det, y - (a * ey - c * ex) / det), None

    (x, y), _ = jax.lax.scan(step, (xd, yd), None, length=NEWTON_STEPS)
    return x, y


def _undistort_opencv_fisheye(u, v, k):
    import jax

    fx, fy, cx, cy, k1, k2, k3, k4 = k
    xd, yd = (u - cx) / fx, (v - cy) / fy
    td2 = xd * xd + yd * yd
    zero = td2 == 0
    td = jnp.sqrt(jnp.where(zero, 1.0, td2))

    def step(t, _):
        g = lambda t: t * (1.0 + t * t * (k1 + t * t * (k2 + t * t * (k3 + t * t * k4)))) - td  # noqa: E731
        val, der = jax.jvp(g, (t,), (jnp.ones_like(t),))
        der = jnp.where(der == 0, 1.0, der)
        return t - val / der, None

    t, _ = jax.lax.scan(step, td, None, length=NEWTON_STEPS)
    s = jnp.where(zero, 1.0, jnp.tan(t) / td)
    return s * xd, s * yd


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
    undistort: Callable
    """``(u, v, k) -> (x, y)``: the normalized image point ``(X/Z, Y/Z)`` of pixel ``(u, v)``."""
    fixed: tuple[str, ...] = ()
    """The intrinsics ``sj.bundle_adjust`` holds fixed unless told otherwise (``fixed=None``)."""


MODELS: dict[str, CameraModel] = {
    "normalized": CameraModel("normalized", (), _normalized, (), _undistort_normalized),
    "pinhole": CameraModel("pinhole", ("f", "cx", "cy"), _pinhole, (1.0, 0.0, 0.0), _undistort_pinhole),
    "pinhole_fxfy": CameraModel(
        "pinhole_fxfy", ("fx", "fy", "cx", "cy"), _pinhole_fxfy, (1.0, 1.0, 0.0, 0.0), _undistort_pinhole_fxfy
    ),
    "radial": CameraModel(
        "radial", ("f", "cx", "cy", "k1", "k2"), _radial, (1.0, 0.0, 0.0, 0.0, 0.0), _undistort_radial
    ),
    "bal": CameraModel("bal", ("f", "k1", "k2"), _bal, (1.0, 0.0, 0.0), _undistort_bal),
    # COLMAP's models (principal point fixed by default, as in COLMAP)
    "SIMPLE_PINHOLE": CameraModel(
        "SIMPLE_PINHOLE", ("f", "cx", "cy"), _pinhole, (1.0, 0.0, 0.0), _undistort_pinhole, ("cx", "cy")
    ),
    "PINHOLE": CameraModel(
        "PINHOLE",
        ("fx", "fy", "cx", "cy"),
        _pinhole_fxfy,
        (1.0, 1.0, 0.0, 0.0),
        _undistort_pinhole_fxfy,
        ("cx", "cy"),
    ),
    "SIMPLE_RADIAL": CameraModel(
        "SIMPLE_RADIAL",
        ("f", "cx", "cy", "k"),
        _simple_radial,
        (1.0, 0.0, 0.0, 0.0),
        _undistort_simple_radial,
        ("cx", "cy"),
    ),
    "RADIAL": CameraModel(
        "RADIAL",
        ("f", "cx", "cy", "k1", "k2"),
        _radial,
        (1.0, 0.0, 0.0, 0.0, 0.0),
        _undistort_radial,
        ("cx", "cy"),
    ),
    "OPENCV": CameraModel(
        "OPENCV",
        ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
        _opencv,
        (1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        _undistort_opencv,
        ("cx", "cy"),
    ),
    "OPENCV_FISHEYE": CameraModel(
        "OPENCV_FISHEYE",
        ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
        _opencv_fisheye,
        (1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        _undistort_opencv_fisheye,
        ("cx", "cy"),
    ),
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
    m = get_model(model)
    Xc = jnp.asarray(Xc)
    intrinsics = jnp.asarray(intrinsics)
    k = tuple(intrinsics[..., i] for i in range(len(m.names)))
    u, v = m.project(Xc[..., 0], Xc[..., 1], Xc[..., 2], k)
    return jnp.stack([u, v], axis=-1)


def undistort_points(
    model: str, uv: Float[ArrayLike, "*batch 2"], intrinsics: Float[ArrayLike, "*batch K"]
) -> Float[Array, "*batch 2"]:
    """Normalized image points ``(X/Z, Y/Z)`` ``(..., 2)`` of pixels ``uv`` ``(..., 2)``.

    The inverse of :func:`project_points` (``MODELS[model].undistort``, stacked layout).
    """
    m = get_model(model)
    uv = jnp.asarray(uv)
    intrinsics = jnp.asarray(intrinsics)
    k = tuple(intrinsics[..., i] for i in range(len(m.names)))
    x, y = m.undistort(uv[..., 0], uv[..., 1], k)
    return jnp.stack([x, y], axis=-1)
