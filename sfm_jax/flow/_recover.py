"""Structure and motion of a planar patch from its flow parameters (Kanatani 1987, sections 4 and 5)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, ScalarLike

from .._results import RESULTS, jit_throw, raise_if_failed
from ..runtime import uses_compilation_cache
from ._forward import eq23_from_ratios
from ._invariants import invariants
from ._safe import abs2, real_dtype, safe_csqrt, safe_div, safe_sqrt
from ._types import FlowParameters, PlanarMotion

__all__ = ["recover", "pseudo_orthographic", "bounds", "Bounds", "cubic_middle_root"]


class Bounds(eqx.Module):
    """The rough bounds of c' = c / (f + r) and omega_3 (Kanatani 1987, eq. 5.13).

    They follow from eq. (5.14): (omega_3, c') lies on the circle of centre (R/2, -T/2) and radius |S|/2.
    """

    c_min: jax.Array
    """-(|S| + T) / 2."""
    c_max: jax.Array
    """(|S| - T) / 2."""
    omega3_min: jax.Array
    """(R - |S|) / 2."""
    omega3_max: jax.Array
    """(R + |S|) / 2."""


@jax.jit
def bounds(params: FlowParameters) -> Bounds:
    """The bounds of eq. (5.13) on c' = c / (f + r) and omega_3 (rad/s) for flow parameters ``params``."""
    inv = invariants(params)
    s = safe_sqrt(abs2(inv.S))
    return Bounds(-(s + inv.T) / 2, (s - inv.T) / 2, (inv.R - s) / 2, (inv.R + s) / 2)


def _rate_scale(T, R, S, L):
    """A rate scale (1/s) of the flow for relative tolerances, not differentiated."""
    s2 = T * T + R * R + abs2(S) + abs2(L)
    dt = real_dtype(T)
    return jax.lax.stop_gradient(jnp.sqrt(s2) + jnp.finfo(dt).tiny ** 0.25)


def cubic_middle_root(
    b2: Float[ArrayLike, "*batch"], b1: Float[ArrayLike, "*batch"], b0: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Middle real root of x^3 + b2 x^2 + b1 x + b0 (three real roots assumed; eq. 5.11).

    Closed form (trigonometric, Viete) without gradient, then one Newton step that carries the gradient:
    at a root, the derivative of that step is the implicit-function derivative -dg/dtheta / g'(x), so
    gradients are exact and finite (zero where g' = 0, a double root). A preceding gradient-free Newton
    step polishes the closed form. If the cubic has only one real root (rounding at a double root), the
    real part of the trigonometric formula is used, which is the double root.
    """
    sg = jax.lax.stop_gradient
    b2, b1, b0 = jnp.broadcast_arrays(*(jnp.asarray(v) for v in (b2, b1, b0)))
    c2, c1, c0 = sg(b2), sg(b1), sg(b0)
    pp = c1 - c2 * c2 / 3
    qq = 2 * c2**3 / 27 - c2 * c1 / 3 + c0
    s = safe_sqrt(-pp / 3)
    s3 = s**3
    arg = safe_div(-qq, 2 * s3, small=s3 <= jnp.finfo(real_dtype(s)).tiny)
    phi = jnp.arccos(jnp.clip(arg, -1.0, 1.0)) / 3
    two_pi_3 = 2 * jnp.pi / 3
    roots = (
        2 * s[..., None] * jnp.cos(jnp.stack([phi, phi - two_pi_3, phi - 2 * two_pi_3], axis=-1))
        - c2[..., None] / 3
    )
    x = roots[..., 1]
    gap = jnp.minimum(jnp.abs(roots[..., 0] - x), jnp.abs(roots[..., 2] - x))

    def g(x, a2, a1, a0):
        return ((x + a2) * x + a1) * x + a0

    def gp(x, a2, a1):
        return (3 * x + 2 * a2) * x + a1

    step = safe_div(g(x, c2, c1, c0), gp(x, c2, c1))
    x = x - jnp.clip(step, -gap / 4, gap / 4)
    x = sg(x)
    step = safe_div(g(x, b2, b1, b0), gp(x, b2, b1))
    return x - jnp.clip(step, -sg(gap) / 4, sg(gap) / 4)


def _forward(x, f):
    """Eq. (2.3) in terms of x = (p, q, omega_1, omega_2, omega_3, a', b', c'), primes: / (f + r)."""
    p, q, w1, w2, w3, a, b, c = (x[i] for i in range(8))
    return jnp.stack(eq23_from_ratios(p, q, w1, w2, w3, a, b, c, f))


def _solve_small(J, r):
    """Solve J x = r (n x n, small, static n) by unrolled Gaussian elimination with partial pivoting.

    Elementwise operations only (no LAPACK call), so it batches cheaply under vmap. Singular systems give
    non-finite or huge steps, which the caller rejects.
    """
    n = J.shape[-1]
    M = jnp.concatenate([J, r[:, None]], axis=1)
    rows = jnp.arange(n)
    for k in range(n):
        piv = jnp.argmax(jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0))
        rk, rp = M[k], M[piv]
        M = M.at[k].set(rp).at[piv].set(rk)
        M = M.at[k].set(M[k] / M[k, k])
        factor = jnp.where(rows == k, 0.0, M[:, k])
        M = M - factor[:, None] * M[k][None, :]
    return M[:, n]


def _polish(x, theta, f, sep, iterations: int = 2):
    """Newton steps on eq. (2.3) from the closed form (values only; no gradient flows through).

    A step is kept only if it is finite and shorter than a quarter of the distance ``sep`` between the two
    solutions, so that it can never jump to the twin; degenerate (singular) systems keep the closed form.
    """
    sg = jax.lax.stop_gradient
    x, theta, f, sep = sg(x), sg(theta), sg(f), sg(sep)
    for _ in range(iterations):
        r = _forward(x, f) - theta
        J = jax.jacfwd(_forward)(x, f)
        dx = _solve_small(J, r)
        ok = jnp.all(jnp.isfinite(dx)) & (jnp.max(jnp.abs(dx)) < sep / 4)
        x = jnp.where(ok, x - jnp.where(ok, dx, 0.0), x)
    return x


def _tolerance(dtype, value):
    return float(jnp.finfo(dtype).eps) ** 0.5 if value is None else value


def _finite_params(params: FlowParameters):
    return jnp.all(jnp.isfinite(params.as_array()), axis=-1)


@jit_throw()
def pseudo_orthographic(
    params: FlowParameters, focal: ScalarLike, *, rtol: ScalarLike | None = None, throw: bool = True
) -> PlanarMotion:
    """The unique pseudo-orthographic solution (Kanatani 1987, Theorem 1, eqs. 4.6-4.7).

    P = S / (fK - U0/f), W = i f K, omega_3 = (R + Im[S e^{-2 i alpha}]) / 2,
    c / (f + r) = (Re[S e^{-2 i alpha}] - T) / 2 with alpha = arg(fK - U0/f). (The OCR'd eq. 4.6.5 reads
    (T - Re[...]) / 2; the sign above follows from eqs. 4.4.2 and 4.9 and is checked against the forward
    model eq. 2.5.) P = p + i q, W = omega_1 + i omega_2 (eq. 3.9).

    Args:
        params: scalar :class:`FlowParameters` (vmap for batches).
        focal: focal length f.
        rtol: relative tolerance (to the flow's rate scale) below which |S| and |fK - U0/f| count as zero;
            default sqrt(eps).
        throw: raise at run time unless the result is successful (``False``: read ``result``; under
            ``vmap`` and in studies).

    Returns:
        A :class:`PlanarMotion` without leading axis. ``result`` is ``uninformative`` when S = 0 and
        fK = U0/f (footnote 7; p, q set to 0), ``degenerate`` when only fK = U0/f (the gradient is infinite;
        p, q set to 0), ``nonfinite`` for non-finite input.
    """
    inv = invariants(params)
    dt = real_dtype(inv.T)
    tol = _tolerance(dt, rtol)
    f = jnp.asarray(focal, dtype=dt)
    L = f * inv.K - inv.U0 / f
    scale = _rate_scale(inv.T, inv.R, inv.S, L)
    L_small = abs2(L) <= (tol * scale) ** 2
    S_small = abs2(inv.S) <= (tol * scale) ** 2
    P = safe_div(inv.S, L, small=L_small)
    W = 1j * f * inv.K
    Se = safe_div(inv.S * jnp.conj(L) ** 2, abs2(L), small=L_small)  # S e^{-2 i alpha}
    omega3 = (inv.R + jnp.imag(Se)) / 2
    cprime = (jnp.real(Se) - inv.T) / 2
    ratio = jnp.stack([jnp.real(inv.U0) / f, jnp.imag(inv.U0) / f, cprime], axis=-1)
    omega = jnp.stack([jnp.real(W), jnp.imag(W), omega3], axis=-1)
    result = RESULTS.where(L_small, RESULTS.degenerate, RESULTS.successful)
    result = RESULTS.where(L_small & S_small, RESULTS.uninformative, result)
    result = RESULTS.where(_finite_params(params) & jnp.isfinite(f), result, RESULTS.nonfinite)
    out = PlanarMotion(
        p=jnp.real(P),
        q=jnp.imag(P),
        omega=omega,
        translation_ratio=ratio,
        pseudo_orthographic_index=jnp.zeros(jnp.shape(inv.T), jnp.int32),
        result=result,
    )
    return raise_if_failed(out, result, throw)


@uses_compilation_cache
@jit_throw(result_of=lambda out: _worst(out.result))
def recover(
    params: FlowParameters,
    focal: ScalarLike,
    *,
    lemma1_rtol: ScalarLike | None = None,
    rtol: ScalarLike | None = None,
    throw: bool = True,
) -> PlanarMotion:
    """Both perspective solutions of a planar flow (Kanatani 1987, Lemma 1 and Theorem 2).

    With L = fK - U0/f (eq. 5.6), c' = c / (f + r) is the middle real root of the cubic (eq. 5.11, with the
    conjugate S* of errata.md)

        X^3 + T X^2 + (T^2 - |S|^2 - |L|^2) X / 4 + (Re[L^2 S*] - T |L|^2) / 8 = 0,

    which always has three real roots when L != 0 (the true root is where both sides of eq. 5.9.2 agree;
    the two roots added by squaring lie outside it). Then c'P and -iW' (W' = W - i U0 / f) are the two roots
    of X^2 - L X + c'S = 0 (eq. 5.5), in the two orders; in cancellation-free form, with
    s = sqrt(L^2 - 4 c'S) on the branch nearest L,

        solution 0: P = 2 S / (L + s),        W' = i (L + s) / 2,
        solution 1: P = (L + s) / (2 c'),     W' = 2 i c' S / (L + s),

    and omega_3 = (R + Re[P W'^*]) / 2 (the real part of eq. 5.2.2, errata.md). Solution 0 is the one that
    stays finite as c' -> 0, where it becomes Lemma 1's solution (eq. 5.4); solution 1's gradient diverges
    there. Lemma 1's test Re[S e^{-2 i alpha}] = T (eq. 5.3) is applied with tolerance ``lemma1_rtol``:
    when it holds, c' = 0, solution 1 repeats solution 0 and carries ``RESULTS.no_second_solution``.

    ``pseudo_orthographic_index`` is the solution whose gradient P is nearest Theorem 1's (the paper's
    choice of the "true" one, Example 2); it is usually 0.

    Args:
        params: scalar :class:`FlowParameters` (vmap for batches).
        focal: focal length f.
        lemma1_rtol: tolerance of Lemma 1's c' = 0 test, relative to the flow's rate scale
            sqrt(T^2 + R^2 + |S|^2 + |L|^2); default sqrt(eps).
        rtol: relative tolerance for the degenerate cases; default sqrt(eps).
        throw: raise at run time when the pseudo-orthographic solution, or the other one (unless it is
            merely ``no_second_solution``), is not successful (``False``: read ``result``).

    Returns:
        A :class:`PlanarMotion` with a leading axis of 2 on every field. ``result`` per solution:
        ``uninformative`` (S = 0, fK = U0/f and T = 0: footnote 10; the values are the fronto-parallel
        P = 0), ``degenerate`` (a gradient is infinite: values set to 0), ``no_second_solution`` (above),
        ``nonfinite``. Never NaN when the input is finite.
    """
    inv = invariants(params)
    U0, T, R, S, K = inv.U0, inv.T, inv.R, inv.S, inv.K
    dt = real_dtype(T)
    tol1 = _tolerance(dt, lemma1_rtol)
    tol = _tolerance(dt, rtol)
    f = jnp.asarray(focal, dtype=dt)
    L = f * K - U0 / f  # eq. (5.6)
    scale = _rate_scale(T, R, S, L)
    absL2 = abs2(L)
    absS2 = abs2(S)
    L_small = absL2 <= (tol * scale) ** 2
    S_small = absS2 <= (tol * scale) ** 2
    T_small = jnp.abs(T) <= tol * scale

    # Lemma 1 (eq. 5.3): c' = 0 iff Re[S e^{-2 i alpha}] = T.
    Se = safe_div(S * jnp.conj(L) ** 2, absL2, small=L_small)
    lemma1 = (jnp.abs(jnp.real(Se) - T) <= 2 * tol1 * scale) & ~L_small

    # Theorem 2: middle root of the cubic (eq. 5.11 with S*), in units of the rate scale.
    t = T / scale
    l2 = absL2 / scale**2
    b2 = t
    b1 = (t * t - absS2 / scale**2 - l2) / 4
    b0 = (jnp.real(L * L * jnp.conj(S)) / scale**3 - t * l2) / 8
    cprime = jnp.where(lemma1, jnp.zeros_like(T), scale * cubic_middle_root(b2, b1, b0))

    root = safe_csqrt(L * L - 4 * cprime * S)
    root = jnp.where(jnp.real(root * jnp.conj(L)) < 0, -root, root)
    Ls = L + root
    Ls_small = abs2(Ls) <= (tol * scale) ** 2
    P0 = safe_div(2 * S, Ls, small=Ls_small)
    Wp0 = 1j * Ls / 2
    c_zero = lemma1 | (cprime == 0)
    P1 = jnp.where(c_zero, P0, safe_div(Ls, 2 * cprime, small=c_zero))
    Wp1 = jnp.where(c_zero, Wp0, safe_div(2j * cprime * S, Ls, small=Ls_small))

    def one(P, Wp):
        W = Wp + 1j * U0 / f
        omega3 = (R + jnp.real(P * jnp.conj(Wp))) / 2
        return jnp.real(P), jnp.imag(P), jnp.stack([jnp.real(W), jnp.imag(W), omega3], axis=-1)

    p0, q0, w0 = one(P0, Wp0)
    p1, q1, w1 = one(P1, Wp1)
    ratio = jnp.stack([jnp.real(U0) / f, jnp.imag(U0) / f, cprime], axis=-1)

    # Newton polish on eq. (2.3) itself: near coincident solutions the closed form loses accuracy like
    # eps / sep^3 (the cubic's root is then nearly double); two Newton steps bring it to eps / sep.
    x0 = jnp.concatenate([jnp.stack([p0, q0]), w0, ratio])
    x1 = jnp.concatenate([jnp.stack([p1, q1]), w1, ratio])
    sep = jnp.max(jnp.abs(x0 - x1))
    sep = jnp.where(c_zero, jnp.inf, sep)
    theta = params.as_array()
    x0 = x0 + jax.lax.stop_gradient(_polish(x0, theta, f, sep) - x0)
    x1 = x1 + jax.lax.stop_gradient(_polish(x1, theta, f, sep) - x1)
    p0, q0, w0 = x0[0], x0[1], x0[2:5]
    p1, q1, w1 = x1[0], x1[1], x1[2:5]

    P_t1 = safe_div(S, L, small=L_small)  # Theorem 1's gradient
    index = jnp.where(abs2(P1 - P_t1) < abs2(P0 - P_t1), 1, 0).astype(jnp.int32)

    finite = _finite_params(params) & jnp.isfinite(f)
    uninformative = S_small & L_small & T_small
    degenerate = Ls_small & ~S_small  # P of solution 0 infinite (and W' of solution 1)
    res0 = RESULTS.where(degenerate, RESULTS.degenerate, RESULTS.successful)
    res1 = RESULTS.where(c_zero & ~degenerate, RESULTS.no_second_solution, res0)
    res0 = RESULTS.where(uninformative, RESULTS.uninformative, res0)
    res1 = RESULTS.where(uninformative, RESULTS.uninformative, res1)
    res0 = RESULTS.where(finite, res0, RESULTS.nonfinite)
    res1 = RESULTS.where(finite, res1, RESULTS.nonfinite)

    def stack(a, b):
        return jnp.stack([a, b], axis=0)

    out = PlanarMotion(
        p=stack(p0, p1),
        q=stack(q0, q1),
        omega=stack(w0, w1),
        translation_ratio=stack(x0[5:], x1[5:]),
        pseudo_orthographic_index=stack(index, index),
        result=jax.tree.map(stack, res0, res1),
    )
    if throw:
        out = raise_if_failed(out, _worst(out.result), True)
    return out


def _worst(result):
    """The code ``recover(throw=True)`` raises on: the first solution's, else a harmful second one's."""
    res0 = jax.tree.map(lambda x: x[0], result)
    res1 = jax.tree.map(lambda x: x[1], result)
    first_bad = res0 != RESULTS.successful
    other = RESULTS.where(res1 == RESULTS.no_second_solution, RESULTS.successful, res1)
    return RESULTS.where(first_bad, res0, other)
