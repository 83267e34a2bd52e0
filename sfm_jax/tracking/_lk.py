"""Pyramidal Lucas-Kanade between two frames (Bouguet 2000), its implicit derivative, the affine check.

Shi & Tomasi's affine dissimilarity (CVPR 1994) is here too. Frames come as *levels*: for each pyramid level
``l`` the image ``(H_l + 2 m, W_l + 2 m)`` padded by ``m`` pixels (:func:`level_images`); window
derivatives are taken on the sampled windows. Everything is vmapped over features; nothing branches in
Python on traced values.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pyramid import pad, pyramid, sample_points, scharr, window_patch, window_patch_with_gradient

__all__ = [
    "level_images",
    "gradient_stack",
    "margin_for",
    "lk_batch",
    "implicit_displacement",
    "affine_dissimilarity",
]


def margin_for(window: int, affine_window: int) -> int:
    """Padding (pixels) so that every window sample near the image stays inside the padded array."""
    return max(window, affine_window) + 3


def level_images(image: jax.Array, levels: int, margin: int) -> list[jax.Array]:
    """Pyramid of ``image`` (``levels + 1`` images), each padded by ``margin`` (edge replication)."""
    return [pad(img, margin) for img in pyramid(image, levels)]


def gradient_stack(image: jax.Array, margin: int) -> jax.Array:
    """``(3, H + 2m, W + 2m)``: the image and its Scharr derivatives, padded (for the affine check)."""
    gu, gv = scharr(image)
    return pad(jnp.stack([image, gu, gv]), margin)


def _clip_centre(c, stack, margin, win):
    """Keep the window of a centre inside the padded level (centres far outside are lost anyway)."""
    hp, wp = stack.shape[-2:]
    lim = margin - (win - 1) / 2.0 - 1.0
    lo = -lim
    hi_u = wp - 2 * margin - 1 + lim
    hi_v = hp - 2 * margin - 1 + lim
    return jnp.stack([jnp.clip(c[0], lo, hi_u), jnp.clip(c[1], lo, hi_v)])


def _structure(tpl):
    """Spatial gradient matrix G (Bouguet eq. 24) of a template ``(3, w, w)`` and its min eigenvalue / px."""
    gu, gv = tpl[1], tpl[2]
    a, b, c = jnp.sum(gu * gu), jnp.sum(gu * gv), jnp.sum(gv * gv)
    n = gu.size
    mineig = 0.5 * ((a + c) - jnp.sqrt((a - c) ** 2 + 4.0 * b * b)) / n
    det = a * c - b * b
    return a, b, c, det, mineig


def _lk_one(prev, nxt, p, guess, *, window, iterations, epsilon, margin, min_det):
    """One feature: Bouguet's coarse-to-fine iteration. Returns (q, min eigenvalue at level 0, iters)."""
    levels = len(prev) - 1
    dtype = p.dtype
    g = guess / (2.0**levels)
    mineig0 = jnp.zeros((), dtype)
    used = jnp.zeros((), jnp.int32)
    for lev in range(levels, -1, -1):
        scale = 2.0**lev
        pl = _clip_centre(p / scale, prev[lev], margin, window)
        tpl = window_patch_with_gradient(prev[lev], margin, pl, window)
        a, b, c, det, mineig = _structure(tpl)
        ok = det > min_det * (a + c + 1e-30) ** 2
        inv = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
        img_j = nxt[lev]

        def cond(state):
            k, _, _, done = state
            return (k < iterations) & ~done

        def body(state, pl=pl, tpl=tpl, a=a, b=b, c=c, inv=inv, img_j=img_j):
            k, d, prev_step, _ = state
            centre = _clip_centre(pl + d, img_j, margin, window)
            jw = window_patch(img_j, margin, centre, window)
            e = tpl[0] - jw
            bu, bv = jnp.sum(e * tpl[1]), jnp.sum(e * tpl[2])
            step = inv * jnp.stack([c * bu - b * bv, a * bv - b * bu])
            # OpenCV's rule for oscillation: a step that undoes the previous one is halved and ends
            osc = (k > 0) & jnp.all(jnp.abs(step + prev_step) < epsilon)
            step = jnp.where(osc, 0.5 * step, step)
            d = centre - pl + step
            done = osc | (jnp.sum(step * step) < epsilon * epsilon)
            return k + 1, d, step, done

        zero2 = jnp.zeros((2,), dtype)
        k, d, _, _ = jax.lax.while_loop(cond, body, (jnp.int32(0), g, zero2, jnp.asarray(False)))
        used = used + k
        if lev > 0:
            g = 2.0 * d
        else:
            mineig0 = mineig
    return p + d, mineig0, used


def lk_batch(prev, nxt, points, guess=None, *, window, iterations, epsilon, margin):
    """Track ``points`` ``(N, 2)`` from the frame ``prev`` to ``nxt`` (levels).

    Not differentiable (a while loop); use :func:`implicit_displacement` on the result for derivatives.

    Returns:
        ``(q (N, 2), min eigenvalue (N,), iterations used (N,))``.
    """
    if guess is None:
        guess = jnp.zeros_like(points)
    min_det = jnp.finfo(points.dtype).eps * 16
    f = jax.vmap(
        lambda p, g0: _lk_one(
            prev,
            nxt,
            p,
            g0,
            window=window,
            iterations=iterations,
            epsilon=epsilon,
            margin=margin,
            min_det=min_det,
        )
    )
    return f(points, guess)


