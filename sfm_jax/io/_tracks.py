"""Feature track files: :func:`load_tracks` and :func:`save_tracks` of :class:`sfm_jax.tracks.Tracks`.

The CSV, NPZ and measurement-matrix layouts are described in the :mod:`sfm_jax.io` docstring; their
readers are in ``_track_formats.py``, the intrinsics sidecar in ``_intrinsics.py``.
"""

from __future__ import annotations

import io as _io
import os
from pathlib import Path

import numpy as np

from .._checks import check_focal, check_positive, check_principal_point
from ..camera import measurement_matrix
from ..tracks import Tracks
from ._files import atomic_write_npz as _atomic_write_npz
from ._files import atomic_write_text as _atomic_write_text
from ._files import file_errors, require_file
from ._intrinsics import load_intrinsics, save_intrinsics, sidecar_path
from ._track_formats import TRACK_FORMATS as TRACK_FORMATS
from ._track_formats import (
    TrackFormat,
    _check_observations,
    _detect_format,
    _read_csv,
    _read_matrix,
    _read_npz,
)


@file_errors
def load_tracks(
    path: str | os.PathLike[str],
    *,
    focal: float | None = None,
    principal_point: tuple[float, float] | None = None,
    aspect: float | None = None,
    format: TrackFormat | None = None,
    missing: float | None = None,
    sidecar: bool = True,
) -> Tracks:
    """Load feature tracks in pixels from a CSV, NPZ or plain-text measurement-matrix file.

    Args:
        path: the file. Its suffix picks the layout (see the module docstring) unless ``format`` is given.
        focal: focal length in pixels; overrides the sidecar and the NPZ.
        principal_point: ``(cx, cy)`` in pixels; overrides the sidecar and the NPZ (default ``(0, 0)``).
        aspect: aspect ratio (default 1).
        format: ``"csv"``, ``"npz"`` or ``"matrix"``.
        missing: for the matrix layout, the sentinel value of a missing entry (NaN entries are always
            missing).
        sidecar: read the JSON sidecar next to the file when there is one.

    Returns:
        :class:`Tracks`. Each point is observed in at least two frames.

    Raises:
        FileNotFoundError: when the file does not exist.
        ValueError: for a malformed file, naming the file, line and problem.
    """
    path = Path(path)
    fmt = _detect_format(path, format, "load_tracks")
    require_file(path)
    intr = {"focal": None, "principal_point": (0.0, 0.0), "aspect": 1.0}
    first_line = None
    if fmt == "csv":
        pixels, mask, weights, fids, pids, first_line = _read_csv(path)
    elif fmt == "npz":
        pixels, mask, weights, fids, pids, stored = _read_npz(path)
        intr.update(stored)
    else:
        pixels, mask, weights, fids, pids = _read_matrix(path, missing)
    _check_observations(path, mask, pids, first_line)
    if sidecar:
        side = sidecar_path(path)
        if side.is_file() and side != path:
            intr.update(load_intrinsics(side))
    if focal is not None:
        intr["focal"] = check_focal(focal, "focal")
    if principal_point is not None:
        intr["principal_point"] = check_principal_point(principal_point)
    if aspect is not None:
        intr["aspect"] = check_positive(aspect, "aspect")
    return Tracks(
        pixels=pixels,
        mask=mask,
        weights=weights,
        frame_ids=fids,
        point_ids=pids,
        focal=intr["focal"],
        principal_point=check_principal_point(intr["principal_point"]),
        aspect=intr["aspect"],
        source=str(path),
    )


def save_tracks(
    path: str | os.PathLike[str],
    tracks: Tracks,
    *,
    format: TrackFormat | None = None,
    missing: float | None = None,
    sidecar: bool = True,
) -> Path:
    """Write :class:`Tracks` as CSV, NPZ or a measurement matrix (see :func:`load_tracks`).

    Args:
        path: destination; the suffix picks the layout unless ``format`` is given.
        tracks: the tracks (pixels).
        format: ``"csv"``, ``"npz"`` or ``"matrix"``.
        missing: for the matrix layout, the value written for a missing entry (default ``nan``).
        sidecar: also write the intrinsics (when the focal length is known) to ``<stem>.json``; NPZ files
            carry them inside as well.

    Returns:
        The path written. Values are written with full float64 precision (``repr``), so
        ``load_tracks(save_tracks(p, t))`` gives back ``t`` exactly.
    """
    path = Path(path)
    fmt = _detect_format(path, format, "save_tracks")
    if not isinstance(tracks, Tracks):
        raise ValueError(
            f"`save_tracks(tracks=...)` must be a sfm_jax.Tracks; got {type(tracks).__name__}"
        )
    if fmt == "csv":
        buf = _io.StringIO()
        weights = tracks.weights
        buf.write("frame,point,u,v" + (",weight" if weights is not None else "") + "\n")
        for f, p in np.argwhere(tracks.mask):
            u, v = tracks.pixels[f, p]
            line = f"{tracks.frame_ids[f]},{tracks.point_ids[p]},{float(u)!r},{float(v)!r}"
            if weights is not None:
                line += f",{float(weights[f, p])!r}"
            buf.write(line + "\n")
        _atomic_write_text(path, buf.getvalue())
    elif fmt == "npz":
        arrays = {
            "pixels": tracks.pixels,
            "mask": tracks.mask,
            "frame_ids": tracks.frame_ids,
            "point_ids": tracks.point_ids,
            "principal_point": np.asarray(tracks.principal_point, dtype=np.float64),
            "aspect": np.asarray(tracks.aspect, dtype=np.float64),
            "focal": np.asarray(np.nan if tracks.focal is None else tracks.focal, dtype=np.float64),
        }
        if tracks.weights is not None:
            arrays["weights"] = tracks.weights
        _atomic_write_npz(path, arrays)
    else:
        if tracks.weights is not None:
            raise ValueError("the matrix layout cannot store weights: save as .csv or .npz instead")
        W = measurement_matrix(np.asarray(tracks.pixels))
        m = np.concatenate([tracks.mask, tracks.mask], axis=0)
        fill = "nan" if missing is None else repr(float(missing))
        lines = [
            " ".join(repr(float(x)) if ok else fill for x, ok in zip(row, mrow, strict=True))
            for row, mrow in zip(W, m, strict=True)
        ]
        _atomic_write_text(path, "\n".join(lines) + "\n")
    if sidecar and tracks.focal is not None:
        save_intrinsics(path.with_suffix(".json"), tracks.focal, tracks.principal_point, tracks.aspect)
    return path
