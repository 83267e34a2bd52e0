"""Trace-time argument validation with expected-versus-got messages, and the package's input conventions.

One meaning for each input, in every module:

* ``tracks``: ``(F, P, 2)`` normalized image coordinates (:func:`check_tracks`).
* ``mask``: ``(F, P)`` boolean, True where a point is **observed and finite**: a given mask is combined
  with ``isfinite(tracks)``, so a NaN always marks a missing observation (:func:`observed_mask`).
* ``weights``: ``(F, P)`` non-negative **inverse variances** of the observations; 0 drops one
  (:func:`check_weights`).
* ``throw``: True by default (as optimistix): a failed ``result`` raises; pass ``throw=False`` under
  ``vmap`` and in studies.
* ``key``: a PRNG key, or an ``int`` that is a **seed** (``jax.random.key(seed)``; :func:`as_key`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, get_args

import jax
import jax.core
import jax.numpy as jnp
import numpy as np

AffineModel = Literal["orthographic", "scaled_orthographic", "paraperspective"]
"""The affine camera models of factorization (Poelman & Kanade 1997 sections 2-3)."""
Model = Literal["orthographic", "scaled_orthographic", "paraperspective", "perspective"]
"""Every camera model: the affine ones and full perspective."""
MODELS_AFFINE: tuple[AffineModel, ...] = get_args(AffineModel)
MODELS_ALL: tuple[Model, ...] = get_args(Model)


def check_option(fn: str, name: str, value, allowed: Sequence[str]) -> None:
    """Raise ``ValueError`` unless ``value`` is one of ``allowed``."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"`{fn}({name}=...)` must be one of {tuple(allowed)}; got {value!r}")


def check_tracks(
    fn: str, tracks, *, min_frames: int = 3, min_points: int = 4, check_values: bool = True
) -> jax.Array:
    """Validate a ``(F, P, 2)`` tracks array; return it as a floating JAX array.

    Static checks (shape, dtype) always run. When ``tracks`` is concrete (not traced), its values are
    also checked: non-finite values and all-identical points raise ``ValueError`` here; under ``jit``
    those become ``result`` codes in the solvers instead. ``check_values=False`` skips the value checks
    (for functions that take NaN as "missing").
    """
    arr = tracks if isinstance(tracks, jax.Array) else jnp.asarray(tracks)
    if arr.ndim != 3 or arr.shape[-1] != 2 or arr.shape[0] < min_frames or arr.shape[1] < min_points:
        raise ValueError(
            f"`{fn}(tracks=...)` must have shape (F, P, 2) with F >= {min_frames} and "
            f"P >= {min_points}; got {tuple(arr.shape)}"
        )
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    if check_values and is_concrete(arr):
        # On the host without copies (np.asarray of a CPU jax array is a view), each test one pass without
        # large temporaries: a finite sum means every value is finite (an overflowing sum is counted
        # exactly), and distinct points means some entry differs from its frame's first point.
        values = np.asarray(arr)
        if not np.isfinite(np.sum(values)):
            bad = int(np.sum(~np.isfinite(values)))
            if bad:
                raise ValueError(
                    f"`{fn}(tracks=...)` must be finite; got {bad} non-finite values (pass missing "
                    "observations as a mask where the function accepts one)"
                )
        if not np.any(values != values[:, :1]):
            raise ValueError(
                f"`{fn}(tracks=...)` must contain distinct points; got all {arr.shape[1]} points "
                "identical in every frame"
            )
    return arr


def check_mask(fn: str, mask, shape: tuple[int, ...], *, name: str = "mask") -> jax.Array:
    """``mask`` as a boolean JAX array of ``shape`` ((F, P) for tracks); ``ValueError`` naming ``fn``.

    Nonzero values are True. The one mask check of the package: every function that takes a mask calls it.
    """
    arr = jnp.asarray(mask)
    if arr.shape != tuple(shape):
        raise ValueError(f"`{fn}({name}=...)` must have shape {tuple(shape)}; got {tuple(arr.shape)}")
    return arr.astype(bool)


def observed_mask(fn: str, tracks: jax.Array, mask=None) -> jax.Array:
    """The ``(F, P)`` observation mask of the package: ``mask`` (default all True) and finite ``tracks``.

    ``tracks`` is a checked ``(F, P, 2)`` array (:func:`check_tracks`); a NaN or infinite coordinate marks
    its observation missing whatever ``mask`` says, so no non-finite value reaches a solver.
    """
    finite = jnp.all(jnp.isfinite(tracks), axis=-1)
    if mask is None:
        return finite
    F, P = tracks.shape[0], tracks.shape[1]
    return check_mask(fn, mask, (F, P)) & finite


