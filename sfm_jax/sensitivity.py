"""First-order noise sensitivity of any pipeline by automatic differentiation.

For image noise that is independent, isotropic and Gaussian with standard deviation sigma on every
observed coordinate, a differentiable pipeline ``y = fn(tracks)`` has, to first order,

    Cov[y] = sigma^2 J J^T,       J = d y / d tracks  (evaluated at the given tracks),

restricted to the observed coordinates when a ``mask`` is given. :func:`covariance` builds J with
``jax.jacrev`` or ``jax.jacfwd``, whichever is cheaper for the sizes at hand (one reverse pass per output
or one forward pass per input coordinate; forward passes are cheaper to compile, so reverse mode is used
only for outputs much smaller than the input), so the covariance flows through everything the
pipeline does: the SVD of the factorization, the metric solve, the non-linear motion fit and the
perspective refiner (whose solution is differentiated implicitly by optimistix).

The gauge
---------
Shape and motion are only defined up to a similarity (and the mirror). Outputs must be compared in one
gauge, else the covariance measures the arbitrary choice of world frame. sfm_jax uses the
*first-frame-aligned, scale-fixed* gauge: world origin at the points' centroid, world axes equal to the
first camera's axes (``R_1 = I``) and first-frame depth ``z_1 = 1`` (:mod:`sfm_jax.gauge`).
:func:`gauge_fixed` (the same function as :func:`sfm_jax.gauge.gauge_fixed`) moves any
:class:`~sfm_jax.Reconstruction` into it. When ``fn`` returns a ``Reconstruction``, :func:`covariance`
applies :func:`gauge_fixed` automatically and then summarises it as a :class:`ReconstructionSummary`
(rotation vectors, positions, points, depths), so that the covariance is over minimal, gauge-fixed
parameters (the rotation vector of frame 1 and the first depth have zero variance by construction). A
pipeline returning anything else is used as is: apply :func:`gauge_fixed` inside ``fn`` if it returns
quantities derived from a reconstruction.

Only inexact (floating) array leaves of the output are differentiated; integer leaves (``result`` codes)
and static fields are dropped.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

from ._checks import as_key, check_mask, check_weights
from .gauge import gauge_fixed as gauge_fixed
from .reconstruction import Reconstruction
from .rotations import axis_angle_from_rotation
from .runtime import uses_compilation_cache

__all__ = [
    "Covariance",
    "ReconstructionSummary",
    "covariance",
    "gauge_fixed",
    "monte_carlo",
    "noise_gain",
    "summarize",
]


class ReconstructionSummary(eqx.Module):
    """Minimal gauge-fixed parameters of a reconstruction, the outputs :func:`covariance` uses by default."""

    rotations: jax.Array
    """``(F, 3)`` rotation vectors (axis times angle, radians) of R_f in the first-frame gauge (R_1 = I, so
    the first row is zero)."""
    positions: jax.Array
    """``(F, 3)`` focal points t_f in world coordinates (first-frame axes, centroid origin, z_1 = 1)."""
    points: jax.Array
    """``(P, 3)`` world points s_p in the same gauge."""
    depths: jax.Array
    """``(F,)`` centroid depths z_f = -t_f . k_f (z_1 = 1)."""


class Covariance(eqx.Module):
    """First-order (or Monte Carlo) covariance of the flattened output of a pipeline.

    The output pytree is flattened in ``jax.flatten_util.ravel_pytree`` order (inexact leaves only);
    :meth:`unravel` maps any flat vector back to the pytree, so ``cov.unravel(jnp.diag(cov.matrix))`` is
    the pytree of variances (also :meth:`variance`, :meth:`std`).
    """

    matrix: jax.Array
    """``(n, n)`` covariance of the flattened outputs."""
    mean: Any
    """The outputs at the linearisation point (``fn(tracks)`` for :func:`covariance`; the sample mean for
    :func:`monte_carlo`), as a pytree of the inexact leaves."""
    noise: jax.Array
    """The noise standard deviation used (normalized image units)."""
    unravel_fn: Callable = eqx.field(static=True)
    """Maps a flat ``(n,)`` vector to the output pytree."""

    def _unravel_batched(self, flat: jax.Array) -> Any:
        f = self.unravel_fn
        for _ in range(flat.ndim - 1):  # batched covariances (from jax.vmap): map over leading axes
            f = jax.vmap(f)
        return f(flat)

    def unravel(self, flat: jax.Array) -> Any:
        """The output pytree holding the entries of the flat vector ``flat`` ``(..., n)``."""
        return self._unravel_batched(flat)

    def variance(self) -> Any:
        """Per-output variances, as a pytree shaped like the output (with any leading batch axes)."""
        return self._unravel_batched(jnp.diagonal(self.matrix, axis1=-2, axis2=-1))

    def std(self) -> Any:
        """Per-output standard deviations, as a pytree shaped like the output."""
        return self._unravel_batched(jnp.sqrt(jnp.clip(jnp.diagonal(self.matrix, axis1=-2, axis2=-1), 0.0)))

    def trace(self, select: Callable[[Any], Any] | None = None) -> jax.Array:
        """Total variance; ``select`` picks a sub-pytree of the variances, e.g. ``lambda v: v.points``.

        For a batched covariance (leading axes from ``jax.vmap``), one total per batch entry.
        """
        var = self.variance()
        if select is not None:
            var = select(var)
        b = self.matrix.ndim - 2
        leaves = jax.tree_util.tree_leaves(var)
        return sum(
            (jnp.sum(leaf.reshape(leaf.shape[:b] + (-1,)), axis=-1) for leaf in leaves),
            start=jnp.zeros(self.matrix.shape[:b], self.matrix.dtype),
        )


def summarize(reconstruction: Reconstruction) -> ReconstructionSummary:
    """Gauge-fix a reconstruction (:func:`gauge_fixed`) and reduce it to minimal parameters.

    Returns:
        A :class:`ReconstructionSummary` (rotation vectors, positions, points, depths).
    """
    rec = gauge_fixed(reconstruction)
    return ReconstructionSummary(
        rotations=jax.vmap(axis_angle_from_rotation)(rec.rotations),
        positions=rec.positions,
        points=rec.points,
        depths=rec.depths,
    )


def _prepare(fn: Callable[[jax.Array], Any]) -> Callable[[jax.Array], Any]:
    """``fn`` with Reconstruction outputs summarised and non-inexact leaves dropped."""

    def wrapped(tracks):
        out = fn(tracks)
        if isinstance(out, Reconstruction):
            out = summarize(out)
        return eqx.filter(out, eqx.is_inexact_array)

    return wrapped


def _check_tracks(name: str, tracks) -> jax.Array:
    tracks = jnp.asarray(tracks)
    if tracks.ndim != 3 or tracks.shape[-1] != 2:
        raise ValueError(f"`{name}(tracks=...)` must have shape (F, P, 2); got {tracks.shape}")
    if not jnp.issubdtype(tracks.dtype, jnp.floating):
        tracks = tracks.astype(jnp.result_type(float))
    return tracks


def _noise_std(name: str, tracks: jax.Array, noise, mask, weights=None) -> tuple[jax.Array, jax.Array]:
    """Per-coordinate noise standard deviation ``(F, P, 2)`` where observed and finite, 0 elsewhere.

    Also returns the noise standard deviation as given (``noise``, or ``1 / sqrt(weights)`` with 0 where a
    weight is 0) for :attr:`Covariance.noise`.
    """
    F, P, _ = tracks.shape
    if (noise is None) == (weights is None):
        raise ValueError(
            f"`{name}(noise=..., weights=...)` takes exactly one of them (noise: standard deviations, "
            f"weights: inverse variances); got {'both' if noise is not None else 'neither'}"
        )
    if weights is not None:
        w = check_weights(name, weights, None, tracks.dtype)
        ok = w > 0
        noise = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, w, 1.0)), 0.0)
        name_noise = "weights"
    else:
        name_noise = "noise"
    noise = jnp.asarray(noise, dtype=tracks.dtype)
    if noise.ndim == 0:
        std = jnp.full((F, P, 2), noise, dtype=tracks.dtype)
    elif noise.shape == (F, P):
        std = jnp.broadcast_to(noise[:, :, None], (F, P, 2))
    elif noise.shape == (F, P, 2):
        std = noise
    else:
        raise ValueError(
            f"`{name}({name_noise}=...)` must be a scalar or have shape {(F, P)} or {(F, P, 2)}; "
            f"got {noise.shape}"
        )
    if mask is not None:
        std = jnp.where(check_mask(name, mask, (F, P))[:, :, None], std, jnp.zeros_like(std))
    std = jnp.where(jnp.isfinite(tracks), std, jnp.zeros_like(std))  # the mask means "observed and finite"
    return std, noise

JacobianMode = Literal["auto", "fwd", "rev"]
"""How the Jacobian is taken: forward mode, reverse mode, or chosen by the output size (``"auto"``)."""

_REV_RATIO = 16
"""``mode="auto"`` uses reverse mode only when the output is at least this many times smaller than the
input: forward mode compiles faster through ``factorize`` than reverse mode, and its extra passes are
cheap at these sizes."""


_PROGRAMS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Jitted programs per user function (held weakly: the entries die with the function), then per key."""


