"""Error measures of Poelman & Kanade 1997 section 6.2, comparing a reconstruction with ground truth.

:func:`errors` returns the paper's four numbers for one reconstruction of one synthetic
:class:`~sfm_jax.synthetic.Scene`; it is a pure function of arrays, so ``jax.vmap`` over Monte Carlo
trials works (``jax.vmap(errors)(reconstructions, scenes)``).

The ground truth is first put in the reconstruction's gauge (:func:`sfm_jax.gauge.align_first_frame`): the
world rotated so that the first camera's axes are the world axes (``rotations[0] = I``), origin at the
points' centroid. The remaining
unknown scale is removed separately for the shape and for the offsets, by the factor that minimises each
RMS error, exactly as the paper does. Of the mirror pair (``reconstruction.mirror``) the member with the
smaller shape error is scored (the mirror flips the depth coordinate of the shape, so the shape error
tells the pair apart wherever they differ).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .gauge import align_first_frame
from .reconstruction import Reconstruction
from .rotations import rotation_angle

__all__ = ["Errors", "errors"]


class Errors(eqx.Module):
    """The four error measures of section 6.2 (all scalars; batched under ``jax.vmap``)."""

    rotation: jax.Array
    """RMS over frames of the angle (radians) of the rotation taking each computed camera frame
    (i_f, j_f, k_f) to the true one, after aligning the truth with the first frame."""
    shape: jax.Array
    """RMS over points of the distance between the true point and the computed one scaled by the factor
    that minimises this RMS (units of the scene, i.e. object sizes for the paper's scenes)."""
    xy_offset: jax.Array
    """RMS over frames of the distance between the true and the computed X-Y offsets
    ``(t_f . i_f, t_f . j_f)`` (the translation in the camera frame), the computed ones scaled by the
    factor that minimises this RMS."""
    z_offset: jax.Array
    """RMS over frames of the error of the Z offset ``t_f . k_f`` (depth), scaled likewise. NaN for
    orthographic reconstructions, which do not estimate translation along the optical axis."""
    used_mirror: jax.Array
    """Boolean: true when the scored member of the pair was ``reconstruction.mirror``."""

    def summary(self) -> str:
        """One line with units: rotation in degrees, the others in scene units (batches: means)."""
        from ._format import batch_prefix, num

        deg = np.degrees(np.asarray(self.rotation, dtype=np.float64))
        used = np.asarray(self.used_mirror)
        mirror = (
            (" (scored the mirror solution)" if bool(used) else "")
            if used.ndim == 0
            else f" (mirror scored in {int(used.sum())} of {used.size})"
        )
        return batch_prefix(deg) + (
            f"rotation {num(deg)} deg, shape {num(self.shape)}, x-y offset {num(self.xy_offset)}, "
            f"z offset {num(self.z_offset)} (RMS; shape and offsets in scene units){mirror}"
        )

    def __repr__(self) -> str:
        from ._format import module_repr

        return module_repr(self, self.summary)


def _best_scale_rms(true, est):
    """RMS of rows of ``true - c est`` with c minimising it (c = <true, est> / <est, est>)."""
    den = jnp.sum(est * est)
    ok = den > 0
    c = jnp.where(ok, jnp.sum(true * est) / jnp.where(ok, den, 1.0), 0.0)
    d2 = jnp.sum((true - c * est) ** 2, axis=-1)
    return jnp.sqrt(jnp.mean(d2))


def _errors_one(rec: Reconstruction, R_true, t_true, s_true):
    rot = jax.vmap(rotation_angle)(rec.rotations, R_true)
    rotation = jnp.sqrt(jnp.mean(rot * rot))
    shape = _best_scale_rms(s_true, rec.points)
    off_true = jnp.einsum("fij,fj->fi", R_true, t_true)  # (t . i, t . j, t . k)
    off_est = jnp.einsum("fij,fj->fi", rec.rotations, rec.positions)
    xy = _best_scale_rms(off_true[:, :2], off_est[:, :2])
    if rec.model == "orthographic":
        z = jnp.full((), jnp.nan, rec.points.dtype)
    else:
        z = _best_scale_rms(off_true[:, 2:], off_est[:, 2:])
    return rotation, shape, xy, z


def errors(reconstruction: Reconstruction, scene: Any) -> Errors:
    """The rotation, shape, X-Y offset and Z offset errors of section 6.2, best of the mirror pair.

    Args:
        reconstruction: a :class:`~sfm_jax.Reconstruction` (from ``factorize`` or ``refine``); its
            ``mirror`` is scored too when present.
        scene: the ground truth, any object with ``rotations`` ``(F, 3, 3)``, ``positions`` ``(F, 3)`` and
            ``points`` ``(P, 3)`` in the package conventions (e.g. a :class:`~sfm_jax.synthetic.Scene`).

    Returns:
        An :class:`Errors`; ``z_offset`` is NaN for orthographic reconstructions.
    """
    R_true, t_true, s_true = align_first_frame(scene.rotations, scene.positions, scene.points)
    e = _errors_one(reconstruction, R_true, t_true, s_true)
    used = jnp.asarray(False)
    if reconstruction.mirror is not None:
        em = _errors_one(reconstruction.mirror, R_true, t_true, s_true)
        used = em[1] < e[1]
        e = tuple(jnp.where(used, b, a) for a, b in zip(e, em, strict=True))
    return Errors(rotation=e[0], shape=e[1], xy_offset=e[2], z_offset=e[3], used_mirror=used)
