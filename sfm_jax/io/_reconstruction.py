"""Saving and loading a :class:`~sfm_jax.reconstruction.Reconstruction` (NPZ or JSON, exact round trip)."""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import warn_float32_once
from .._results import RESULTS, result_from_code, result_from_name, result_name
from ..reconstruction import Reconstruction
from ..solve import AbstractStats
from ._files import atomic_write_npz as _atomic_write_npz
from ._files import atomic_write_text as _atomic_write_text
from ._files import (
    file_errors,
    read_text,
    require_file,
)

# --------------------------------------------------------------------------------------------------
# Reconstructions
# --------------------------------------------------------------------------------------------------

_ARRAY_FIELDS = ("rotations", "positions", "points", "depths", "M", "T", "singular_values", "Q")
_FORMAT_TAG = "sfm_jax.Reconstruction"
_FORMAT_VERSION = 1


def _result_names(result) -> np.ndarray:
    return np.asarray(result_name(result), dtype=object)


def _result_from(index) -> RESULTS:
    return result_from_code(index)


def _result_from_names(names) -> RESULTS:
    return result_from_name(names)


def _is_result(x) -> bool:
    return isinstance(x, type(RESULTS.successful))


def _flatten_module(obj, prefix: str, out: dict, meta: dict):
    """Store an eqx.Module's fields generically: arrays, scalars, strings, result codes, nested modules."""
    meta[prefix] = {"class": f"{type(obj).__module__}.{type(obj).__qualname__}", "fields": {}}
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        key = f"{prefix}.{field.name}"
        if value is None:
            meta[prefix]["fields"][field.name] = "none"
        elif _is_result(value):
            out[key] = np.asarray(value._value)
            meta[prefix]["fields"][field.name] = "result"
        elif isinstance(value, str):
            meta[prefix]["fields"][field.name] = {"str": value}
        elif isinstance(value, bool | int | float):
            meta[prefix]["fields"][field.name] = {"scalar": value}
        elif isinstance(value, eqx.Module):
            meta[prefix]["fields"][field.name] = "module"
            _flatten_module(value, key, out, meta)
        else:
            try:
                out[key] = np.asarray(value)
            except Exception:  # an object we cannot store
                meta[prefix]["fields"][field.name] = "none"
                continue
            meta[prefix]["fields"][field.name] = "array"


def _unflatten_module(prefix: str, arrays: dict, meta: dict) -> Any:
    """The stored module: an instance of the class named in the file (known only at run time)."""
    info = meta[prefix]
    values = {}
    for name, kind in info["fields"].items():
        key = f"{prefix}.{name}"
        if kind == "none":
            values[name] = None
        elif kind == "result":
            values[name] = _result_from(arrays[key])
        elif kind == "module":
            values[name] = _unflatten_module(key, arrays, meta)
        elif kind == "array":
            values[name] = jnp.asarray(arrays[key])
        elif isinstance(kind, dict) and "str" in kind:
            values[name] = kind["str"]
        elif isinstance(kind, dict) and "scalar" in kind:
            values[name] = kind["scalar"]
        else:
            raise ValueError(f"unknown stored field kind {kind!r} for {key}")
    cls = _import_class(info["class"])
    if cls is None:
        return _StoredStats(info["class"], values)
    obj = object.__new__(cls)
    for name, value in values.items():
        object.__setattr__(obj, name, value)
    for field in dataclasses.fields(cls):  # fields added since the file was written
        if field.name not in values:
            default = field.default if field.default is not dataclasses.MISSING else None
            object.__setattr__(obj, field.name, default)
    return obj


class _StoredStats(AbstractStats):
    """Stand-in for statistics whose class cannot be imported (or a bare array, ``value``, in older files).

    The stored fields are attributes: ``stats.rms``.
    """

    stored_class: str = eqx.field(static=True)
    """The qualified name of the class the file names."""
    values: dict[str, Any]
    """The stored fields by name."""

    def __getattr__(self, name: str) -> Any:
        values = self.__dict__.get("values", {})
        if name in values:
            return values[name]
        raise AttributeError(name)

    def summary(self) -> str:
        """One line: the stored class and its fields."""
        return f"stored {self.stored_class} ({', '.join(self.values)})"

    def __repr__(self):
        return f"StoredStats({self.stored_class})"


def _import_class(qualname: str):
    module, _, name = qualname.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None
    return cls if isinstance(cls, type) and dataclasses.is_dataclass(cls) else None