def _cached_program(fn: Callable, key, build: Callable[[Callable[[], Callable]], Callable]) -> Callable:
    """``build(get_fn)``, cached per ``fn`` object and ``key``.

    The program reaches ``fn`` through ``get_fn()`` (a weak reference), so the cache never keeps a user
    function (or its closure) alive. Functions that cannot be weakly referenced are not cached.
    """
    try:
        ref = weakref.ref(fn)
        programs = _PROGRAMS.setdefault(fn, {})
    except TypeError:
        return build(lambda: fn)

    def get_fn() -> Callable:
        f = ref()
        if f is None:  # unreachable: the cache entry, and so the program, dies with the function
            raise RuntimeError("the function of a cached sensitivity program was garbage-collected")
        return f
    if key not in programs:
        programs[key] = build(get_fn)
    return programs[key]


def _jacobian_program(fn: Callable[[jax.Array], Any], mode: JacobianMode):
    """The jitted ``tracks -> (J, flat outputs)`` for ``fn``, cached per ``fn`` object.

    Calling :func:`covariance` again with the same ``fn`` and shapes reuses the compiled program.
    """
    return _cached_program(fn, ("jacobian", mode), lambda get_fn: _build_jacobian_program(get_fn, mode))


def _build_jacobian_program(get_fn, mode: JacobianMode):
    def program(tracks):
        g = _prepare(get_fn())
        flat = tracks.reshape(-1)

        def h(v):
            y = ravel_pytree(g(v.reshape(tracks.shape)))[0]
            return y, y

        if mode == "rev":
            return jax.jacrev(h, has_aux=True)(flat)
        return jax.jacfwd(h, has_aux=True)(flat)

    return jax.jit(program)


