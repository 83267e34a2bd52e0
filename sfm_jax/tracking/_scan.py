"""One compiled frame step of the tracker (LK, checks, refill) and its scan over a chunk of frames.

The checks: forward-backward (Kalal et al. 2010) and affine dissimilarity (Shi & Tomasi 1994). Frame 0 is a
step too (from an empty carry, :func:`_start`), so that one compiled program serves the whole sequence.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..lucas_kanade import (
    Levels,
    Templates,
    affine_dissimilarity,
    affine_template,
    implicit_displacement,
    level_templates,
    lk_batch_levels,
    margin_for,
    stable_partition,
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
    """``(C, 3, a, a)``: each slot's first appearance (intensity, dI/du, dI/dv; ``(C, 0)`` without the
    dissimilarity check)."""
    hinv: jax.Array
    """``(C, 8, 8)``: :func:`affine_template` of ``tmpl`` (``(C, 0)`` without the check)."""
    lk: Templates | None
    """The LK templates of the live slots at ``pos`` in ``prev`` (with the forward-backward check: its
    backward pass takes them; None without the check)."""
    D: jax.Array
    seed: jax.Array
    """``(C,)``: slots holding a given start point, not yet started (True only before frame 0)."""
    frame: jax.Array
    """Index of the frame the next step reads (int32)."""


def _inside(q, h, w):
    return (
        (q[:, 0] >= 0)
        & (q[:, 0] <= w - 1)
        & (q[:, 1] >= 0)
        & (q[:, 1] <= h - 1)
        & jnp.all(jnp.isfinite(q), axis=1)
    )


TEMPLATE_BATCH = 64
"""Slots whose affine-check templates (and matrices) are taken together; more new slots take more batches."""


def _templates(opts, stack0, margin, pos, new, tmpl, hinv, lk, batch=TEMPLATE_BATCH):
    """The affine check's templates and matrices, and the LK templates, taken at ``pos`` for ``new`` slots.

    The other slots keep theirs. The new slots are gathered ``batch`` at a time (after frame 0 a frame
    usually starts few tracks), so that nothing is recomputed for every slot each frame.
    """
    affine = opts.max_dissimilarity is not None
    if not affine and lk is None:
        return tmpl, hinv, lk
    c = pos.shape[0]
    k = min(c, batch)

    def patch(p):
        return window_patch(stack0.atlas, margin, p, opts.awin, channels=3, column=stack0.base)

    def body(state):
        todo, tmpl, hinv, lk = state
        idx, _ = stable_partition(todo, k)
        sel = todo[idx]
        p = jnp.nan_to_num(pos[idx])
        if affine:
            t = jax.vmap(patch)(p)
            h = affine_template(t)
            tmpl = tmpl.at[idx].set(jnp.where(sel[:, None, None, None], t, tmpl[idx]))
            hinv = hinv.at[idx].set(jnp.where(sel[:, None, None], h, hinv[idx]))
        if lk is not None:
            t = level_templates(stack0, p, window=opts.window, margin=margin)
            lk = Templates(
                patch=lk.patch.at[:, idx].set(
                    jnp.where(sel[None, :, None, None, None], t.patch, lk.patch[:, idx])
                ),
                structure=lk.structure.at[:, idx].set(
                    jnp.where(sel[None, :, None], t.structure, lk.structure[:, idx])
                ),
            )
        return todo.at[idx].set(False), tmpl, hinv, lk

    _, tmpl, hinv, lk = jax.lax.while_loop(lambda s: jnp.any(s[0]), body, (new, tmpl, hinv, lk))
    return tmpl, hinv, lk


def _refill(opts, image, pos, alive, gen, target, when):
    """Detect corners in ``image`` away from the live points and put them into dead slots (if ``when``).

    Returns ``(pos, alive, gen, new)``.
    """
    c = pos.shape[0]

    def do(_):
        score = eigen_score(image, opts.block_size, opts.border)
        excl = jnp.where(alive[:, None], pos, jnp.nan)
        need = jnp.maximum(target - jnp.sum(alive), 0)
        # the selection stops at the corners that are taken (the first ones of a full selection)
        det = select_corners(
            score,
            c,
            opts.quality,
            opts.min_distance,
            candidates=max(8 * c, 2000),
            exclude=excl,
            floor=opts.min_eigenvalue,
            limit=need,
        )
        take = jnp.minimum(need, det.count)
        _, rank = stable_partition(~alive)  # each slot's place with the dead slots first
        new = (~alive) & (rank < take)
        src = jnp.clip(rank, 0, c - 1)
        npos = jnp.where(new[:, None], det.points[src], pos)
        return npos, alive | new, gen + new.astype(jnp.int32), new

    def skip(_):
        return pos, alive, gen, jnp.zeros((c,), bool)

    return jax.lax.cond(when & (jnp.sum(alive) < target), do, skip, None)


def _float_image(image):
    """uint8 frames become float32 in [0, 1] inside the compiled code (a quarter of the transfer)."""
    return image.astype(jnp.float32) / 255.0 if image.dtype == jnp.uint8 else image


def _start(opts, shape, dtype, points, num_given):
    """The carry before frame 0: an empty two-frame atlas, the given points ``(C, 2)`` as seeds.

    Built from NumPy arrays (no compiled program); ``points`` (the first ``num_given`` rows are the given
    start points, the rest anything finite or NaN) may be a traced array (:func:`track_points`). The atlas
    has room for two frames; the steps write each new frame into the half the previous one does not use,
    the first into half 0.
    """
    margin = margin_for(opts.window, opts.awin)
    h, w = shape
    geometry, off = [], 0
    for _ in range(opts.levels + 1):
        geometry.append((off, h, w))
        off += w + 2 * margin
        h, w = (h + 1) // 2, (w + 1) // 2
    atlas = np.zeros((3, shape[0] + 2 * margin, 2 * off), dtype)
    capacity = points.shape[0]
    slots = np.arange(capacity)
    if opts.max_dissimilarity is None:
        tmpl, hinv = np.zeros((capacity, 0), dtype), np.zeros((capacity, 0), dtype)
    else:
        a = opts.awin
        tmpl, hinv = np.zeros((capacity, 3, a, a), dtype), np.zeros((capacity, 8, 8), dtype)
    as_j = jax.device_put
    lk = None
    if opts.fb_threshold is not None:
        n, win = opts.levels + 1, opts.window
        lk = Templates(
            patch=as_j(np.zeros((n, capacity, 3, win, win), dtype)),
            structure=as_j(np.zeros((n, capacity, 5), dtype)),
        )  # device arrays from NumPy: a transfer (jnp.asarray compiles a copy per shape)
    return _Carry(
        prev=Levels(atlas=as_j(atlas), geometry=tuple(geometry), base=as_j(np.int32(off))),
        pos=as_j(points),
        alive=as_j(np.zeros((capacity,), bool)),
        gen=as_j(np.where(slots < num_given, 0, -1).astype(np.int32)),
        tmpl=as_j(tmpl),
        hinv=as_j(hinv),
        lk=lk,
        D=as_j(np.zeros((capacity, 4), dtype)),
        seed=as_j(slots < num_given),
        frame=as_j(np.int32(0)),
    )


def _forward_backward(prev, nxt, p, alive, size, min_eigenvalue, kw, lk):
    """LK from ``prev`` to ``nxt`` and back from where it lands: one compiled LK run twice in a loop.

    The backward pass tracks only the features that pass the first checks (finite, inside, eigenvalue).
    The forward pass uses the templates ``lk`` (:class:`Templates` of ``p`` in ``prev``, from the previous
    frame's backward pass); the backward pass starts at ``p + (q - p)``, the value of the position that
    the step keeps (:func:`implicit_displacement`), so that its templates serve the next frame's forward
    pass. Returns ``(q, min eigenvalue, back, prev, nxt, templates of the backward start in nxt)``.
    """
    h, w = size
    geo = prev.geometry
    n = p.shape[0]

    def trip(i, st):
        pts, act, bi, bj, q, eig, _, atlas, tp = st
        first = i == 0
        out, e, _, lev, _, tp = lk_batch_levels(
            Levels(atlas, geo, bi), Levels(atlas, geo, bj), pts, act, templates=tp, reuse=first, **kw
        )
        fin = jnp.all(jnp.isfinite(out), axis=1)
        qs = jnp.where(fin[:, None], out, 0.0)
        ok = fin & _inside(qs, h, w) & (e >= min_eigenvalue)
        return (
            jnp.where(first, pts + (qs - pts), pts),
            jnp.where(first, act & ok, act),
            bj,
            bi,
            jnp.where(first, out, q),
            jnp.where(first, e, eig),
            out,
            lev.atlas,
            tp,
        )

    z = jnp.zeros((n,), p.dtype)
    bi, bj = jnp.asarray(prev.base, jnp.int32), jnp.asarray(nxt.base, jnp.int32)
    init = (p, alive, bi, bj, jnp.zeros_like(p), z, jnp.zeros_like(p), prev.atlas, lk)
    _, _, _, _, q, eig, back, atlas, lk = jax.lax.fori_loop(0, 2, trip, init)
    return q, eig, back, Levels(atlas, geo, prev.base), Levels(atlas, geo, nxt.base), lk


def _refill_now(opts, frame):
    """Whether the step at ``frame`` detects new corners (``redetect_every``; frame 0 only without it)."""
    if opts.redetect:
        return frame % opts.redetect_every == 0
    return frame == 0


def _step(opts, target, detect, carry: _Carry, image):
    """One frame: LK from the previous frame, checks, the given points at frame 0, optional refill.

    ``detect`` (static): whether the refill is compiled at all (:func:`_refill_now` says when it runs).
    """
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
    kw: dict = dict(
        window=opts.window,
        iterations=opts.iterations,
        epsilon=opts.epsilon,
        margin=margin,
        coarse_epsilon=opts.coarse_epsilon,
    )
    if opts.fb_threshold is not None:
        fb_out = _forward_backward(prev, nxt, sg(p), alive, (h, w), opts.min_eigenvalue, kw, carry.lk)
        q, eig, back, prev, nxt, lk = fb_out
    else:
        # the atlases are threaded through lk_batch_levels so that XLA need not copy them into its loop
        q, eig, _, prev, nxt, _ = lk_batch_levels(prev, nxt, sg(p), active=alive, **kw)
        back, lk = None, None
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
    if back is not None and opts.fb_threshold is not None:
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

        def check(_):
            return affine_dissimilarity(
                carry.tmpl,
                carry.hinv,
                sg(nxt.atlas),
                sg(qs),
                D,
                margin=margin,
                iterations=opts.affine_iterations,
                column=nxt.base,
            )

        if opts.affine_every == 1:
            checked = jnp.ones((), bool)
            dis, Dn = check(None)
        else:  # the check's frames only; in the others dis is NaN and D is kept
            checked = carry.frame % opts.affine_every == 0
            dis, Dn = jax.lax.cond(checked, check, lambda _: (nan, D), None)
        D = jnp.where(alive[:, None], Dn, D)
        far = checked & ~(dis <= opts.max_dissimilarity)
        status, lost = mark(status, lost, far, TrackStatus.LOST_DISSIMILAR)
    status = jnp.where(alive, status, jnp.int8(TrackStatus.INACTIVE))
    # the given start points begin here (frame 0) when inside the image
    started = carry.seed & _inside(carry.pos, h, w)
    status = jnp.where(carry.seed & ~started, jnp.int8(TrackStatus.LOST_OUT), status)
    still = alive & ~lost
    pos = jnp.where(still[:, None], qd, carry.pos)
    out_q = jnp.where(still[:, None], qd, jnp.nan)
    live = still | started
    gen = carry.gen
    if detect:
        pos, live_n, gen, detected = _refill(
            opts, image, sg(pos), live, gen, target, _refill_now(opts, carry.frame)
        )
    else:
        live_n, detected = live, jnp.zeros(alive.shape, bool)
    new = detected | started
    D = jnp.where(new[:, None], jnp.zeros_like(D), D)
    tmpl, hinv, lk = _templates(opts, nxt, margin, sg(pos), new, carry.tmpl, carry.hinv, lk)
    ncarry = _Carry(
        prev=nxt,
        pos=pos,
        alive=live_n,
        gen=gen,
        tmpl=tmpl,
        hinv=hinv,
        lk=lk,
        D=D,
        seed=jnp.zeros_like(carry.seed),
        frame=carry.frame + 1,
    )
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


def _scan_impl(opts, target, detect, carry, frames):
    return jax.lax.scan(functools.partial(_step, opts, target, detect), carry, frames)


# the carry is donated: the next chunk's scan takes over its buffers (the two-frame atlas among them), so XLA
# neither copies the atlas into the scan nor allocates a fresh one (about 3,700 page faults per call)
_scan_plain = jax.jit(_scan_impl, static_argnums=(0, 1, 2), donate_argnums=(3,))


#: One compiled chunk of frames, with :func:`sfm_jax.runtime.cpu_compiler_options` when top-level. No
#: YNNPACK fusions: in an interleaved A/B on the hotel frames, 11% less wall and CPU time at window 15 / 3
#: levels, 4% less wall at 7 / 2. Under an enclosing transformation it is the plain jit.
_scan_jit = jit_with_cpu_options(_scan_impl, _scan_plain, static_argnums=(0, 1, 2), donate_argnums=(3,))
