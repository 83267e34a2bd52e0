"""Pyramidal Lucas-Kanade between two frames (Bouguet 2000), its implicit derivative, the affine check.

Shi & Tomasi's affine dissimilarity (CVPR 1994) is here too. Frames come as *levels*: for each pyramid level
``l`` the image ``(H_l + 2 m, W_l + 2 m)`` padded by ``m`` pixels (:func:`level_images`); window
derivatives are taken on the sampled windows. Everything is vmapped over features; nothing branches in
Python on traced values.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from ._pyramid import pyramid, sample_points, window_patch

FIRST_PASS = 3
"""Gauss-Newton steps that every feature of a batch takes together before the stragglers are compacted."""
FIRST_PASS_SMALL = 5
"""``FIRST_PASS`` for windows of at most ``SMALL_WINDOW`` pixels: their steps are cheap beside the fixed cost
of a compaction, so more steps for all before compacting pay (benchmarks/README.md)."""
SMALL_WINDOW = 9
"""Largest window (pixels) that takes ``FIRST_PASS_SMALL``."""
TAIL = 32
"""Size of the compacted batches in which the features still iterating after ``FIRST_PASS`` steps go on."""
CASCADE = True
"""Compacted batches take ``FIRST_PASS`` steps each while more than one batch is active (else each batch
iterates until done)."""


def margin_for(window: int, affine_window: int) -> int:
    """Padding (pixels) so that every window sample near the image stays inside the padded array."""
    return max(window, affine_window) + 3


class Levels(eqx.Module):
    """A frame's pyramid as one atlas: the level stacks side by side, so one compiled loop serves all levels.

    Level ``l``'s stack ``(3, H_l + 2m, W_l + 2m)`` (intensity, dI/du, dI/dv, padded by ``m``) sits at
    rows ``0 .. H_l + 2m`` and columns ``offset_l ..`` of :attr:`atlas`; level 0 is at offset 0, so
    ``atlas`` can be sampled as level 0 directly.
    """

    atlas: jax.Array
    """``(3, H_0 + 2m, k sum_l (W_l + 2m))``: ``k`` frames' atlases side by side (see :attr:`base`)."""
    geometry: tuple = eqx.field(static=True)
    """Per level ``(column offset, H_l, W_l)`` (unpadded sizes), finest first."""
    base: jax.Array | int = 0
    """Column at which this frame's atlas starts in :attr:`atlas` (the tracker's scan keeps two frames in
    one array and alternates, so that no atlas is copied from step to step)."""

    def __len__(self) -> int:
        return len(self.geometry)


def level_images(image: jax.Array, levels: int, margin: int, frames: int = 1) -> Levels:
    """Pyramid of ``image``: ``levels + 1`` stacks ``(3, H_l + 2m, W_l + 2m)`` (intensity, dI/du, dI/dv).

    Each level's Scharr derivatives are computed once (Bouguet's scheme: the template window and its
    gradients are then gathered from them, not re-differentiated per feature), and everything is padded by
    ``margin`` pixels (edge replication) so that windows near the border stay inside the array. The
    stacks are laid side by side in one :class:`Levels` atlas, with room for ``frames`` frames (this one
    at base 0, the others zero until :func:`write_levels` fills them).
    """
    imgs = pyramid(image, levels)
    geometry, off = [], 0
    for img in imgs:
        geometry.append((off, img.shape[0], img.shape[1]))
        off += img.shape[1] + 2 * margin
    atlas = jnp.zeros((3, imgs[0].shape[0] + 2 * margin, frames * off), image.dtype)
    return write_levels(Levels(atlas=atlas, geometry=tuple(geometry)), image, margin, 0, imgs)


def write_levels(levels: Levels, image: jax.Array, margin: int, base, imgs=None) -> Levels:
    """The pyramid stacks of ``image`` written into ``levels.atlas`` in place, at column ``base``.

    Returns a :class:`Levels` on the new atlas with that base. Only the level stacks are written, so the
    rest of the atlas keeps its values (zeros from :func:`level_images`).
    """
    if imgs is None:
        imgs = pyramid(image, len(levels.geometry) - 1)
    # each level's stack is written into the atlas in place (a concatenate of row-padded stacks cost XLA
    # two more passes over the whole atlas)
    atlas = levels.atlas
    z = jnp.int32(0)
    for (o, _, _), img in zip(levels.geometry, imgs, strict=True):
        start = (z, z, jnp.asarray(base, jnp.int32) + o)
        atlas = jax.lax.dynamic_update_slice(atlas, gradient_stack(img, margin), start)
    return Levels(atlas=atlas, geometry=levels.geometry, base=base)