def _jacobian(fn: Callable[[jax.Array], Any], tracks: jax.Array, n_out: int, mode: JacobianMode):
    """Dense Jacobian ``(n_out, tracks.size)`` of the flattened output and its value, one compiled program."""
    if mode == "auto":
        mode = "rev" if n_out * _REV_RATIO <= tracks.size else "fwd"
    if mode == "rev":
        program = _jacobian_program(fn, "rev")
        try:  # trace only (the trace is reused by the call below)
            jax.eval_shape(program, tracks)
        except ValueError:  # JAX cannot reverse-differentiate fn (e.g. a lax.while_loop without an implicit
            # adjoint): forward mode; an error of fn itself is raised again there.
            program = _jacobian_program(fn, "fwd")
        return program(tracks)
    return _jacobian_program(fn, "fwd")(tracks)


@uses_compilation_cache
def covariance(
    fn: Callable[[Array], Any],
    tracks: Float[ArrayLike, "F P 2"],
    noise: Float[ArrayLike, ""] | Float[ArrayLike, "F P"] | Float[ArrayLike, "F P 2"] | None = None,
    *,
    weights: Float[ArrayLike, ""] | Float[ArrayLike, "F P"] | Float[ArrayLike, "F P 2"] | None = None,
    mask: Bool[ArrayLike, "F P"] | None = None,
    mode: JacobianMode = "auto",
) -> Covariance:
    """First-order covariance of ``fn(tracks)`` under independent isotropic Gaussian image noise.

    ``Cov = J diag(sigma^2) J^T`` with ``J`` the Jacobian of the flattened output with respect to the
    tracks, evaluated at ``tracks`` (normally the noiseless tracks, or the observed ones as the best
    available estimate).

    Args:
        fn: the pipeline ``tracks (F, P, 2) -> pytree``, differentiable (e.g.
            ``lambda t: sj.factorize(t, "paraperspective", throw=False)``, or factorize followed by
            ``sj.refine``). A returned :class:`~sfm_jax.Reconstruction` is gauge-fixed and summarised
            automatically (:func:`summarize`); other outputs are used as they are, so apply
            :func:`gauge_fixed` inside ``fn`` when deriving quantities from a reconstruction.
        tracks: ``(F, P, 2)`` normalized image coordinates at which to linearise.
        noise: standard deviation of the noise on each coordinate, in normalized units (``noise_px /
            focal_px``): a scalar, or per observation ``(F, P)`` or per coordinate ``(F, P, 2)``.
        weights: instead of ``noise``, the inverse variances ``1 / sigma^2`` of the coordinates (the
            package's meaning of weights, as in ``factorize`` and ``refine``), of the same shapes; a
            weight of 0 is an unobserved coordinate. Give exactly one of ``noise`` and ``weights``.
        mask: optional ``(F, P)`` boolean, True where a point is observed (and noisy); unobserved points,
            and non-finite coordinates whatever the mask says, contribute no noise.
        mode: ``"auto"`` (reverse mode when the output is at least 16 times smaller than the input, else
            forward mode, which compiles faster), ``"rev"`` or ``"fwd"``. Reverse mode falls back to
            forward mode for pipelines that use a loop without an implicit adjoint. The compiled
            Jacobian is cached per ``fn`` object: define ``fn`` once and call again (or ``jax.vmap``
            over a batch of tracks) to avoid recompiling.

    Returns:
        A :class:`Covariance`: ``.matrix`` ``(n, n)`` over the flattened inexact outputs, ``.mean`` the
        outputs at ``tracks``, ``.variance()`` / ``.std()`` as pytrees shaped like the output.

    Raises:
        ValueError: for tracks not shaped ``(F, P, 2)``, a badly shaped ``noise`` or ``mask``, an
            unknown ``mode`` or an output with no floating leaves.
    """
    if mode not in ("auto", "fwd", "rev"):
        raise ValueError(f"`covariance(mode=...)` must be one of ('auto', 'fwd', 'rev'); got {mode!r}")
    tracks = _check_tracks("covariance", tracks)
    std, noise = _noise_std("covariance", tracks, noise, mask, weights)
    g = _prepare(fn)
    shapes = jax.eval_shape(g, tracks)
    zeros, unravel = ravel_pytree(jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes))
    if zeros.size == 0:
        raise ValueError("`covariance(fn=...)` must return at least one floating-point array; got none")

    J, flat_out = _jacobian(fn, tracks, zeros.size, mode)  # (n, F*P*2), (n,)
    Js = J * std.reshape(-1)[None, :]
    return Covariance(matrix=Js @ Js.T, mean=unravel(flat_out), noise=noise, unravel_fn=unravel)