def _recon_to_arrays(recon: Reconstruction, prefix: str, out: dict, meta: dict):
    for name in _ARRAY_FIELDS:
        out[f"{prefix}{name}"] = np.asarray(getattr(recon, name))
    out[f"{prefix}result"] = np.asarray(recon.result._value)
    meta[f"{prefix}model"] = recon.model
    meta[f"{prefix}result_names"] = np.asarray(_result_names(recon.result)).tolist()
    if recon.stats is not None:
        if isinstance(recon.stats, eqx.Module):
            _flatten_module(recon.stats, f"{prefix}stats", out, meta)
        else:
            out[f"{prefix}stats"] = np.asarray(recon.stats)
    if recon.mirror is not None:
        meta[f"{prefix}has_mirror"] = True
        _recon_to_arrays(recon.mirror, f"{prefix}mirror.", out, meta)


def _recon_from_arrays(prefix: str, arrays: dict, meta: dict) -> Reconstruction:
    try:
        fields = {name: jnp.asarray(arrays[f"{prefix}{name}"]) for name in _ARRAY_FIELDS}
    except KeyError as err:
        raise ValueError(f"missing array {err.args[0]!r}") from None
    names = meta.get(f"{prefix}result_names")
    result = _result_from_names(names) if names is not None else _result_from(arrays[f"{prefix}result"])
    stats = None
    if f"{prefix}stats" in meta:
        stats = _unflatten_module(f"{prefix}stats", arrays, meta)
    elif f"{prefix}stats" in arrays:
        stats = _StoredStats("array", {"value": jnp.asarray(arrays[f"{prefix}stats"])})
    mirror = None
    if meta.get(f"{prefix}has_mirror"):
        mirror = _recon_from_arrays(f"{prefix}mirror.", arrays, meta)
    return Reconstruction(**fields, result=result, model=meta[f"{prefix}model"], mirror=mirror, stats=stats)


def _json_default(x):
    return x.tolist() if isinstance(x, np.ndarray) else str(x)


def save_reconstruction(
    path: str | os.PathLike[str], recon: Reconstruction, *, format: Literal["npz", "json"] | None = None
) -> Path:
    """Save a :class:`~sfm_jax.reconstruction.Reconstruction` (with mirror and stats) as NPZ or JSON.

    Args:
        path: destination; ``.npz`` or ``.json`` (or give ``format="npz"`` / ``"json"``).
        recon: the reconstruction (unbatched or batched: arrays are stored as they are).
        format: ``"npz"`` or ``"json"``.

    Every array field is stored at full precision (JSON floats are written with ``repr``, NaN as
    ``NaN``); ``result`` codes by name; ``model`` as text; ``stats`` field by field with its class name,
    rebuilt on load when that class can be imported.

    Returns:
        The path written.
    """
    path = Path(path)
    fmt = format or path.suffix.lower().lstrip(".")
    if fmt not in ("npz", "json"):
        raise ValueError(
            f"`save_reconstruction(path=...)` must end in .npz or .json (or pass format=); got {path}"
        )
    if not isinstance(recon, Reconstruction):
        raise ValueError(
            f"`save_reconstruction(recon=...)` must be a sfm_jax.Reconstruction; got {type(recon).__name__}"
        )
    arrays, meta = {}, {"format": _FORMAT_TAG, "version": _FORMAT_VERSION}
    _recon_to_arrays(recon, "", arrays, meta)
    if fmt == "npz":
        arrays["__meta__"] = np.asarray(json.dumps(meta))
        _atomic_write_npz(path, arrays)
    else:
        doc = {
            "meta": meta,
            "arrays": {k: {"dtype": str(v.dtype), "data": v.tolist()} for k, v in arrays.items()},
        }
        _atomic_write_text(path, json.dumps(doc, default=_json_default) + "\n")
    return path


@file_errors
def load_reconstruction(
    path: str | os.PathLike[str], *, format: Literal["npz", "json"] | None = None
) -> Reconstruction:
    """Load a reconstruction written by :func:`save_reconstruction` (NPZ or JSON).

    Raises:
        ValueError: naming the file when it is not a saved reconstruction or is incomplete.
    """
    path = Path(path)
    fmt = format or path.suffix.lower().lstrip(".")
    if fmt not in ("npz", "json"):
        raise ValueError(
            f"`load_reconstruction(path=...)` must end in .npz or .json (or pass format=); got {path}"
        )
    require_file(path)
    try:
        if fmt == "npz":
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
            meta = json.loads(str(arrays.pop("__meta__")))
        else:
            doc = json.loads(read_text(path))
            meta = doc["meta"]
            arrays = {k: np.asarray(v["data"], dtype=v["dtype"]) for k, v in doc["arrays"].items()}
    except (KeyError, ValueError, OSError, TypeError, AttributeError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a saved sfm_jax reconstruction ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT_TAG:
        tag = meta.get("format") if isinstance(meta, dict) else None
        raise ValueError(f"{path}: not a saved sfm_jax reconstruction (format tag {tag!r})")
    if any(np.asarray(a).dtype == np.float64 for a in arrays.values()):
        warn_float32_once("load_reconstruction")
    try:
        return _recon_from_arrays("", arrays, meta)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
