"""Result codes shared by every solver in sfm_jax.

Numerical outcomes (a metric matrix that is not positive definite, a rank-deficient measurement matrix,
a solver that did not converge, degenerate data) are not exceptions: they are reported in a ``result``
field of type :class:`RESULTS` on every result object, so that Monte Carlo studies can count them under
``jax.vmap``. Functions that take ``throw=True`` raise (through ``eqx.error_if``) when the result is not
``RESULTS.successful``; the message is the member's text below.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RESULTS", "raise_if_failed", "ResultError", "jit_throw", "SOFT_FAILURES", "is_hard_failure",
    "result_from_code", "result_from_name", "result_name", "from_optimistix",
]


class _ResultsMeta(type(eqx.Enumeration)):
    """Enumeration metaclass whose ``RESULTS[item]`` (hence ``repr(item)``) starts with the member's name.

    equinox prints an item as ``RESULTS<message>``, so success printed as an empty ``RESULTS<>``; here it is
    ``RESULTS<successful>`` and a failure ``RESULTS<rank_deficient: The registered ...>`` (batched items
    show the names only). The messages raised by ``throw=True`` are unchanged.
    """

    _index_to_message: list[str]  # set on each enumeration class by equinox's metaclass

    def __getitem__(cls, item) -> str:
        import numpy as np

        text = super().__getitem__(item)
        value = item._value
        if text in ("traced", "unknown") or not isinstance(value, np.ndarray | jnp.ndarray):
            return text
        names = _names()
        idx = np.asarray(value)
        if idx.ndim:
            return str(np.vectorize(lambda i: names[int(i)])(idx))
        message = cls._index_to_message[int(idx)]
        return names[int(idx)] + (f": {message}" if message else "")


class RESULTS(eqx.Enumeration, metaclass=_ResultsMeta):
    """Outcome of a numerical routine. Compare with ``result == RESULTS.successful``."""

    successful = ""
    not_positive_definite = (
        "The metric matrix Q was not positive definite; the nearest positive semi-definite matrix was "
        "used. Noise, unmodelled perspective distortion, too little rotation or a planar object has "
        "overwhelmed the third singular value of W* (Poelman & Kanade 1997, section 4.3), or the tracks are "
        "in pixels instead of normalized coordinates (sj.normalize_tracks)."
    )
    rank_deficient = (
        "The registered measurement matrix W* has numerical rank below 3: the points are planar or "
        "collinear, or the motion is degenerate. Shape and motion are not determined; see "
        "sfm_jax.uniqueness.analyze."
    )
    not_unique = (
        "The data do not determine shape and motion up to the mirror pair (Hu & Ahuja 1994): rank W = 3 "
        "but rank D < 6, e.g. only two distinct views. See sfm_jax.uniqueness.analyze."
    )
    not_converged = "The iterative solver reached its step limit before its tolerance was met."
    stagnated = (
        "The damped iterative solver found no step that lowers the cost (damping at its cap): a stationary "
        "point to rounding, a local minimum or a plateau, not certified by the relative-decrease test."
    )
    nonfinite = "A non-finite value (NaN or inf) appeared in the input or during the solve."
    behind_camera = "A point lies behind (or at) a camera's focal point: the perspective model is invalid."
    insufficient_data = (
        "Too few observations: a frame or point has fewer observations than it has unknowns."
    )
    degenerate = "The input is degenerate: the quantity asked for is not determined by the data."
    uninformative = (
        "The flow is uninformative: S = 0 and fK = U0/f (Kanatani 1987, footnote 10); the plane's "
        "orientation is not determined."
    )
    no_second_solution = (
        "c/(f+r) = 0 within tolerance (Kanatani 1987, Lemma 1): the perspective flow solution is unique; "
        "the second entry repeats the first (the spurious twin has an infinite gradient)."
    )
    not_rigid = (
        "The planar patches share no common rotation or are not adjacent (Kanatani 1987, section 6): "
        "they are not images of one rigidly moving object."
    )
    collapsed = (
        "The solution is degenerate: the points collapsed onto one (no spread, no depth relief) or the "
        "cameras do not move; a small reprojection error is then no evidence of a fit."
    )
    bad_init = (
        "refine was started from a reconstruction that had failed hard (rank deficient, non-finite, "
        "insufficient data or degenerate); its refinement would mean nothing. Fix the input, or pass "
        "refine(..., force=True) to refine it anyway."
    )


def _failed_codes(result: RESULTS) -> np.ndarray:
    """The integer codes of the failed entries of a concrete (scalar or batched) result, in order."""
    codes = np.ravel(np.asarray(result._value))
    return codes[codes != RESULTS.successful._value.item()]


class ResultError(RuntimeError):
    """Raised by ``throw=True`` calls made outside a user's ``jit``: the message is the result's text.

    Under a user's ``jax.jit`` the check happens at run time through ``eqx.error_if`` instead (then JAX
    wraps the same message in its runtime error).
    """

    def __init__(self, result: RESULTS, where: str = ""):
        import numpy as np

        idx = np.asarray(result._value)
        failed = _failed_codes(result)
        first = int(failed[0]) if failed.size else 0
        name = _names()[first]
        message = RESULTS._index_to_message[first]
        text = message + f" (RESULTS.{name}" + (f", from {where})" if where else ")")
        if idx.ndim and failed.size > 1:
            text += f"; {failed.size} of {idx.size} batch entries failed"
        super().__init__(text)
        self.result = result
        self.name = name


def _is_traced(tree) -> bool:
    import jax
    import jax.core

    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


def raise_if_failed(value, result: RESULTS, throw: bool | None, where: str = ""):
    """Return ``value`` unchanged; if ``throw``, raise when ``result`` is not successful.

    With a concrete ``result`` (the call is not under a user's ``jit`` or ``vmap``) this checks on the
    host and raises a plain :class:`ResultError` whose message is the result's text. Under tracing it
    raises at run time through ``eqx.error_if``; under ``vmap`` use ``throw=False`` and inspect
    ``result``.
    """
    if not throw:
        return value
    if not _is_traced(result):
        import numpy as np

        if np.any(np.asarray(result._value) != RESULTS.successful._value.item()):
            raise ResultError(result, where)
        return value
    return result.error_if(value, result != RESULTS.successful)


def jit_throw(result_of=None, static_argnames=()):
    """``jax.jit`` a function with a static ``throw`` keyword, raising :class:`ResultError` when eager.

    The returned wrapper runs the compiled function with ``throw=False`` when its inputs are concrete and
    then checks ``result_of(output)`` (default ``output.result``) on the host, so that a failure is one
    plain exception instead of JAX's ``INTERNAL: CpuCallback error``; under a user's ``jit`` it passes
    ``throw`` through (``eqx.error_if``).
    """
    import functools
    import inspect

    import jax

    from ._program_cache import CachedProgram

    def deco(fn):
        jitted = jax.jit(fn, static_argnames=("throw", *static_argnames))
        # stored with the compilation cache: a new process loads it instead of tracing (sfm_jax.runtime)
        program = CachedProgram(jitted, fn, static_argnames=("throw", *static_argnames))
        default = inspect.signature(fn).parameters["throw"].default
        get = result_of or (lambda out: out.result)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            throw = kwargs.pop("throw", default)
            traced = _is_traced((args, kwargs))
            if not throw or traced:
                return program(*args, throw=throw, **kwargs)
            out = program(*args, throw=False, **kwargs)
            return raise_if_failed(out, get(out), True, where=fn.__name__)

        # the AOT entry point of the compiled function (`fn.lower(...).compile()`), as on a jax.jit object
        setattr(wrapper, "lower", jitted.lower)  # noqa: B010 (an attribute functools.wraps does not declare)
        return wrapper

    return deco


def _any_failed(result: RESULTS) -> jnp.ndarray:
    return result != RESULTS.successful


# Code <-> name: the one place that reads equinox's private enumeration tables.


def _names() -> tuple[str, ...]:
    """Member names of :class:`RESULTS` ordered by integer code."""
    items = RESULTS._name_to_item
    return tuple(sorted(items, key=lambda n: int(items[n]._value)))


def result_name(result) -> str | np.ndarray:
    """The member name(s) (``"successful"``, ``"not_converged"``, ...) of a result.

    Args:
        result: a :class:`RESULTS` (scalar or batched, e.g. from ``jax.vmap``) or integer codes.

    Returns:
        A ``str`` for a scalar result, else a string array of the same shape.
    """
    codes = np.asarray(result._value if isinstance(result, RESULTS) else result).astype(int)
    names = _names()
    if np.any((codes < 0) | (codes >= len(names))):
        raise ValueError(f"`result_name(result=...)` codes must lie in 0..{len(names) - 1}; got {codes}")
    if codes.ndim == 0:
        return names[int(codes)]
    return np.array(names, dtype=object)[codes].astype(str)


def result_from_code(code) -> RESULTS:
    """The :class:`RESULTS` holding integer code(s) ``code`` (any shape)."""
    codes = np.asarray(code, dtype=np.int32)
    n = len(_names())
    if np.any((codes < 0) | (codes >= n)):
        raise ValueError(f"`result_from_code(code=...)` must lie in 0..{n - 1}; got {codes}")
    return eqx.tree_at(lambda r: r._value, RESULTS.successful, jnp.asarray(codes))


def result_from_name(name) -> RESULTS:
    """The :class:`RESULTS` for member name(s) ``name`` (a string or an array of strings)."""
    table = {n: i for i, n in enumerate(_names())}
    arr = np.asarray(name, dtype=object)
    try:
        codes = np.vectorize(lambda s: table[str(s)], otypes=[np.int32])(arr) if arr.ndim else table[str(arr)]
    except KeyError as err:
        raise ValueError(
            f"`result_from_name(name=...)` must be a RESULTS member name {sorted(table)}; got {err.args[0]!r}"
        ) from None
    return result_from_code(codes)


_FROM_OPTIMISTIX = {
    "max_steps_reached": "not_converged",
    "nonlinear_max_steps_reached": "not_converged",
    "nonlinear_divergence": "stagnated",
    "stagnation": "stagnated",
    "singular": "degenerate",
    "breakdown": "degenerate",
    "conlim": "degenerate",
    "nonfinite_input": "nonfinite",
    "nonfinite": "nonfinite",
}
"""optimistix / lineax code name -> the :class:`RESULTS` member that reports it (:func:`from_optimistix`)."""


def from_optimistix(result) -> RESULTS:
    """The :class:`RESULTS` code for an ``optimistix.RESULTS`` (jit- and vmap-able).

    Keeps the underlying solver's failure instead of one catch-all: a step limit is ``not_converged``, a
    diverging or stagnating solve ``stagnated``, a singular linear solve ``degenerate``, a non-finite value
    ``nonfinite`` (table :data:`_FROM_OPTIMISTIX`); ``successful`` stays ``successful`` and any code
    optimistix adds later reads ``not_converged``.
    """
    import optimistix as optx

    out = RESULTS.where(result == optx.RESULTS.successful, RESULTS.successful, RESULTS.not_converged)
    for theirs, ours in _FROM_OPTIMISTIX.items():
        item = getattr(optx.RESULTS, theirs, None)  # a name an older optimistix lacks is skipped
        if item is not None:
            out = RESULTS.where(result == item, getattr(RESULTS, ours), out)
    return out


SOFT_FAILURES = ("not_positive_definite", "not_unique", "not_converged", "no_second_solution")
"""Codes that are warnings, not failures: the result is usable and a later step may repair it (a
corrected Q, the mirror ambiguity, a step limit, the repeated flow twin). Every other code but
``successful`` is a hard failure (rank deficient, non-finite, insufficient data, degenerate or collapsed
solutions, ...): nothing computed from it should be trusted."""


def is_hard_failure(result: RESULTS) -> jnp.ndarray:
    """Bool array: ``result`` is neither ``successful`` nor one of :data:`SOFT_FAILURES` (jit-able)."""
    soft = result == RESULTS.successful
    for name in SOFT_FAILURES:
        soft = soft | (result == getattr(RESULTS, name))
    return ~soft