def gradient_stack(image: jax.Array, margin: int) -> jax.Array:
    """``(3, H + 2m, W + 2m)``: the image padded by ``margin`` (edge replication) and its Scharr derivatives.

    The derivatives are those of the padded image (one fused pass), so they are 0 in the flat margin and,
    on the image border, one-sided into the replicated edge.
    """
    p = jnp.pad(image, margin + 1, mode="edge")
    d0, s0, s1 = 0.5, 3.0 / 16.0, 10.0 / 16.0
    du = d0 * (p[:, 2:] - p[:, :-2])
    gu = s0 * (du[:-2] + du[2:]) + s1 * du[1:-1]
    dv = d0 * (p[2:] - p[:-2])
    gv = s0 * (dv[:, :-2] + dv[:, 2:]) + s1 * dv[:, 1:-1]
    return jnp.stack([p[1:-1, 1:-1], gu, gv])


def _clip_centre(c, size, margin, win):
    """Keep the window of a centre inside the padded level ``size = (H_l, W_l)`` (far centres are lost)."""
    h, w = size
    lim = margin - (win - 1) / 2.0 - 1.0
    lo = -lim
    hi_u = w - 1 + lim
    hi_v = h - 1 + lim
    return jnp.stack([jnp.clip(c[0], lo, hi_u), jnp.clip(c[1], lo, hi_v)])


def _structure(tpl):
    """Spatial gradient matrix G (Bouguet eq. 24) of a template ``(3, w, w)`` and its min eigenvalue / px."""
    gu, gv = tpl[1], tpl[2]
    a, b, c = jnp.sum(gu * gu), jnp.sum(gu * gv), jnp.sum(gv * gv)
    n = gu.size
    mineig = 0.5 * ((a + c) - jnp.sqrt((a - c) ** 2 + 4.0 * b * b)) / n
    det = a * c - b * b
    return a, b, c, det, mineig


class Templates(eqx.Module):
    """The LK templates of a frame's features at every pyramid level (what the Gauss-Newton steps fix).

    For each level ``l`` (finest first, as in :attr:`Levels.geometry`) and feature: the window patch of
    the frame and its derivatives at the feature, and its gradient matrix G (Bouguet eq. 24). The backward
    pass of a forward-backward check takes them at the features' positions in frame t + 1, where the next
    frame's forward pass needs them again (:func:`lk_batch_levels` with ``reuse``).
    """

    patch: jax.Array
    """``(L + 1, N, 3, w, w)``: intensity, dI/du, dI/dv of each window."""
    structure: jax.Array
    """``(L + 1, N, 5)``: G's entries ``a, b, c`` (``[[a, b], [b, c]]``), ``1 / det G`` (0 when G is
    singular) and G's smaller eigenvalue per window pixel."""


def empty_templates(levels: int, n: int, window: int, dtype) -> Templates:
    """Zero :class:`Templates` for ``levels + 1`` levels and ``n`` features of a ``window``-pixel window."""
    return Templates(
        patch=jnp.zeros((levels + 1, n, 3, window, window), dtype),
        structure=jnp.zeros((levels + 1, n, 5), dtype),
    )


def _level_frame(geo, lev, dtype):
    """Level ``lev``'s ``(size (H_l, W_l), offset (2,))``; ``geo`` ``(L + 1, 3)``: :attr:`Levels.geometry`."""
    off, hl, wl = geo[lev, 0], geo[lev, 1], geo[lev, 2]
    return (hl.astype(dtype), wl.astype(dtype)), jnp.stack([off.astype(dtype), jnp.zeros((), dtype)])


def _level_points(points, geo, lev, margin, window):
    """``points`` ``(N, 2)`` at level ``lev`` (p / 2^l), clipped so that their windows stay in the atlas."""
    dtype = points.dtype
    size, _ = _level_frame(geo, lev, dtype)
    scale = jnp.exp2(-jnp.asarray(lev).astype(dtype))
    return jax.vmap(lambda p: _clip_centre(p * scale, size, margin, window))(points)