@uses_compilation_cache
def noise_gain(
    fn: Callable[[Array], Any],
    tracks: Float[ArrayLike, "F P 2"],
    *,
    mask: Bool[ArrayLike, "F P"] | None = None,
    mode: JacobianMode = "auto",
) -> Any:
    """Per output, the amplification of image noise: ``sqrt(diag Cov)`` per unit noise standard deviation.

    A gain ``g`` means an output's first-order standard deviation is ``g * sigma`` for image noise of
    standard deviation ``sigma`` (normalized units; multiply by ``noise_px / focal_px``).

    Args:
        fn: the pipeline, as for :func:`covariance`.
        tracks: ``(F, P, 2)`` tracks at which to linearise.
        mask: optional observation mask, as for :func:`covariance`.
        mode: Jacobian mode, as for :func:`covariance`.

    Returns:
        A pytree shaped like the (summarised) output of ``fn``.
    """
    return covariance(fn, tracks, 1.0, mask=mask, mode=mode).std()


@uses_compilation_cache
def monte_carlo(
    fn: Callable[[Array], Any],
    tracks: Float[ArrayLike, "F P 2"],
    noise: Float[ArrayLike, ""] | Float[ArrayLike, "F P"] | Float[ArrayLike, "F P 2"] | None = None,
    key: PRNGKeyArray | int | None = None,
    num_samples: int = 1000,
    *,
    weights: Float[ArrayLike, ""] | Float[ArrayLike, "F P"] | Float[ArrayLike, "F P 2"] | None = None,
    mask: Bool[ArrayLike, "F P"] | None = None,
    batch_size: int | None = 256,
) -> Covariance:
    """Monte Carlo estimate of the same covariance, for checking :func:`covariance`.

    Draws ``num_samples`` noisy copies ``tracks + noise * N(0, 1)`` (only where ``mask`` is True), runs
    ``fn`` on them with ``jax.vmap`` in batches of ``batch_size`` (``jax.lax.map``), applies the same
    gauge fixing and summary as :func:`covariance`, and returns the sample covariance (``.mean`` is the
    sample mean). When ``fn`` returns a ``Reconstruction`` with a ``mirror``, each sample keeps the
    member of the mirror pair closer to the noiseless solution: the first-order covariance describes one
    branch, and far away (or on affine data, where the perspective tie-break has nothing to go on) noise
    flips which member comes first. The relative standard error of a sample variance is about
    ``sqrt(2 / num_samples)``.

    Args:
        fn: the pipeline (use ``throw=False`` inside it).
        tracks: ``(F, P, 2)`` noiseless tracks.
        noise: noise standard deviation, as for :func:`covariance`.
        key: a PRNG key, or an int seed (``jax.random.key(seed)``); required.
        num_samples: number of noisy samples (>= 2).
        weights: instead of ``noise``, inverse variances, as for :func:`covariance`.
        mask: optional observation mask, as for :func:`covariance`.
        batch_size: samples evaluated together under ``vmap`` (None: all at once).

    Returns:
        A :class:`Covariance` holding the sample covariance.
    """
    if not isinstance(num_samples, int) or num_samples < 2:
        raise ValueError(f"`monte_carlo(num_samples=...)` must be an int >= 2; got {num_samples!r}")
    tracks = _check_tracks("monte_carlo", tracks)
    std, noise = _noise_std("monte_carlo", tracks, noise, mask, weights)
    key = as_key("monte_carlo", key)
    g = _prepare(fn)
    shapes = jax.eval_shape(g, tracks)
    _, unravel = ravel_pytree(jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes))
    n = num_samples
    batch = n if batch_size is None or batch_size >= n else int(batch_size)
    padded = -(-n // batch) * batch  # whole batches only: one compiled body

    sample = _cached_program(
        fn, ("monte_carlo", n, batch, padded), lambda get_fn: _build_sampler(get_fn, n, batch, padded)
    )
    Y = sample(tracks, std, jax.random.split(key, padded))
    mean = jnp.mean(Y, axis=0)
    D = Y - mean[None, :]
    C = D.T @ D / (num_samples - 1)
    return Covariance(matrix=C, mean=unravel(mean), noise=noise, unravel_fn=unravel)


def _build_sampler(get_fn, n: int, batch: int, padded: int):
    """The jitted ``(tracks, std, keys) -> (n, outputs)`` of :func:`monte_carlo` (compiled once per fn)."""

    @jax.jit
    def sample(tracks, std, keys):
        fn = get_fn()
        g = _prepare(fn)
        ref = ravel_pytree(g(tracks))[0]

        def one(k):
            eps = jax.random.normal(k, tracks.shape, dtype=tracks.dtype)
            out = fn(tracks + std * eps)
            if not isinstance(out, Reconstruction):
                return ravel_pytree(eqx.filter(out, eqx.is_inexact_array))[0]
            a = ravel_pytree(eqx.filter(summarize(out), eqx.is_inexact_array))[0]
            if out.mirror is None:
                return a
            # Follow the branch of the mirror pair that the linearisation follows.
            b = ravel_pytree(eqx.filter(summarize(out.mirror), eqx.is_inexact_array))[0]
            return jnp.where(jnp.sum((a - ref) ** 2) <= jnp.sum((b - ref) ** 2), a, b)

        if batch >= padded:
            return jax.vmap(one)(keys)
        return jax.lax.map(one, keys, batch_size=batch)[:n]

    return sample
