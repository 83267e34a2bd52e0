"""Views of reconstructions: points with the camera path, rotation angles per frame (like the paper's Fig. 9).

World frame of a :class:`~sfm_jax.reconstruction.Reconstruction`: the first frame's camera axes (x to the
right, y down, z along the optical axis, away from the camera), origin at the points' centroid. The *top
view* looks down on the x-z plane (x to the right, depth z up the page, camera path below the object);
the *side view* shows depth z to the right against height -y (up).

The figures are built without pyplot (no global state), returned, and written to ``path`` when one is given;
Jupyter displays a returned figure (``sfm_jax.plotting._figure``: a ``Figure`` with ``_repr_png_``).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import ArrayLike, Bool, Float

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..reconstruction import Reconstruction

__all__ = ["plot_views", "plot_top_views", "plot_rotation_angles", "rotation_angles_deg"]


def _figure(nrows, ncols, size):
    from ._figure import new_figure

    fig = new_figure(figsize=size, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path, dpi=120):
    if path is not None:
        fig.savefig(path, dpi=dpi)
    return fig


def _as_mapping(recons) -> dict[str, Reconstruction]:
    if isinstance(recons, Mapping):
        return dict(recons)
    if isinstance(recons, list | tuple):
        return {getattr(r, "model", f"#{k}"): r for k, r in enumerate(recons)}
    return {getattr(recons, "model", "reconstruction"): recons}


def _draw(ax, points, positions, rotations, a, b, sign_b, keep, arrow, cameras=True):
    pts = np.asarray(points)
    cams = np.asarray(positions)
    if keep is not None:
        ax.scatter(pts[~keep, a], sign_b * pts[~keep, b], s=10, c="tab:orange", marker="x", label="rejected")
        pts = pts[keep]
    ax.scatter(pts[:, a], sign_b * pts[:, b], s=6, c="0.3", label="points")
    if cameras:
        ax.plot(cams[:, a], sign_b * cams[:, b], ".-", c="tab:red", lw=1.2, ms=3, label="camera centres")
        ax.plot(cams[:1, a], sign_b * cams[:1, b], "o", c="tab:red", ms=5, label="first frame")
    if cameras and arrow and rotations is not None:  # viewing directions k_f, every few frames
        R = np.asarray(rotations)
        step = max(len(cams) // 8, 1)
        extent = np.concatenate([pts[:, [a, b]], cams[:, [a, b]]])
        scale = 0.08 * max(np.ptp(extent[:, 0]), np.ptp(extent[:, 1]), 1e-12)
        ax.quiver(
            cams[::step, a],
            sign_b * cams[::step, b],
            R[::step, 2, a] * scale,
            sign_b * R[::step, 2, b] * scale,
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color="tab:red",
            width=0.004,
            label="viewing direction k_f",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.locator_params(nbins=5)
    ax.grid(True, lw=0.3)


def plot_views(
    recon: Reconstruction,
    path: str | os.PathLike[str] | None = None,
    *,
    title: str | None = None,
    keep: Bool[ArrayLike, " P"] | None = None,
    arrows: bool = True,
) -> Figure:
    """Top and side views of a reconstruction's points with the camera path.

    The first row shows the whole scene (points, camera path, viewing directions k_f); the second row the
    same views zoomed on the points (in a distant view the object is small beside the camera path).

    Args:
        recon: a :class:`~sfm_jax.reconstruction.Reconstruction` (unbatched).
        path: where to write the figure (PNG, PDF, ...); None to only return it.
        title: figure title (default: the model name).
        keep: optional ``(P,)`` bool, the points kept by outlier rejection; the others are drawn as
            orange crosses.
        arrows: draw the viewing direction k_f of every few cameras.

    Returns:
        The :class:`matplotlib.figure.Figure`.
    """
    fig, axes = _figure(2, 2, (10, 9))
    keep = None if keep is None else np.asarray(keep, dtype=bool)
    pts, cams = np.asarray(recon.points), np.asarray(recon.positions)
    for row, cameras in ((0, True), (1, False)):
        top, side = axes[row]
        _draw(top, recon.points, recon.positions, recon.rotations, 0, 2, 1.0, keep, arrows, cameras)
        top.set_xlabel("x (right)")
        top.set_ylabel("z (depth)")
        _draw(side, recon.points, recon.positions, recon.rotations, 2, 1, -1.0, keep, arrows, cameras)
        side.set_xlabel("z (depth)")
        side.set_ylabel("-y (up)")
        what = "scene" if cameras else "points"
        top.set_title(f"top view ({what})")
        side.set_title(f"side view ({what})")
        if cameras:  # a distant scene: the points are a dot beside the camera path; frame them in an inset
            for ax, (a, b, sign) in ((top, (0, 2, 1.0)), (side, (2, 1, -1.0))):
                _inset_if_small(ax, pts, cams, a, b, sign, keep)
    axes[0, 0].legend(loc="best", fontsize=7)
    units = (
        "units: those of the data (orthographic: no depth)"
        if recon.model == "orthographic"
        else "units: the first frame's depth is 1"
    )
    fig.suptitle((title if title is not None else f"{recon.model} reconstruction") + f"\n({units})")
    return _save(fig, path)


#: The scene panels of :func:`plot_views` get an inset on the points when these span less than this fraction
#: of the panel.
INSET_BELOW = 0.1


def _inset_if_small(ax, pts, cams, a, b, sign, keep):
    both = np.concatenate([pts[:, [a, b]], cams[:, [a, b]]])
    scene = max(np.ptp(both[:, 0]), np.ptp(both[:, 1]), 1e-300)
    own = max(np.ptp(pts[:, a]), np.ptp(pts[:, b]))
    if own >= INSET_BELOW * scene or own == 0:
        return None
    inset = ax.inset_axes((0.58, 0.58, 0.4, 0.4))
    _draw(inset, pts, cams, None, a, b, sign, keep, False, cameras=False)
    inset.set_title("points", fontsize=7)
    inset.tick_params(labelsize=6)
    ax.indicate_inset_zoom(inset, edgecolor="0.4")
    return inset


def plot_top_views(
    recons: Mapping[str, Reconstruction] | Sequence[Reconstruction],
    path: str | os.PathLike[str] | None = None,
    *,
    title: str | None = None,
    cameras: bool = False,
    arrows: bool = True,
) -> Figure:
    """Top views of several reconstructions side by side (e.g. orthographic, paraperspective, refined).

    Like Poelman & Kanade 1997 Fig. 8: the points seen from above (x to the right, depth z up the page).

    Args:
        recons: a mapping ``label -> Reconstruction`` (or a sequence, labelled by model).
        path: where to write the figure; None to only return it.
        title: figure title.
        cameras: also draw the camera path (it sets the scale: the object is small in a distant view).
        arrows: with ``cameras``, draw viewing directions.

    Returns:
        The :class:`matplotlib.figure.Figure`.
    """
    labelled = _as_mapping(recons)
    n = len(labelled)
    fig, axes = _figure(1, n, (4.2 * n, 4.4))
    for ax, (label, r) in zip(axes[0], labelled.items(), strict=True):
        _draw(ax, r.points, r.positions, r.rotations, 0, 2, 1.0, None, arrows, cameras)
        ax.set_title(label)
        ax.set_xlabel("x (right)")
        ax.set_ylabel("z (depth)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def rotation_angles_deg(recon: Reconstruction | Float[ArrayLike, "F 3 3"]) -> np.ndarray:
    """The angles (alpha, beta, gamma) of eq. (44) per frame, in degrees, unwrapped: ``(F, 3)``.

    Args:
        recon: a Reconstruction, or rotations ``(F, 3, 3)`` (rows i_f, j_f, k_f).

    Uses :func:`sfm_jax.rotations.euler_from_rotation` on each camera rotation.
    """
    import jax.numpy as jnp

    rotations = jnp.asarray(getattr(recon, "rotations", recon))
    angles = np.asarray(_euler_angles()(rotations))
    return np.rad2deg(np.unwrap(angles, axis=0))


@functools.cache
def _euler_angles():
    """:func:`sfm_jax.rotations.euler_from_rotation` over frames, as one program (not op by op)."""
    import jax

    from ..rotations import euler_from_rotation

    return jax.jit(jax.vmap(euler_from_rotation))


def plot_rotation_angles(
    recons: Reconstruction | Mapping[str, Reconstruction],
    path: str | os.PathLike[str] | None = None,
    *,
    title: str | None = None,
    truth: Float[ArrayLike, "F 3 3"] | None = None,
) -> Figure:
    """The three rotation angles of each frame (eq. 44), like Poelman & Kanade 1997 Fig. 9.

    Args:
        recons: a Reconstruction, or a mapping ``label -> Reconstruction`` to overlay several.
        path: where to write the figure; None to only return it.
        title: figure title.
        truth: optional true rotations ``(F, 3, 3)`` (rows i_f, j_f, k_f) drawn dashed.

    Returns:
        The :class:`matplotlib.figure.Figure`.
    """
    recons = _as_mapping(recons)
    fig, axes = _figure(3, 1, (7, 6.4))
    names = (
        "alpha (about world z) [deg]",
        "beta (about world y) [deg]",
        "gamma (about world x) [deg]",
    )
    for label, r in recons.items():
        ang = rotation_angles_deg(r)
        for k in range(3):
            axes[k, 0].plot(np.arange(len(ang)), ang[:, k], lw=1.3, label=label)
    if truth is not None:
        ang = rotation_angles_deg(truth)
        for k in range(3):
            axes[k, 0].plot(np.arange(len(ang)), ang[:, k], "k--", lw=1.0, label="truth")
    for k in range(3):
        axes[k, 0].set_ylabel(names[k], fontsize=8)
        axes[k, 0].grid(True, lw=0.3)
    axes[2, 0].set_xlabel("frame")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(title if title is not None else "camera rotation per frame (eq. 44 angles)")
    return _save(fig, path)