def _level_template(img, column, pl, offset, *, window, margin):
    """The templates ``(N, 3, w, w)`` at level points ``pl`` ``(N, 2)`` and their ``(N, 5)`` structure.

    See :class:`Templates`; ``img`` is the atlas, ``column`` the frame's :attr:`Levels.base`.
    """
    dtype = pl.dtype
    min_det = jnp.finfo(dtype).eps * 16
    tpl = jax.vmap(lambda c: window_patch(img, margin, c + offset, window, column=column))(pl)
    a, b, c, det, mineig = jax.vmap(_structure)(tpl)
    ok = det > min_det * (a + c + 1e-30) ** 2
    inv = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
    return tpl, jnp.stack([a, b, c, inv, mineig], axis=-1)


def level_templates(levels: Levels, points, *, window, margin, dtype=None) -> Templates:
    """The :class:`Templates` of ``points`` ``(N, 2)`` (level-0 pixels) in the frame ``levels``.

    The same values :func:`lk_batch` computes for its start points (so that stored templates can stand in
    for them).
    """
    geo = jnp.asarray(levels.geometry, jnp.int32)
    base = jnp.asarray(levels.base, jnp.int32)

    def level(lev, out):
        # one compiled body for every level (the level's geometry is read from ``geo``)
        _, offset = _level_frame(geo, lev, points.dtype)
        pl = _level_points(points, geo, lev, margin, window)
        tpl, st = _level_template(levels.atlas, base, pl, offset, window=window, margin=margin)
        return Templates(patch=out.patch.at[lev].set(tpl), structure=out.structure.at[lev].set(st))

    n = len(levels.geometry)
    init = empty_templates(n - 1, points.shape[0], window, dtype or levels.atlas.dtype)
    return jax.lax.fori_loop(0, n, level, init)


def _lk_step(state, inputs, *, img_j, size, offset, window, epsilon, margin, column=0):
    """One Gauss-Newton step of one feature at one level (Bouguet eqs. 28-31)."""
    k, d, prev_step, _ = state
    pl, ti, tu, tv, a, b, c, inv = inputs
    centre = _clip_centre(pl + d, size, margin, window)
    jw = window_patch(img_j, margin, centre + offset, window, channels=1, column=column)[0]
    e = ti - jw
    bu, bv = jnp.sum(e * tu), jnp.sum(e * tv)
    step = inv * jnp.stack([c * bu - b * bv, a * bv - b * bu])
    # OpenCV's rule for oscillation: a step that undoes the previous one is halved and ends the iteration
    osc = (k > 0) & jnp.all(jnp.abs(step + prev_step) < epsilon)
    step = jnp.where(osc, 0.5 * step, step)
    d = centre - pl + step
    done = osc | (jnp.sum(step * step) < epsilon * epsilon)
    return k + 1, d, step, done


def stable_partition(flags: jax.Array, size: int | None = None) -> tuple[jax.Array, jax.Array]:
    """The order that puts the True entries of ``flags`` ``(N,)`` first, each group in index order.

    Returns ``(order, dest)``: ``order`` ``(size,)`` (default ``N``) the first ``size`` indices in that
    order (``lax.top_k(flags, size)``'s indices, and ``argsort(~flags, stable=True)``'s), and ``dest``
    ``(N,)`` each entry's place in it (the inverse permutation). Two cumulative sums and a scatter, no sort.
    """
    f = flags.astype(jnp.int32)
    n = f.shape[0]
    size = n if size is None else size
    before = jnp.cumsum(f) - f  # the True entries before each one
    count = before[-1] + f[-1]
    dest = jnp.where(flags, before, count + jnp.arange(n, dtype=jnp.int32) - before)
    order = (
        jnp.zeros((size,), jnp.int32)
        .at[dest]
        .set(jnp.arange(n, dtype=jnp.int32), mode="drop", unique_indices=True)
    )
    return order, dest