def _residual(d, prev0, nxt0, p, window, margin):
    """LK optimality condition at level 0 for one feature: sum_w grad I (I - J(x + d)) (Bouguet eq. 28)."""
    pl = _clip_centre(p, prev0, margin, window)
    tpl = window_patch_with_gradient(prev0, margin, pl, window)
    jw = window_patch(nxt0, margin, _clip_centre(pl + d, nxt0, margin, window), window)
    e = tpl[0] - jw
    return jnp.stack([jnp.sum(e * tpl[1]), jnp.sum(e * tpl[2])])


def implicit_displacement(d_star, prev0, nxt0, p, *, window, margin):
    """``d_star`` ``(N, 2)`` (converged LK displacements) with derivatives by the implicit function theorem.

    At the optimum r(d; I, J, p) = 0, so dd = -(dr/dd)^{-1} (dr/dI dI + dr/dJ dJ + dr/dp dp).

    ``prev0``, ``nxt0`` are the level-0 stacks (image and derivatives), ``p`` ``(N, 2)`` the start points.
    Reverse mode (custom VJP); the forward value is ``d_star`` unchanged.
    """
    res = jax.vmap(lambda d, q: _residual(d, prev0, nxt0, q, window, margin))

    @jax.custom_vjp
    def ident(d, prev0_, nxt0_, p_):
        return d

    def fwd(d, prev0_, nxt0_, p_):
        return d, (d, prev0_, nxt0_, p_)

    def bwd(saved, gbar):
        d, prev0_, nxt0_, p_ = saved

        def r_all(dd, a, b, q):
            return jax.vmap(lambda d1, q1: _residual(d1, a, b, q1, window, margin))(dd, q)

        jac = jax.vmap(jax.jacfwd(lambda d1, q1: _residual(d1, prev0_, nxt0_, q1, window, margin)))(d, p_)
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
        return jnp.zeros_like(d), ga, gb, gq

    ident.defvjp(fwd, bwd)
    del res
    return ident(jax.lax.stop_gradient(d_star), prev0, nxt0, p)


def affine_dissimilarity(template, stack0, q, D, *, margin, iterations=4):
    """Shi & Tomasi's affine check of ``template`` ``(N, w, w)`` (the first appearance) against a frame.

    Aligns the template to the level-0 stack at ``q`` ``(N, 2)`` by an affine warp x = q + e + (1 + D) w
    with a gain and a bias
    (Gauss-Newton, ``iterations`` steps from the previous ``D`` ``(N, 4)``), and measure what is left.

    Returns:
        ``(dissimilarity (N,), D (N, 4))``: dissimilarity = sqrt(1 - ncc^2) of the aligned patches, 0 for a
        perfect match and about 1 for unrelated texture; D the new affine part (row-major 2x2).
    """
    n, w, _ = template.shape
    dtype = q.dtype
    half = (w - 1) / 2.0
    off = jnp.arange(w, dtype=dtype) - half
    wv, wu = jnp.meshgrid(off, off, indexing="ij")
    wu, wv = wu.reshape(1, -1), wv.reshape(1, -1)
    T = template.reshape(n, -1)
    Tc = T - jnp.mean(T, axis=1, keepdims=True)

    def warp(D, e):
        xu = q[:, 0:1] + e[:, 0:1] + (1 + D[:, 0:1]) * wu + D[:, 1:2] * wv
        xv = q[:, 1:2] + e[:, 1:2] + D[:, 2:3] * wu + (1 + D[:, 3:4]) * wv
        return jnp.stack([xu, xv], axis=-1)

    def step(state, _):
        D, e = state
        s = sample_points(stack0, margin, warp(D, e))  # (3, N, w*w)
        Jx, Ju, Jv = s[0], s[1], s[2]
        A = jnp.stack([Ju * wu, Ju * wv, Jv * wu, Jv * wv, Ju, Jv, T, jnp.ones_like(T)], axis=-1)
        # model: J(x(theta)) ~ gain * T + bias; unknowns: dD, de, gain, bias (gain and bias solved fresh)
        rhs = -Jx  # J + A[:, :6] dtheta - gain T - bias = 0
        A = A.at[..., 6].multiply(-1.0).at[..., 7].multiply(-1.0)
        N = jnp.einsum("npi,npj->nij", A, A)
        b = jnp.einsum("npi,np->ni", A, rhs)
        tr = jnp.trace(N, axis1=1, axis2=2)[:, None, None]
        N = N + (1e-6 * tr + 1e-12) * jnp.eye(8, dtype=dtype)[None]
        x = jnp.linalg.solve(N, b[..., None])[..., 0]
        D = jnp.clip(D + x[:, :4], -0.5, 0.5)
        e = jnp.clip(e + x[:, 4:6], -half, half)
        return (D, e), None

    (D, e), _ = jax.lax.scan(step, (D, jnp.zeros((n, 2), dtype)), None, length=iterations)
    Jx = sample_points(stack0[:1], margin, warp(D, e))[0]
    Jc = Jx - jnp.mean(Jx, axis=1, keepdims=True)
    num = jnp.sum(Jc * Tc, axis=1)
    den = jnp.sqrt(jnp.sum(Jc * Jc, axis=1) * jnp.sum(Tc * Tc, axis=1))
    ok = den > 1e-12
    ncc = jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
    dis = jnp.sqrt(jnp.clip(1.0 - ncc * ncc, 0.0, 1.0))
    dis = jnp.where(ncc < 0, 1.0, dis)
    return dis, D
