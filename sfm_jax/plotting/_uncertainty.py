"""Cameras with their first-order uncertainty: centres, viewing directions and covariance ellipsoids.

Input: camera centres and rotations (the package convention: rows of ``R`` are the camera axes, the third
the viewing direction) and each centre's ``3 x 3`` covariance (``sfm_jax.bundle.camera_covariance``). The
ellipsoid of camera ``c`` is ``{t_c + k L_c u : |u| = 1}`` with ``L_c L_c^T`` its covariance and ``k``
sigmas, magnified by ``scale`` so that it can be seen next to the scene (the title states both).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import ArrayLike, Float

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_camera_uncertainty"]


def plot_camera_uncertainty(
    positions: Float[ArrayLike, "C 3"],
    rotations: Float[ArrayLike, "C 3 3"],
    center_cov: Float[ArrayLike, "C 3 3"],
    points: Float[ArrayLike, "P 3"] | None = None,
    *,
    sigmas: float = 3.0,
    scale: float | None = None,
    max_points: int = 5000,
    title: str | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """A 3-D view of the cameras with their centres' uncertainty ellipsoids (and the points).

    Args:
        positions: ``(C, 3)`` camera centres.
        rotations: ``(C, 3, 3)`` camera rotations (rows: the camera axes).
        center_cov: ``(C, 3, 3)`` covariances of the centres.
        points: ``(P, 3)`` points to show (a random subset of ``max_points``), or None.
        sigmas: the ellipsoids' size in standard deviations.
        scale: magnification of the ellipsoids; default such that the largest is a tenth of the cameras'
            extent (at least 1).
        max_points: the most points drawn.
        title: the figure's title (the magnification is appended).
        path: write the figure there (PNG) when given.

    Returns:
        The matplotlib figure.
    """
    from ._figure import new_figure

    t = np.asarray(positions, float)
    R = np.asarray(rotations, float)
    cov = np.asarray(center_cov, float)
    w, V = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    axes_len = np.sqrt(np.maximum(w, 0.0))  # (C, 3) the semi-axes of the 1-sigma ellipsoids
    extent = float(np.max(np.ptp(t, axis=0))) if len(t) > 1 else 1.0
    extent = extent if extent > 0 else 1.0
    if scale is None:
        biggest = float(np.max(axes_len)) * sigmas
        scale = max(1.0, 0.1 * extent / biggest) if biggest > 0 else 1.0
    fig = new_figure(figsize=(7.5, 6.5), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    if points is not None:
        S = np.asarray(points, float)
        if len(S) > max_points:
            S = S[np.random.default_rng(0).choice(len(S), max_points, replace=False)]
        ax.scatter(S[:, 0], S[:, 1], S[:, 2], s=1, c="0.6", alpha=0.5, label="points")  # pyright: ignore[reportArgumentType]
    ax.plot(t[:, 0], t[:, 1], t[:, 2], ".", c="tab:red", ms=3, label="camera centres")
    look = 0.05 * extent
    for c in range(len(t)):
        a, b = t[c], t[c] + look * R[c, 2]
        ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], c="tab:red", lw=0.8)
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)  # (12, 24, 3)
    for c in range(len(t)):
        E = t[c] + scale * sigmas * (sphere * axes_len[c]) @ V[c].T
        ax.plot_surface(E[..., 0], E[..., 1], E[..., 2], color="tab:blue", alpha=0.35, linewidth=0)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    try:
        ax.set_aspect("equal")
    except NotImplementedError:  # older matplotlib 3-D axes
        pass
    note = f"ellipsoids: {sigmas:g} sigma x {scale:.3g}"
    ax.set_title(f"{title}\n{note}" if title else note)
    ax.legend(loc="upper left", fontsize=8)
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