def _iterate(state, inputs, *, iterations, first_pass, tail, **kw):
    """Iterate every feature until its step is below epsilon or it has had ``iterations`` steps.

    A batched loop runs while any feature is active, so a few slow features would make every one pay for
    ``iterations`` steps. Instead a cascade: ``first_pass`` steps for the whole batch, then the features
    still active are gathered into batches of ``tail``: ``first_pass`` steps each while more than one
    batch is active, then the last batch iterates until it is done (on templeRing's views a third of the
    features are still iterating after the first pass, on the hotel's a few). One compiled loop body
    serves every batch after the first pass. Each feature takes exactly the steps it would take alone
    (same result per feature).
    """
    step = jax.vmap(functools.partial(_lk_step, **kw))

    def active(st):
        return (st[0] < iterations) & ~st[3]

    def masked(st, inp):
        new = step(st, inp)
        act = active(st)
        return jax.tree.map(
            lambda n, o: jnp.where(act.reshape(act.shape + (1,) * (n.ndim - 1)), n, o), new, st
        )

    def run(st, inp, count):
        """Up to ``count`` masked steps (None: until none is active), stopping early when all are done."""
        if count is None:
            return jax.lax.while_loop(lambda s: jnp.any(active(s)), lambda s: masked(s, inp), st)

        def body(c):
            return c[0] + 1, masked(c[1], inp)

        return jax.lax.while_loop(lambda c: (c[0] < count) & jnp.any(active(c[1])), body, (0, st))[1]

    def compacted(st, size, count):
        """Gather up to ``size`` active features, run them, scatter them back."""
        idx, _ = stable_partition(active(st), size)
        sub = jax.tree.map(lambda x: x[idx], st)
        sub_in = jax.tree.map(lambda x: x[idx], inputs)
        sub = run(sub, sub_in, count)
        return jax.tree.map(lambda x, y: x.at[idx].set(y), st, sub)

    n = state[0].shape[0]
    if tail >= n:
        return run(state, inputs, None)
    state = run(state, inputs, first_pass)
    if not CASCADE:
        return jax.lax.while_loop(lambda st: jnp.any(active(st)), lambda st: compacted(st, tail, None), state)

    def stage(st):
        # while more features are active than one batch holds, each batch takes ``first_pass`` steps;
        # then the last batch iterates until done: one compiled loop body for every batch
        count = jnp.where(jnp.sum(active(st)) > tail, first_pass, iterations)
        return compacted(st, tail, count)

    return jax.lax.while_loop(lambda st: jnp.any(active(st)), stage, state)


def lk_batch(
    prev,
    nxt,
    points,
    guess=None,
    active=None,
    *,
    window,
    iterations,
    epsilon,
    margin,
    first_pass=None,
    tail=None,
    coarse_epsilon=None,
):
    """Track ``points`` ``(N, 2)`` from frame ``prev`` to ``nxt`` (level stacks), coarse to fine (Bouguet).

    At each level from the coarsest: the template window, its gradients and the gradient matrix G at the
    point in ``prev`` (gathered once per level), then Gauss-Newton steps on the displacement, resampling
    only ``nxt``, until a step is below ``epsilon`` px (at the levels above the finest: below
    ``max(epsilon, coarse_epsilon)`` level pixels, when given) or ``iterations`` steps (OpenCV's
    oscillation rule included); the displacement doubles into the next level. A coarse level only starts
    the next one, which refines its estimate anyway: on templeRing's views ``coarse_epsilon=0.05`` saves
    15-18% of the steps, and the features that pass a forward-backward check end within 0.03 px of where
    ``epsilon`` at every level puts them. Features with ``active`` False (default: all
    active) are not iterated (their output is meaningless).

    Not differentiable (a while loop); use :func:`implicit_displacement` on the result for derivatives.

    Returns:
        ``(q (N, 2), min eigenvalue (N,), iterations used (N,))``.
    """
    return _lk_batch(
        prev,
        nxt,
        points,
        active,
        window=window,
        iterations=iterations,
        epsilon=epsilon,
        margin=margin,
        guess=guess,
        first_pass=first_pass,
        tail=tail,
        coarse_epsilon=coarse_epsilon,
    )


