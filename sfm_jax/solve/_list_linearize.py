"""Residuals, per-observation Jacobian blocks (forward mode) and the normal equations' sums."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from ._blockops import apply_t, camera_gram, outer, outer_sym, seg, unpack_sym
from ._losses import scale_factor
from ._observation_layout import Layout
from ._options import Behind


class Blocks(eqx.Module):
    """Per-observation Jacobian blocks and residuals at one linearisation point."""

    r: jax.Array
    """``(N, 2)`` residuals."""
    Jc: jax.Array
    """``(N, 2, dc)`` camera blocks."""
    Jp: jax.Array
    """``(N, 2, 3)`` point blocks."""
    Js: jax.Array
    """``(N, 2, ns)`` shared-intrinsics blocks."""


def camera_coords(R, T, S, lay: Layout):
    """``q = R_c s_p`` and ``X = q + T_c`` as lists of three ``(N,)`` arrays."""
    Rc = R[lay.cam]
    s = S[lay.pt]
    t = T[lay.cam]
    q = [Rc[:, k, 0] * s[:, 0] + Rc[:, k, 1] * s[:, 1] + Rc[:, k, 2] * s[:, 2] for k in range(3)]
    return q, [q[k] + t[:, k] for k in range(3)], Rc


class Spec(eqx.Module):
    """Static description of the parametrisation (which intrinsics are free, shared or per camera)."""

    project: Callable[..., tuple[Any, Any]] = eqx.field(static=True)
    """The camera model's projection function."""
    num_intrinsics: int = eqx.field(static=True)
    """K."""
    free: tuple = eqx.field(static=True)
    """Indices of the free intrinsics."""
    shared: bool = eqx.field(static=True)
    """Whether intrinsics are shared by all cameras."""
    loss: str = eqx.field(static=True)
    """Robust loss name."""
    behind: Behind = eqx.field(static=True, default="drop")
    """``"drop"``: observations with ``Z <= 0`` have residual 0 (COLMAP / Ceres); ``"keep"``: projected
    by the formula whatever the sign of ``Z`` (BAL's definition)."""
    jacobian_dtype: str | None = eqx.field(static=True, default=None)
    """A dtype (e.g. ``"float32"``) in which the Jacobian blocks are computed and stored (the residuals,
    and every sum of the blocks' products, stay in the input dtype); ``None``: the input dtype."""

    @property
    def dc(self) -> int:
        """Camera block size."""
        return 6 + (0 if self.shared else len(self.free))

    @property
    def ns(self) -> int:
        """Shared block size."""
        return len(self.free) if self.shared else 0


def intrinsics_per_obs(kc, ks, base, spec: Spec, lay: Layout):
    """The K intrinsics per observation (``(N,)`` arrays or scalars), free values substituted."""
    out = []
    pos = {j: a for a, j in enumerate(spec.free)}
    for j in range(spec.num_intrinsics):
        if spec.shared:
            out.append(ks[pos[j]] if j in pos else base[j])
        else:
            out.append(kc[lay.cam, pos[j]] if j in pos else base[lay.cam, j])
    return out


def _residual_fn(obs, spec: Spec, scale):
    def res(X, Y, Z, kfree, kall):
        k = list(kall)
        for a, j in enumerate(spec.free):
            k[j] = kfree[a]
        if spec.behind == "drop":
            valid = Z > 0
            Zs = jnp.where(valid, Z, jnp.ones_like(Z))
            u, v = spec.project(X, Y, Zs, tuple(k))
            eu = jnp.where(valid, u - obs[:, 0], 0.0)
            ev = jnp.where(valid, v - obs[:, 1], 0.0)
        else:
            Zs = jnp.where(Z == 0, jnp.ones_like(Z), Z)
            u, v = spec.project(X, Y, Zs, tuple(k))
            eu = jnp.where(Z == 0, jnp.inf, u - obs[:, 0])
            ev = jnp.where(Z == 0, jnp.inf, v - obs[:, 1])
        if spec.loss != "squared":
            f = scale_factor(spec.loss, eu * eu + ev * ev, scale)
            eu, ev = f * eu, f * ev
        return eu, ev

    return res


def residuals(R, T, kc, ks, S, base, obs, spec: Spec, lay: Layout, scale):
    """``(N, 2)`` robust residuals (sorted order)."""
    _, X, _ = camera_coords(R, T, S, lay)
    kall = intrinsics_per_obs(kc, ks, base, spec, lay)
    kfree = [kall[j] for j in spec.free]
    eu, ev = _residual_fn(obs, spec, scale)(X[0], X[1], X[2], kfree, kall)
    return jnp.stack([eu, ev], axis=-1)


def half_cost(R, T, kc, ks, S, base, obs, spec, lay, scale):
    """``0.5 sum |r_i|^2`` (``inf`` when not finite)."""
    r = residuals(R, T, kc, ks, S, base, obs, spec, lay, scale)
    c = 0.5 * jnp.sum(r * r)
    return jnp.where(jnp.isfinite(c), c, jnp.inf)