def check_weights(fn: str, weights, shape: tuple[int, ...] | None, dtype, *, where=None) -> jax.Array:
    """``weights`` (inverse variances) as a ``dtype`` array of ``shape`` (None: any shape).

    Concrete values must be non-negative; with ``where`` (a boolean array of the same shape) they must
    be finite and non-negative where it is True, and are not looked at elsewhere (unobserved entries).
    """
    arr = jnp.asarray(weights, dtype)
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"`{fn}(weights=...)` must have shape {tuple(shape)}; got {tuple(arr.shape)}")
    if not is_concrete(arr) or (where is not None and not is_concrete(where)):
        return arr
    values = np.asarray(arr)
    if where is None:
        if bool(np.any(values < 0)):
            raise ValueError(
                f"`{fn}(weights=...)` must be non-negative (inverse variances); got negative values"
            )
        return arr
    values = values[np.asarray(where, bool)]
    bad = int(np.sum(~(np.isfinite(values) & (values >= 0))))
    if bad:
        raise ValueError(
            f"`{fn}(weights=...)` must be finite and >= 0 on the observed entries; got {bad} bad values"
        )
    return arr


def as_key(fn: str, key, *, name: str = "key") -> jax.Array:
    """A PRNG key from ``key``: a typed or raw key passes through; an ``int`` is a seed."""
    if isinstance(key, bool) or key is None:
        raise ValueError(f"`{fn}({name}=...)` must be a PRNG key or an int seed; got {key!r}")
    if isinstance(key, int | np.integer):
        return jax.random.key(int(key))
    return key


def is_concrete(x) -> bool:
    """True when ``x`` holds concrete values (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


PIXEL_LIKE = 10.0
"""Normalized image coordinates (unit focal length) above this in magnitude (84 degrees off axis) are taken
for pixels: :func:`warn_if_pixels` warns."""


class PixelCoordinatesWarning(UserWarning):
    """Tracks look like pixels where normalized image coordinates are expected."""


def warn_if_pixels(fn: str, tracks, mask=None) -> None:
    """Warn when concrete ``tracks`` hold values like pixels (``|u|``, ``|v|`` > :data:`PIXEL_LIKE`).

    Nothing happens under tracing (``jit``, ``vmap``, ``grad``): only concrete values can be looked at.
    """
    if not (is_concrete(tracks) and (mask is None or is_concrete(mask))):
        return
    # numpy on the host: inside a trace (a concrete constant under jit) jnp would make tracers. A CPU jax
    # array is viewed, not copied. Fast path: the largest and smallest value over everything, NaN ignored
    # (two passes, no temporaries: about 2 ms at 500 x 2000, against 15-26 ms for the masked pass); only
    # when they reach PIXEL_LIKE (pixels, an inf, or a large value under the mask) is the exact test run.
    values = np.asarray(tracks)
    if values.size == 0:
        return
    hi, lo = np.fmax.reduce(values, axis=None), np.fmin.reduce(values, axis=None)
    if not max(abs(float(hi)), abs(float(lo))) > PIXEL_LIKE:  # also all-NaN tracks (hi, lo NaN)
        return
    values = np.abs(values)
    ok = np.isfinite(values)
    if mask is not None:
        ok = ok & np.asarray(mask, bool)[..., None]
    largest = float(np.max(np.where(ok, values, 0.0), initial=0.0))
    if largest > PIXEL_LIKE:
        import warnings

        warnings.warn(
            f"`{fn}(tracks=...)` looks like pixels (|u|, |v| up to {largest:.4g}): it takes normalized "
            "image coordinates (unit focal length, principal point at 0). Convert with "
            "sj.normalize_tracks(tracks_px, focal, principal_point) or sj.Tracks.normalized(); "
            "factorizing pixels typically gives RESULTS.not_positive_definite.",
            PixelCoordinatesWarning,
            stacklevel=3,
        )


def check_focal(value, name: str) -> float:
    """A focal length in pixels as a positive finite float; ``ValueError`` naming ``name`` otherwise."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a positive number of pixels; got {value!r}") from None
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"`{name}` must be a positive number of pixels; got {value!r}")
    return f


def check_positive(value, name: str) -> float:
    """``value`` as a positive finite float; ``ValueError`` naming ``name`` otherwise."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a positive number; got {value!r}") from None
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"`{name}` must be a positive number; got {value!r}")
    return f


def check_principal_point(value) -> tuple[float, float]:
    """A principal point ``(cx, cy)`` in pixels as two finite floats; ``ValueError`` otherwise."""
    try:
        cx, cy = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"`principal_point` must be two numbers (cx, cy) in pixels; got {value!r}") from None
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise ValueError(f"`principal_point` must be finite; got {value!r}")
    return (cx, cy)


_WARNED: set[str] = set()


def warn_float32_once(what: str) -> None:
    """Warn (once per ``what``) that float64 values become float32 because JAX's x64 mode is off."""
    import jax

    if jax.config.read("jax_enable_x64") or what in _WARNED:
        return
    _WARNED.add(what)
    import warnings

    warnings.warn(
        f"{what}: the float64 values become float32 because JAX's x64 mode is off; call "
        "jax.config.update('jax_enable_x64', True) first to keep full precision",
        UserWarning,
        stacklevel=3,
    )