def lk_batch_levels(
    prev,
    nxt,
    points,
    active=None,
    *,
    window,
    iterations,
    epsilon,
    margin,
    coarse_epsilon=None,
    templates: Templates | None = None,
    reuse: bool | jax.Array = False,
):
    """:func:`lk_batch`'s ``(q, min eigenvalue, iterations)``, then ``prev`` and ``nxt`` out of its loop.

    The same values, derivatives passing through; using them instead of the inputs afterwards spares XLA
    a copy of each atlas into the loop (two per frame in the tracker's scan).

    With ``templates`` (:class:`Templates` of ``points`` in ``prev``, say from an earlier call), a sixth
    output: where ``reuse`` (a bool, possibly traced) they are used instead of being taken from ``prev``
    and come back unchanged; otherwise the templates taken from ``prev`` come back in their place. The
    results are those of a call without them (when the given templates are those of ``points`` in
    ``prev``: :func:`level_templates`).
    """
    kw = dict(window=window, iterations=iterations, epsilon=epsilon, margin=margin)
    out = _lk_batch(
        prev,
        nxt,
        points,
        active,
        with_levels=True,
        coarse_epsilon=coarse_epsilon,
        templates=templates,
        reuse=jnp.asarray(reuse, bool),
        **kw,
    )
    return (*out[:5], out[5] if templates is not None else None)


def lk_iterations_per_level(
    prev, nxt, points, active=None, *, window, iterations, epsilon, margin, coarse_epsilon=None
):
    """:func:`lk_batch`'s ``(q, min eigenvalue, iterations)`` with the iterations per level ``(L + 1, N)``.

    Coarsest level first; for profiling the convergence.
    """
    kw = dict(window=window, iterations=iterations, epsilon=epsilon, margin=margin)
    return _lk_batch(prev, nxt, points, active, per_level=True, coarse_epsilon=coarse_epsilon, **kw)


def _lk_batch(
    prev,
    nxt,
    points,
    active,
    *,
    window,
    iterations,
    epsilon,
    margin,
    guess=None,
    first_pass=None,
    tail=None,
    per_level=False,
    with_levels=False,
    coarse_epsilon=None,
    templates=None,
    reuse: bool | jax.Array = False,
):
    if guess is None:
        guess = jnp.zeros_like(points)
    points = jax.lax.stop_gradient(points)
    if first_pass is None:
        first_pass = FIRST_PASS_SMALL if window <= SMALL_WINDOW else FIRST_PASS
    tail = TAIL if tail is None else tail
    n = points.shape[0]
    if active is None:
        active = jnp.ones((n,), bool)
    dtype = points.dtype
    levels = len(prev.geometry) - 1
    geo = jnp.asarray(prev.geometry, jnp.int32)  # (L + 1, 3)
    base_i = jnp.asarray(prev.base, jnp.int32)
    base_j = jnp.asarray(nxt.base, jnp.int32)
    kw = dict(window=window, margin=margin)
    coarse_eps = None if coarse_epsilon is None else max(float(epsilon), float(coarse_epsilon))

    def level(i, carry):
        g, used, mineig0, _, imgs0, saved = carry
        img_i = jax.lax.stop_gradient(imgs0[0])
        img_j = jax.lax.stop_gradient(imgs0[-1])
        lev = levels - i
        size, offset = _level_frame(geo, lev, dtype)
        pl = _level_points(points, geo, lev, margin, window)
        if saved is None:
            tpl, st = _level_template(img_i, base_i, pl, offset, window=window, margin=margin)
        else:  # the stored templates of this level, or fresh ones (then stored in their place)

            def fresh():
                return _level_template(img_i, base_i, pl, offset, window=window, margin=margin)

            tpl, st = jax.lax.cond(reuse, lambda: (saved[0][lev], saved[1][lev]), fresh)
            saved = (saved[0].at[lev].set(tpl), saved[1].at[lev].set(st))
        a, b, c, inv, mineig = (st[:, k] for k in range(5))
        state = (jnp.zeros((n,), jnp.int32), g, jnp.zeros((n, 2), dtype), ~active)
        k, d, _, _ = _iterate(
            state,
            (pl, tpl[:, 0], tpl[:, 1], tpl[:, 2], a, b, c, inv),
            iterations=iterations,
            first_pass=first_pass,
            tail=tail,
            img_j=img_j,
            column=base_j,
            size=size,
            offset=offset,
            epsilon=epsilon
            if coarse_eps is None
            else jnp.where(lev == 0, jnp.asarray(epsilon, dtype), jnp.asarray(coarse_eps, dtype)),
            **kw,
        )
        last = lev == 0
        used = used.at[i].set(k) if per_level else used + k
        return (jnp.where(last, d, 2.0 * d), used, jnp.where(last, mineig, mineig0), d, imgs0, saved)

    used0 = jnp.zeros((levels + 1, n) if per_level else (n,), jnp.int32)
    # the atlases ride in the loop state and come back out: closed over, they would be loop constants that
    # XLA copies into the loop (two atlas copies per frame); as passed-through state they are not copied
    # (one array when both frames share an atlas)
    imgs = (prev.atlas,) if prev.atlas is nxt.atlas else (prev.atlas, nxt.atlas)
    saved = None if templates is None else (templates.patch, templates.structure)
    init = (guess / (2.0**levels), used0, jnp.zeros((n,), dtype), guess, imgs, saved)
    _, used, mineig0, d, imgs, saved = jax.lax.fori_loop(0, levels + 1, level, init)
    out: tuple = (points + d, mineig0, used)
    if with_levels:
        out += (
            Levels(atlas=imgs[0], geometry=prev.geometry, base=prev.base),
            Levels(atlas=imgs[-1], geometry=nxt.geometry, base=nxt.base),
        )
    if saved is not None:
        out += (Templates(patch=saved[0], structure=saved[1]),)
    return out


