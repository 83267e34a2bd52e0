"""Readable text for result objects (``summary()`` and ``repr``): numbers with their units.

Private helpers shared by :class:`~sfm_jax.reconstruction.Reconstruction`,
:class:`~sfm_jax.SolverStats` and :class:`~sfm_jax.evaluation.Errors`. They look at concrete
values only; under tracing the objects fall back to equinox's field-by-field ``repr``.
"""

from __future__ import annotations

import numpy as np


def concrete(*values) -> bool:
    """True when every value is a concrete array (not a tracer) or a plain number."""
    import jax
    import jax.core

    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(values))


def num(x, fmt: str = ".3g") -> str:
    """A scalar as text; a batch as the mean of its finite entries (see :func:`batch_prefix`)."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0:
        return format(float(a), fmt)
    finite = a[np.isfinite(a)]
    return format(float(finite.mean()), fmt) if finite.size else "nan"


def batch_prefix(x) -> str:
    """``"mean of N: "`` for a batched value, else ``""``."""
    a = np.asarray(x)
    return f"mean of {a.size}: " if a.ndim else ""


def result_name(result) -> str:
    """The member name of a ``RESULTS`` value (batched: the counts of each name)."""
    from ._results import _names
    from ._results import result_name as _name

    idx = np.asarray(result._value)
    if idx.ndim == 0:
        return str(_name(result))
    names = _names()
    values, counts = np.unique(idx, return_counts=True)
    return ", ".join(f"{names[int(v)]} x{int(c)}" for v, c in zip(values, counts, strict=True))


def module_repr(obj, summary) -> str:
    """``ClassName(summary)`` when the values are concrete, else equinox's default repr."""
    import equinox as eqx

    if concrete(obj):
        try:
            return f"{type(obj).__name__}({summary()})"
        except Exception:  # noqa: BLE001 - a repr must not raise
            pass
    return eqx.tree_pformat(obj)