def linearize(R, T, kc, ks, S, base, obs, spec: Spec, lay: Layout, scale) -> Blocks:
    """Residuals and Jacobian blocks at ``(R, T, kc, ks, S)`` by forward mode, one pass."""
    q, X, Rc = camera_coords(R, T, S, lay)
    kall = intrinsics_per_obs(kc, ks, base, spec, lay)
    N = X[0].shape[0]
    kfree = [jnp.broadcast_to(kall[j], (N,)) for j in spec.free]
    res = _residual_fn(obs, spec, scale)
    nf = len(kfree)
    primals = jnp.stack([*X, *kfree])  # (3 + nf, N)
    r64 = None
    if spec.jacobian_dtype is not None:
        # residuals in the input dtype; the derivatives evaluated (and stored) in ``jacobian_dtype``: the
        # linearisation is bound by memory traffic over its many per-observation intermediates
        jd = jnp.dtype(spec.jacobian_dtype)
        r64 = res(X[0], X[1], X[2], kfree, kall)
        primals = primals.astype(jd)
        kall = [jnp.asarray(k).astype(jd) for k in kall]
        res = _residual_fn(obs.astype(jd), spec, jnp.asarray(scale).astype(jd))
        q = [v.astype(jd) for v in q]
        Rc = Rc.astype(jd)

    def f(v):
        return jnp.stack(res(v[0], v[1], v[2], [v[3 + a] for a in range(nf)], kall), axis=-1)

    r, f_jvp = jax.linearize(f, primals)
    basis = jnp.broadcast_to(jnp.eye(3 + nf, dtype=primals.dtype)[:, :, None], (3 + nf, 3 + nf, N))
    d = jax.vmap(f_jvp)(basis)  # (3 + nf, N, 2)
    cols = [d[t] for t in range(3 + nf)]
    r = (r[:, 0], r[:, 1]) if r64 is None else r64
    A = cols[:3]
    Bk = cols[3:]
    rot = [
        -A[1] * q[2][:, None] + A[2] * q[1][:, None],
        A[0] * q[2][:, None] - A[2] * q[0][:, None],
        -A[0] * q[1][:, None] + A[1] * q[0][:, None],
    ]
    cam_cols = rot + A + ([] if spec.shared else Bk)
    Jc = jnp.stack(cam_cols, axis=-1)
    Jp = jnp.stack(
        [A[0] * Rc[:, 0, m, None] + A[1] * Rc[:, 1, m, None] + A[2] * Rc[:, 2, m, None] for m in range(3)],
        axis=-1,
    )
    Js = jnp.stack(Bk, axis=-1) if spec.shared and nf else jnp.zeros((N, 2, 0), X[0].dtype)
    return Blocks(r=jnp.stack(r, axis=-1), Jc=Jc, Jp=Jp, Js=Js)


class Normal(eqx.Module):
    """The undamped normal equations' blocks and gradient."""

    U: jax.Array | None
    """``(C, dc, dc)``, or None where only the reduced system's diagonal blocks are needed (they are
    then summed directly, :func:`~sfm_jax.solve._list_reduced.schur_diagonal`)."""
    dU: jax.Array
    """``(C, dc)`` the diagonal of ``U``."""
    V: jax.Array
    """``(P, 3, 3)``."""
    Ucs: jax.Array
    """``(C, dc, ns)``."""
    Uss: jax.Array
    """``(ns, ns)``."""
    gc: jax.Array
    """``(C, dc)``."""
    gp: jax.Array
    """``(P, 3)``."""
    gs: jax.Array
    """``(ns,)``."""


def normal_equations(b: Blocks, lay: Layout, camera_blocks: bool = True) -> Normal:
    """Sum the per-observation blocks into cameras, points and the shared block.

    ``camera_blocks``: whether to form the camera blocks ``U`` (False: only their diagonal, for a solve
    that forms the reduced system's diagonal blocks directly).
    """
    C, P = lay.num_cameras, lay.num_points
    dc = b.Jc.shape[-1]
    if camera_blocks:
        Jr = jnp.concatenate([b.Jc, b.r[:, :, None]], axis=-1)
        G = camera_gram(b.Jc, Jr, lay)
        U, gc = G[:, :, :dc], G[:, :, dc]
        dU = jnp.diagonal(U, axis1=1, axis2=2)
    else:
        U = None
        Jc = b.Jc.astype(b.r.dtype)
        cg = seg(jnp.concatenate([apply_t(Jc, b.r), jnp.sum(Jc * Jc, axis=1)], axis=-1), lay.cam, C)
        gc, dU = cg[:, :dc], cg[:, dc:]
    pt = seg(jnp.concatenate([outer_sym(b.Jp), apply_t(b.Jp, b.r)], axis=-1), lay.pt, P, True)
    V, gp = unpack_sym(pt[:, :6], 3), pt[:, 6:]
    Ucs = seg(outer(b.Jc, b.Js), lay.cam, C)
    Uss = jnp.sum(outer(b.Js, b.Js), axis=0)
    gs = jnp.sum(apply_t(b.Js, b.r), axis=0)
    return Normal(U=U, dU=dU, V=V, Ucs=Ucs, Uss=Uss, gc=gc, gp=gp, gs=gs)


def damping(ne: Normal, lo=1e-6, hi=1e32):
    """Ceres' scaling: the diagonals of the camera, point and shared blocks clamped to ``[lo, hi]``."""
    dc = jnp.clip(ne.dU, lo, hi)
    dp = jnp.clip(jnp.diagonal(ne.V, axis1=1, axis2=2), lo, hi)
    ds = jnp.clip(jnp.diagonal(ne.Uss), lo, hi)
    return dc, dp, ds