def _residual(d, prev0, nxt0, p, window, margin, size, bases=(0.0, 0.0)):
    """LK optimality condition at level 0 for one feature: sum_w grad I (I - J(x + d)) (Bouguet eq. 28)."""
    pl = _clip_centre(p, size, margin, window)
    ci, cj = (jnp.asarray(b).astype(jnp.int32) for b in bases)
    tpl = window_patch(prev0, margin, pl, window, column=ci)
    jw = window_patch(nxt0, margin, _clip_centre(pl + d, size, margin, window), window, 1, column=cj)[0]
    e = tpl[0] - jw
    return jnp.stack([jnp.sum(e * tpl[1]), jnp.sum(e * tpl[2])])


def implicit_displacement(d_star, prev0, nxt0, p, *, window, margin, size, bases=(0, 0)):
    """``d_star`` ``(N, 2)`` (converged LK displacements) with derivatives by the implicit function theorem.

    At the optimum r(d; I, J, p) = 0, so dd = -(dr/dd)^{-1} (dr/dI dI + dr/dJ dJ + dr/dp dp).

    ``prev0``, ``nxt0`` are the level-0 stacks (image and derivatives; a :class:`Levels` atlas serves, level
    0 being at offset 0) of size ``size = (H, W)``, ``p`` ``(N, 2)`` the start points. ``bases``: the
    columns at which the two frames' level 0 start in ``prev0`` and ``nxt0`` (:attr:`Levels.base`).
    Reverse mode (custom VJP); the forward value is ``d_star`` unchanged.
    """

    @jax.custom_vjp
    def ident(d, prev0_, nxt0_, p_, bases_):
        return d

    def fwd(d, prev0_, nxt0_, p_, bases_):
        return d, (d, prev0_, nxt0_, p_, bases_)

    def bwd(saved, gbar):
        d, prev0_, nxt0_, p_, bases_ = saved

        def res(d1, a, b, q1):
            return _residual(d1, a, b, q1, window, margin, size, (bases_[0], bases_[1]))

        def r_all(dd, a, b, q):
            return jax.vmap(lambda d1, q1: res(d1, a, b, q1))(dd, q)

        jac = jax.vmap(jax.jacfwd(lambda d1, q1: res(d1, prev0_, nxt0_, q1)))(d, p_)
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        scale = jnp.sum(jac**2, axis=(1, 2))
        ok = jnp.abs(det) > 1e-12 * scale + 1e-300
        sdet = jnp.where(ok, det, 1.0)
        # lambda solves J^T lambda = gbar
        lu = jnp.where(ok, (jac[:, 1, 1] * gbar[:, 0] - jac[:, 1, 0] * gbar[:, 1]) / sdet, 0.0)
        lv = jnp.where(ok, (-jac[:, 0, 1] * gbar[:, 0] + jac[:, 0, 0] * gbar[:, 1]) / sdet, 0.0)
        lam = jnp.stack([lu, lv], axis=-1)
        _, vjp = jax.vjp(lambda a, b, q: r_all(d, a, b, q), prev0_, nxt0_, p_)
        ga, gb, gq = vjp(-lam)
        return jnp.zeros_like(d), ga, gb, gq, jnp.zeros_like(bases_)

    ident.defvjp(fwd, bwd)
    b = jax.lax.stop_gradient(jnp.stack([jnp.asarray(x, p.dtype) for x in bases]))
    return ident(jax.lax.stop_gradient(d_star), prev0, nxt0, p, b)


