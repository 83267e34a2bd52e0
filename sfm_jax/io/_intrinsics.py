"""Camera intrinsics in pixels: the JSON sidecar next to a tracks file, and the checks of its values.

A sidecar ``tracks.json`` (or ``tracks.csv.json``) holds ``{"focal": 1500.0, "principal_point": [256, 240],
"aspect": 1.0}`` (focal length ``l``, principal point ``(o_x, o_y)`` and aspect ratio ``a`` of Poelman &
Kanade 1997 eq. 15); every key is optional. :func:`sfm_jax.io.load_tracks` reads it when it is there.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .._checks import check_focal, check_positive, check_principal_point
from ._files import atomic_write_text as _atomic_write_text
from ._files import file_errors, read_text, require_file

__all__ = ["sidecar_path", "load_intrinsics", "save_intrinsics"]

_SIDECAR_KEYS = {"focal", "principal_point", "aspect", "note", "source"}


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The JSON sidecar used for ``path``: ``<path>.json`` if it exists, else ``<stem>.json``.

    :func:`save_tracks` writes ``<stem>.json`` (e.g. ``tracks.csv`` -> ``tracks.json``).
    """
    path = Path(path)
    full = path.with_name(path.name + ".json")
    if full.exists():
        return full
    return path.with_suffix(".json")


@file_errors
def load_intrinsics(path: str | os.PathLike[str]) -> dict:
    """Read a JSON intrinsics sidecar: ``{"focal": l, "principal_point": [cx, cy], "aspect": a}``.

    Every key is optional; ``"note"`` and ``"source"`` are allowed as free text. Returns a dict with the
    keys present, validated (``focal`` and ``aspect`` positive, ``principal_point`` two finite numbers).

    Raises:
        ValueError: naming the file for invalid JSON, an unknown key or a bad value.
    """
    path = Path(path)
    require_file(path)
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: line {err.lineno}: not valid JSON ({err.msg})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: must hold a JSON object {{'focal': ..., ...}}; got {type(data).__name__}")
    unknown = set(data) - _SIDECAR_KEYS
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}; allowed {sorted(_SIDECAR_KEYS)}")
    out = {}
    try:
        if data.get("focal") is not None:
            out["focal"] = check_focal(data["focal"], "focal")
        if data.get("principal_point") is not None:
            out["principal_point"] = check_principal_point(data["principal_point"])
        if data.get("aspect") is not None:
            out["aspect"] = check_positive(data["aspect"], "aspect")
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return out


def save_intrinsics(
    path: str | os.PathLike[str],
    focal: float | None = None,
    principal_point: tuple[float, float] | None = None,
    aspect: float | None = None,
    note: str | None = None,
) -> Path:
    """Write a JSON intrinsics sidecar (the keys that are not None); returns the path."""
    data = {}
    if focal is not None:
        data["focal"] = check_focal(focal, "focal")
    if principal_point is not None:
        data["principal_point"] = list(check_principal_point(principal_point))
    if aspect is not None:
        data["aspect"] = check_positive(aspect, "aspect")
    if note is not None:
        data["note"] = str(note)
    path = Path(path)
    _atomic_write_text(path, json.dumps(data, indent=2) + "\n")
    return path
