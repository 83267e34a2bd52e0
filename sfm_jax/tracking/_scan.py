"""One compiled frame step of the tracker (LK, checks, refill) and its scan over a chunk of frames.

The checks: forward-backward (Kalal et al. 2010) and affine dissimilarity (Shi & Tomasi 1994).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from ..lucas_kanade import (
    Levels,
    affine_dissimilarity,
    implicit_displacement,
    level_images,
    lk_batch_levels,
    margin_for,
    window_patch,
    write_levels,
)
from ..runtime import jit_with_cpu_options
from ._detect import eigen_score, select_corners
from ._result import TrackStatus

__all__: list[str] = []


class _Carry(eqx.Module):
    prev: Levels
    pos: jax.Array
    alive: jax.Array
    gen: jax.Array
    tmpl: jax.Array
    D: jax.Array


def _inside(q, h, w):
    return (
        (q[:, 0] >= 0)
        & (q[:, 0] <= w - 1)
        & (q[:, 1] >= 0)
        & (q[:, 1] <= h - 1)
        & jnp.all(jnp.isfinite(q), axis=1)
    )


def _refill(opts, stack0, image, pos, alive, gen, tmpl, D, target, margin, allowed):
    """Detect corners in ``image`` away from the live points and put them into dead slots."""
    c = pos.shape[0]
    dtype = pos.dtype

    def do(_):
        score = eigen_score(image, opts.block_size, opts.border)
        excl = jnp.where(alive[:, None], pos, jnp.nan)
        det = select_corners(
            score,
            c,
            opts.quality,
            opts.min_distance,
            candidates=max(8 * c, 2000),
            exclude=excl,
            floor=opts.min_eigenvalue,
        )
        need = jnp.maximum(target - jnp.sum(alive), 0)
        take = jnp.minimum(need, det.count)
        order = jnp.argsort(alive.astype(jnp.int32), stable=True)  # dead slots first
        rank = jnp.zeros((c,), jnp.int32).at[order].set(jnp.arange(c, dtype=jnp.int32))
        new = (~alive) & (rank < take) & allowed
        src = jnp.clip(rank, 0, c - 1)
        npos = jnp.where(new[:, None], det.points[src], pos)
        ntpl = jax.vmap(
            lambda p: window_patch(stack0.atlas, margin, p, opts.awin, channels=1, column=stack0.base)[0]
        )(jnp.nan_to_num(npos))
        return (
            npos,
            alive | new,
            gen + new.astype(jnp.int32),
            jnp.where(new[:, None, None], ntpl, tmpl),
            jnp.where(new[:, None], jnp.zeros_like(D), D),
            new,
        )

    def skip(_):
        return pos, alive, gen, tmpl, D, jnp.zeros((c,), bool)

    need = jnp.sum(alive) < target
    return jax.lax.cond(need, do, skip, None)
    del dtype


def _float_image(image):
    """uint8 frames become float32 in [0, 1] inside the compiled code (a quarter of the transfer)."""
    return image.astype(jnp.float32) / 255.0 if image.dtype == jnp.uint8 else image


def _init(opts, image0, points, capacity, target, redetect):
    """Frame 0: stacks, the given points (valid if inside), then detections to fill up to ``target``."""
    image0 = _float_image(image0)
    margin = margin_for(opts.window, opts.awin)
    h, w = image0.shape
    # room for two frames: the scan writes each new frame into the half the previous one does not use
    stacks = level_images(image0, opts.levels, margin, frames=2)
    stacks = Levels(atlas=stacks.atlas, geometry=stacks.geometry, base=jnp.int32(0))
    p0 = points.shape[0]
    dtype = image0.dtype
    pos = jnp.zeros((capacity, 2), dtype).at[:p0].set(points.astype(dtype))
    valid = jnp.zeros((capacity,), bool).at[:p0].set(_inside(points.astype(dtype), h, w))
    gen = jnp.where(jnp.arange(capacity) < p0, 0, -1).astype(jnp.int32)
    status_old = jnp.where(
        (jnp.arange(capacity) < p0) & ~valid, TrackStatus.LOST_OUT, TrackStatus.INACTIVE
    ).astype(jnp.int8)
    new0 = valid
    pos = jnp.where(valid[:, None], pos, 0.0)
    tmpl = jax.vmap(lambda p: window_patch(stacks.atlas, margin, p, opts.awin, channels=1)[0])(pos)
    D = jnp.zeros((capacity, 4), dtype)
    if redetect:
        allowed = jnp.arange(capacity) >= 0
        pos, alive, gen, tmpl, D, new = _refill(
            opts, stacks, image0, pos, valid, gen, tmpl, D, target, margin, allowed
        )
        new0 = new0 | new
    else:
        alive = valid
    carry = _Carry(prev=stacks, pos=pos, alive=alive, gen=gen, tmpl=tmpl, D=D)
    nan = jnp.full((capacity,), jnp.nan, dtype)
    first = dict(
        q=jnp.where(new0[:, None], pos, jnp.nan),
        status=status_old,
        new=new0,
        gen=gen,
        newpos=jnp.where(new0[:, None], pos, jnp.nan),
        fb=nan,
        dis=nan,
        eig=nan,
    )
    return carry, first


def _step(opts, target, redetect, carry: _Carry, image):
    """One frame: LK from the previous frame, checks, optional refill."""
    image = _float_image(image)
    margin = margin_for(opts.window, opts.awin)
    h, w = image.shape
    # the new frame goes into the other half of the carried atlas, in place (no atlas is copied)
    half = carry.prev.atlas.shape[-1] // 2
    nxt = write_levels(carry.prev, image, margin, half - carry.prev.base)
    prev = Levels(atlas=nxt.atlas, geometry=nxt.geometry, base=carry.prev.base)
    alive = carry.alive
    p = jnp.where(alive[:, None], carry.pos, 0.0)
    sg = jax.lax.stop_gradient
    kw = dict(window=opts.window, iterations=opts.iterations, epsilon=opts.epsilon, margin=margin)
    # the atlases are threaded through lk_batch_levels so that XLA need not copy them into its loop
    q, eig, _, prev, nxt = lk_batch_levels(prev, nxt, sg(p), active=alive, **kw)
    nan = jnp.full(alive.shape, jnp.nan, q.dtype)
    fin = jnp.all(jnp.isfinite(q), axis=1)
    qs = jnp.where(fin[:, None], q, 0.0)
    status = jnp.full(alive.shape, TrackStatus.TRACKED, jnp.int8)
    fb = nan
    dis = nan
    D = carry.D
    lost = jnp.zeros(alive.shape, bool)

    def mark(status, lost, cond, code):
        hit = cond & ~lost
        return jnp.where(hit, jnp.int8(code), status), lost | hit

    status, lost = mark(status, lost, ~fin, TrackStatus.LOST_NONFINITE)
    status, lost = mark(status, lost, ~_inside(qs, h, w), TrackStatus.LOST_OUT)
    status, lost = mark(status, lost, eig < opts.min_eigenvalue, TrackStatus.LOST_EIGEN)
    if opts.fb_threshold is not None:
        back, _, _, nxt, prev = lk_batch_levels(nxt, prev, sg(qs), active=alive & ~lost, **kw)
        fb = jnp.sqrt(jnp.sum((back - p) ** 2, axis=1))
        fb = jnp.where(jnp.isfinite(fb), fb, jnp.inf)
        status, lost = mark(status, lost, ~(fb <= opts.fb_threshold), TrackStatus.LOST_FB)
    d = implicit_displacement(
        q - sg(p),
        prev.atlas,
        nxt.atlas,
        p,
        window=opts.window,
        margin=margin,
        size=(h, w),
        bases=(prev.base, nxt.base),
    )
    qd = p + d
    if opts.max_dissimilarity is not None:
        dis, Dn = affine_dissimilarity(
            carry.tmpl,
            sg(nxt.atlas),
            sg(qs),
            D,
            margin=margin,
            iterations=opts.affine_iterations,
            column=nxt.base,
        )
        D = jnp.where(alive[:, None], Dn, D)
        status, lost = mark(status, lost, ~(dis <= opts.max_dissimilarity), TrackStatus.LOST_DISSIMILAR)
    status = jnp.where(alive, status, jnp.int8(TrackStatus.INACTIVE))
    still = alive & ~lost
    pos = jnp.where(still[:, None], qd, carry.pos)
    out_q = jnp.where(still[:, None], qd, jnp.nan)
    gen, tmpl = carry.gen, carry.tmpl
    if redetect:
        allowed = jnp.ones(alive.shape, bool)
        pos, alive_n, gen, tmpl, D, new = _refill(
            opts, nxt, image, sg(pos), still, gen, tmpl, D, target, margin, allowed
        )
    else:
        alive_n, new = still, jnp.zeros(alive.shape, bool)
    ncarry = _Carry(prev=nxt, pos=pos, alive=alive_n, gen=gen, tmpl=tmpl, D=D)
    out = dict(
        q=out_q,
        status=status,
        new=new,
        gen=gen,
        newpos=jnp.where(new[:, None], pos, jnp.nan),
        fb=jnp.where(alive, fb, jnp.nan),
        dis=jnp.where(alive, dis, jnp.nan),
        eig=jnp.where(alive, eig, jnp.nan),
    )
    return ncarry, out


@functools.partial(jax.jit, static_argnums=(0, 3, 4, 5))
def _init_jit(opts, image0, points, capacity, target, redetect):
    return _init(opts, image0, points, capacity, target, redetect)


def _scan_impl(opts, target, redetect, carry, frames):
    return jax.lax.scan(functools.partial(_step, opts, target, redetect), carry, frames)


# the carry is donated: the next chunk's scan takes over its buffers (the two-frame atlas among them), so XLA
# neither copies the atlas into the scan nor allocates a fresh one (about 3,700 page faults per call)
_scan_plain = jax.jit(_scan_impl, static_argnums=(0, 1, 2), donate_argnums=(3,))


#: One compiled chunk of frames, with :func:`sfm_jax.runtime.cpu_compiler_options` when top-level. No
#: YNNPACK fusions: in an interleaved A/B on the hotel frames, 11% less wall and CPU time at window 15 / 3
#: levels, 4% less wall at 7 / 2. Under an enclosing transformation it is the plain jit.
_scan_jit = jit_with_cpu_options(_scan_impl, _scan_plain, static_argnums=(0, 1, 2), donate_argnums=(3,))