def _window_offsets(w, dtype):
    """``(wu, wv)`` ``(1, w * w)``: the window pixels' offsets from its centre (row-major, v then u)."""
    off = jnp.arange(w, dtype=dtype) - (w - 1) / 2.0
    wv, wu = jnp.meshgrid(off, off, indexing="ij")
    return wu.reshape(1, -1), wv.reshape(1, -1)


def affine_template(template):
    """The constant part of the affine check for templates ``(N, 3, w, w)`` (intensity, dI/du, dI/dv).

    Returns ``(N, 8, 8)``: the inverse of the Gauss-Newton matrix A^T A of the inverse compositional
    alignment (Baker & Matthews 2004, section 3.2) with a gain and a bias, whose Jacobian A
    ``(w^2, 8)`` = [T_u w_u, T_u w_v, T_v w_u, T_v w_v, T_u, T_v, T, 1] depends on the template only;
    it is computed once, when the template is taken (:func:`affine_dissimilarity`).
    """
    n, _, w, _ = template.shape
    dtype = template.dtype
    wu, wv = _window_offsets(w, dtype)
    t, tu, tv = (template[:, k].reshape(n, -1) for k in range(3))
    jac = jnp.stack([tu * wu, tu * wv, tv * wu, tv * wv, tu, tv, t, jnp.ones_like(t)], axis=-1)
    # A^T A as one batched product (36 separate window sums compiled three times as long)
    mat = jnp.einsum("nki,nkj->nij", jac, jac, precision=jax.lax.Precision.HIGHEST)
    tr = jnp.trace(mat, axis1=1, axis2=2)[:, None, None]
    mat = mat + (1e-6 * tr + 1e-12) * jnp.eye(8, dtype=dtype)[None]
    return _spd_inverse(mat)


def _spd_inverse(mat):
    """Inverses of symmetric positive definite matrices ``(N, k, k)``: Gauss-Jordan, one loop over the pivots.

    No pivoting is needed for a positive definite matrix; one compiled loop body instead of the LU
    factorization and triangular solves of ``jnp.linalg.inv`` (a quarter of its compile time).
    """
    k = mat.shape[-1]
    rows = jnp.arange(k)[None, :, None]

    def body(i, state):
        a, b = state
        piv = a[:, i, i][:, None]
        row_a, row_b = a[:, i, :] / piv, b[:, i, :] / piv
        col = a[:, :, i][:, :, None]
        a = jnp.where(rows == i, row_a[:, None, :], a - col * row_a[:, None, :])
        b = jnp.where(rows == i, row_b[:, None, :], b - col * row_b[:, None, :])
        return a, b

    eye = jnp.broadcast_to(jnp.eye(k, dtype=mat.dtype), mat.shape)
    return jax.lax.fori_loop(0, k, body, (mat, eye))[1]


def affine_dissimilarity(
    template, inverse, stack0, q, D, *, margin, iterations=1, column: int | jax.Array = 0
):
    """Shi & Tomasi's affine check of ``template`` against a frame: :func:`affine_align` less the shift.

    Returns:
        ``(dissimilarity (N,), D (N, 4))``.
    """
    dis, D, _ = affine_align(
        template, inverse, stack0, q, D, margin=margin, iterations=iterations, column=column
    )
    return dis, D


