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

__all__ = ["RESULTS", "raise_if_failed"]


class RESULTS(eqx.Enumeration):
    """Outcome of a numerical routine. Compare with ``result == RESULTS.successful``."""

    successful = ""
    not_positive_definite = (
        "The metric matrix Q was not positive definite; the nearest positive semi-definite matrix was "
        "used. Noise, unmodelled perspective distortion, too little rotation or a planar object has "
        "overwhelmed the third singular value of W* (Poelman & Kanade 1997, section 4.3)."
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


def raise_if_failed(value, result: RESULTS, throw: bool):
    """Return ``value`` unchanged; if ``throw``, raise at run time when ``result`` is not successful.

    Works under ``jit`` (through ``eqx.error_if``); under ``vmap`` use ``throw=False`` and inspect
    ``result``.
    """
    if not throw:
        return value
    return result.error_if(value, result != RESULTS.successful)


def _any_failed(result: RESULTS) -> jnp.ndarray:
    return result != RESULTS.successful
