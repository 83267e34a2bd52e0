"""The readers of the three track layouts (CSV, NPZ, measurement matrix) and the layout chosen by suffix.

Each reader returns plain NumPy arrays ``(pixels (F, P, 2) with NaN where missing, mask (F, P), weights or
None, frame_ids, point_ids, ...)`` after checking every line; :func:`sfm_jax.io.load_tracks` builds the
:class:`~sfm_jax.Tracks` from them. The layouts are described in the :mod:`sfm_jax.io` docstring.
"""

from __future__ import annotations

import io as _io
import math
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from .._checks import check_focal, check_positive, check_principal_point
from ._files import read_text

TrackFormat = Literal["csv", "npz", "matrix"]
"""The layouts of a tracks file (see :mod:`sfm_jax.io`)."""
TRACK_FORMATS: tuple[TrackFormat, ...] = get_args(TrackFormat)
_MATRIX_SUFFIXES = (".txt", ".dat", ".w", ".mat")


def _detect_format(path: Path, format: TrackFormat | None, fn: str) -> TrackFormat:
    if format is not None:
        if format not in TRACK_FORMATS:
            raise ValueError(f"`{fn}(format=...)` must be one of {TRACK_FORMATS}; got {format!r}")
        return format
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix == ".npz":
        return "npz"
    if suffix in _MATRIX_SUFFIXES:
        return "matrix"
    raise ValueError(
        f"{path}: cannot tell the layout from the suffix {suffix!r}: use .csv (frame,point,u,v), .npz, or "
        f"{'/'.join(_MATRIX_SUFFIXES)} (measurement matrix), or pass format= one of {TRACK_FORMATS}"
    )


def _parse_int(path, lineno, text, name):
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{path}: line {lineno}: {name} must be an integer; got {text.strip()!r}") from None