def affine_align(template, inverse, stack0, q, D, *, margin, iterations=1, column: int | jax.Array = 0):
    """Shi & Tomasi's affine check of ``template`` ``(N, 3, w, w)`` (the first appearance) against a frame.

    Aligns the template to the level-0 stack at ``q`` ``(N, 2)`` by an affine warp x = q + e + (1 + D) w
    with a gain and a bias, and measures what is left. The alignment is inverse compositional (Baker &
    Matthews 2004, section 3.2): each Gauss-Newton step linearizes the template, not the frame, so its
    matrix is the constant ``inverse`` (:func:`affine_template`), and a step costs one bilinear sample of
    the frame's intensity per window pixel and eight sums; the step (dD, de) solves
    g T(x + dD w + de) + b = J(warp(x)) to first order and the warp is composed with its inverse. The
    ``iterations`` steps start from the previous ``D`` ``(N, 4)`` and the translation ``q``.

    Returns:
        ``(dissimilarity (N,), D (N, 4), e (N, 2))``: dissimilarity = sqrt(1 - ncc^2) of the aligned patches,
        0 for a perfect match and about 1 for unrelated texture; D the new affine part (row-major 2x2); e
        the shift of the window centre from ``q`` (clipped to half the window). ``column``: where the frame
        starts in ``stack0`` (:attr:`Levels.base`).
    """
    n, _, w, _ = template.shape
    dtype = q.dtype
    half = (w - 1) / 2.0
    wu, wv = _window_offsets(w, dtype)
    t, tu, tv = (template[:, k].reshape(n, -1) for k in range(3))
    tc = t - jnp.mean(t, axis=1, keepdims=True)

    def warp(D, e):
        xu = q[:, 0:1] + e[:, 0:1] + (1 + D[:, 0:1]) * wu + D[:, 1:2] * wv
        xv = q[:, 1:2] + e[:, 1:2] + D[:, 2:3] * wu + (1 + D[:, 3:4]) * wv
        return jnp.stack([xu, xv], axis=-1)

    def step(state, _):
        D, e = state
        j = sample_points(stack0, margin, warp(D, e), column, channels=1)[0]  # (N, w*w)
        ju, jv = j * tu, j * tv
        rhs = jnp.stack(
            [
                jnp.sum(ju * wu, 1),
                jnp.sum(ju * wv, 1),
                jnp.sum(jv * wu, 1),
                jnp.sum(jv * wv, 1),
                jnp.sum(ju, 1),
                jnp.sum(jv, 1),
                jnp.sum(j * t, 1),
                jnp.sum(j, 1),
            ],
            axis=1,
        )
        x = jnp.einsum("nij,nj->ni", inverse, rhs)  # (g dD, g de, g, b)
        g = x[:, 6:7]
        g = jnp.where(jnp.abs(g) > 1e-3, g, 1e-3)
        dd, de = x[:, :4] / g, x[:, 4:6] / g
        # W(p) o W(dp)^-1: (1 + D') = (1 + D)(1 + dD)^-1, e' = e - (1 + D') de
        a, b, c, d = 1 + dd[:, 0], dd[:, 1], dd[:, 2], 1 + dd[:, 3]
        det = a * d - b * c
        det = jnp.where(jnp.abs(det) > 1e-6, det, 1e-6)
        ia, ib, ic, id_ = d / det, -b / det, -c / det, a / det
        m0, m1, m2, m3 = 1 + D[:, 0], D[:, 1], D[:, 2], 1 + D[:, 3]
        n0, n1 = m0 * ia + m1 * ic, m0 * ib + m1 * id_
        n2, n3 = m2 * ia + m3 * ic, m2 * ib + m3 * id_
        eu = e[:, 0] - (n0 * de[:, 0] + n1 * de[:, 1])
        ev = e[:, 1] - (n2 * de[:, 0] + n3 * de[:, 1])
        D = jnp.clip(jnp.stack([n0 - 1, n1, n2, n3 - 1], axis=1), -0.5, 0.5)
        e = jnp.clip(jnp.stack([eu, ev], axis=1), -half, half)
        return (D, e), None

    (D, e), _ = jax.lax.scan(step, (D, jnp.zeros((n, 2), dtype)), None, length=iterations)
    jx = sample_points(stack0, margin, warp(D, e), column, channels=1)[0]
    jc = jx - jnp.mean(jx, axis=1, keepdims=True)
    num = jnp.sum(jc * tc, axis=1)
    den = jnp.sqrt(jnp.sum(jc * jc, axis=1) * jnp.sum(tc * tc, axis=1))
    ok = den > 1e-12
    ncc = jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
    dis = jnp.sqrt(jnp.clip(1.0 - ncc * ncc, 0.0, 1.0))
    dis = jnp.where(ncc < 0, 1.0, dis)
    return dis, D, e