def _parse_float(path, lineno, text, name):
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{path}: line {lineno}: {name} must be a number; got {text.strip()!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{path}: line {lineno}: {name} must be finite; got {text.strip()!r}")
    return value


def _read_csv(path: Path):
    header = None
    frames, points, us, vs, ws, lines = [], [], [], [], [], []
    with _io.StringIO(read_text(path)) as fh:  # decoded first: a binary file is named
        for lineno, raw in enumerate(fh, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            cells = [c.strip() for c in line.split(",")]
            if header is None:
                header = [c.lower() for c in cells]
                if header not in (["frame", "point", "u", "v"], ["frame", "point", "u", "v", "weight"]):
                    raise ValueError(
                        f"{path}: line {lineno}: header must be 'frame,point,u,v' or "
                        f"'frame,point,u,v,weight'; got {line!r}"
                    )
                continue
            if len(cells) != len(header):
                raise ValueError(
                    f"{path}: line {lineno}: expected {len(header)} comma-separated values "
                    f"({','.join(header)}); got {len(cells)}"
                )
            frames.append(_parse_int(path, lineno, cells[0], "frame"))
            points.append(_parse_int(path, lineno, cells[1], "point"))
            us.append(_parse_float(path, lineno, cells[2], "u"))
            vs.append(_parse_float(path, lineno, cells[3], "v"))
            if len(header) == 5:
                w = _parse_float(path, lineno, cells[4], "weight")
                if w < 0:
                    raise ValueError(f"{path}: line {lineno}: weight must be >= 0; got {cells[4]!r}")
                ws.append(w)
            lines.append(lineno)
    if header is None:
        raise ValueError(f"{path}: empty file: expected a header 'frame,point,u,v' and observations")
    if not frames:
        raise ValueError(f"{path}: no observations after the header")
    frames = np.asarray(frames, dtype=np.int64)
    points = np.asarray(points, dtype=np.int64)
    fids, fi = np.unique(frames, return_inverse=True)
    pids, pi = np.unique(points, return_inverse=True)
    F, P = len(fids), len(pids)
    flat = fi * P + pi
    order = np.argsort(flat, kind="stable")
    dup = np.nonzero(flat[order][1:] == flat[order][:-1])[0]
    if dup.size:
        a, b = order[dup[0]], order[dup[0] + 1]
        raise ValueError(
            f"{path}: line {lines[b]}: duplicated observation of (frame {frames[b]}, point {points[b]}), "
            f"first given on line {lines[a]}"
        )
    pixels = np.full((F, P, 2), np.nan)
    pixels[fi, pi, 0] = us
    pixels[fi, pi, 1] = vs
    mask = np.zeros((F, P), dtype=bool)
    mask[fi, pi] = True
    weights = None
    if ws:
        weights = np.zeros((F, P))
        weights[fi, pi] = ws
    first_line = {}  # first line of each point, for messages
    for k in range(len(lines)):
        first_line.setdefault(int(pi[k]), lines[k])
    return pixels, mask, weights, fids, pids, first_line


def _check_observations(path, mask, pids, first_line=None):
    counts = mask.sum(axis=0)
    once = np.nonzero(counts < 2)[0]
    if once.size:
        first = once[0]
        where = ""
        if first_line is not None and int(first) in first_line:
            where = f"line {first_line[int(first)]}: "
        raise ValueError(
            f"{path}: {where}point {pids[first]} is seen in only {int(counts[first])} frame(s); every point "
            f"must be observed in at least 2 frames ({once.size} point(s) are not; drop them)"
        )
    if mask.shape[0] < 2:
        raise ValueError(f"{path}: at least 2 frames are needed; got {mask.shape[0]}")


def _read_npz(path: Path):
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as npz:  # fh: closed on errors too
            data = {k: npz[k] for k in npz.files}
    except Exception as err:  # zipfile / pickle / format errors
        raise ValueError(f"{path}: not a readable NPZ file ({err})") from None
    if "pixels" not in data:
        raise ValueError(f"{path}: NPZ must contain 'pixels' (F, P, 2); got keys {sorted(data)}")
    pixels = np.asarray(data["pixels"], dtype=np.float64)
    if pixels.ndim != 3 or pixels.shape[-1] != 2:
        raise ValueError(f"{path}: 'pixels' must have shape (F, P, 2); got {pixels.shape}")
    F, P = pixels.shape[:2]
    finite = np.isfinite(pixels)
    if "mask" in data:
        mask = np.asarray(data["mask"], dtype=bool)
        if mask.shape != (F, P):
            raise ValueError(f"{path}: 'mask' must have shape {(F, P)}; got {mask.shape}")
        bad = mask & ~np.all(finite, axis=-1)
        if bad.any():
            f, p = np.argwhere(bad)[0]
            raise ValueError(f"{path}: 'pixels' is not finite at observed entry (frame {f}, point {p})")
    else:
        half = finite[..., 0] != finite[..., 1]
        if half.any():
            f, p = np.argwhere(half)[0]
            raise ValueError(f"{path}: 'pixels' has u without v (or v without u) at (frame {f}, point {p})")
        mask = finite[..., 0]
    pixels = np.where(mask[..., None], pixels, np.nan)
    weights = None
    if "weights" in data:
        weights = np.asarray(data["weights"], dtype=np.float64)
        if weights.shape != (F, P):
            raise ValueError(f"{path}: 'weights' must have shape {(F, P)}; got {weights.shape}")
        wbad = mask & ~(np.isfinite(weights) & (weights >= 0))
        if wbad.any():
            f, p = np.argwhere(wbad)[0]
            raise ValueError(f"{path}: 'weights' must be finite and >= 0; bad at (frame {f}, point {p})")
        weights = np.where(mask, weights, 0.0)
    fids = np.asarray(data.get("frame_ids", np.arange(F)), dtype=np.int64)
    pids = np.asarray(data.get("point_ids", np.arange(P)), dtype=np.int64)
    if fids.shape != (F,) or pids.shape != (P,):
        raise ValueError(f"{path}: 'frame_ids' / 'point_ids' must have shapes ({F},) / ({P},)")
    stored = {}
    try:
        if "focal" in data and np.isfinite(data["focal"]):
            stored["focal"] = check_focal(data["focal"], "focal")
        if "principal_point" in data:
            stored["principal_point"] = check_principal_point(np.asarray(data["principal_point"]).tolist())
        if "aspect" in data:
            stored["aspect"] = check_positive(data["aspect"], "aspect")
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return pixels, mask, weights, fids, pids, stored


def _read_matrix(path: Path, missing):
    rows, linenos = [], []
    with _io.StringIO(read_text(path)) as fh:  # decoded first: a binary file is named
        for lineno, raw in enumerate(fh, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            cells = line.replace(",", " ").split()
            values = []
            for c in cells:
                try:
                    values.append(float(c))
                except ValueError:
                    raise ValueError(f"{path}: line {lineno}: bad number {c!r}") from None
            if rows and len(values) != len(rows[0]):
                raise ValueError(
                    f"{path}: line {lineno}: ragged row: {len(values)} values where the first row "
                    f"(line {linenos[0]}) has {len(rows[0])}"
                )
            rows.append(values)
            linenos.append(lineno)
    if not rows:
        raise ValueError(f"{path}: empty file: expected a measurement matrix W (2F rows, P columns)")
    W = np.asarray(rows, dtype=np.float64)
    if W.shape[0] % 2:
        raise ValueError(
            f"{path}: a measurement matrix must have an even number of rows (2F: u rows then v rows); "
            f"got {W.shape[0]}"
        )
    miss = np.isnan(W)
    if missing is not None:
        miss |= W == float(missing)
    inf = np.isinf(W) & ~miss
    if inf.any():
        r, c = np.argwhere(inf)[0]
        raise ValueError(f"{path}: line {linenos[r]}: column {c + 1}: infinite value")
    F = W.shape[0] // 2
    mu, mv = miss[:F], miss[F:]
    half = mu != mv
    if half.any():
        f, p = np.argwhere(half)[0]
        r = f if mu[f, p] else f + F
        raise ValueError(
            f"{path}: line {linenos[r]}: column {p + 1}: missing entry whose partner (u row {f + 1} / "
            f"v row {f + F + 1}) is present; u and v must be missing together"
        )
    mask = ~mu
    pixels = np.stack([W[:F], W[F:]], axis=-1)
    pixels = np.where(mask[..., None], pixels, np.nan)
    return pixels, mask, None, np.arange(F), np.arange(W.shape[1])
