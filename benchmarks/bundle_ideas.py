"""Measured ideas for a faster ``sj.bundle_adjust`` on BAL problem-49 (issue 15's 2x-Ceres target).

Each section times alternatives against the engine's current code, interleaved (A, B, A, B, ...) in one
process, as the minimum over repeats of the process CPU time (all threads) and of the wall time:

* ``rejections``: how many LM steps each solver rejects (a rejected step re-linearises at the same point:
  caching the Jacobian only pays when there are rejections);
* ``forcing``: PCG's forcing term ``cg_rtol`` (Ceres' eta): LM steps, CG iterations, final cost, time;
* ``reduced_matrix``: forming the explicit reduced camera matrix: the engine's chunked camera-pair tables
  against one flat block-sorted list of observation pairs summed by a sorted segment sum (float64 and
  float32), and the pair gathers alone;
* ``matvec``: one implicit Schur-complement product ``S x``: the engine's (N, 2, d) blocks against a
  structure-of-arrays layout (one (N,) array per block entry), the per-observation ``W_i = Jc_i^T Jp_i``
  form, and float32 blocks;
* ``linearize``: the engine's ``jax.linearize`` + ``vmap`` over the basis against one ``jax.jvp`` per
  argument;
* ``step``: one whole jitted ``BundleLM.step`` with and without the optimisation barrier after the
  linearisation (the engine has it since the fourth session); the whole-solve table also has a row
  without it, and rows with ``schur_precision="float32"``.

Usage::

    python benchmarks/bundle_ideas.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
BAL = Path(os.environ.get("SFM_JAX_BAL", "/work/shared/data/bal")) / "problem-49-7776-pre.txt"


def _interleaved(cases, repeats):
    """``{name: (cpu_ms, wall_ms)}``: minimum over ``repeats`` rounds of each case, run in turn."""
    import jax

    best = {name: [float("inf"), float("inf")] for name in cases}
    for f, a in cases.values():
        jax.block_until_ready(f(*a))
    for _ in range(repeats):
        for name, (f, a) in cases.items():
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(f(*a))
            best[name][0] = min(best[name][0], 1e3 * (time.process_time() - c))
            best[name][1] = min(best[name][1], 1e3 * (time.perf_counter() - t))
    return {k: tuple(v) for k, v in best.items()}


def _setup():
    import jax.numpy as jnp

    import sfm_jax as sj
    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle import _solve as so
    from sfm_jax.intrinsics import get_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = sj.io.load_bal(str(BAL))
    model = get_model("bal")
    shared, free, base = so._intrinsics_layout(prob, model, None, ())
    spec = ln.Spec(project=model.project, num_intrinsics=3, free=free, shared=shared, loss="squared")
    lay = so.analyze(prob, pairs=True)
    kc = base[:, jnp.asarray(free)]
    ks = jnp.zeros((0,), kc.dtype)
    obs = prob.observations[lay.order]
    return prob, spec, lay, base, kc, ks, obs


def solves(prob, etas):
    """Whole steady solves: the rejection counts and the forcing-term sweep."""
    import jax

    import sfm_jax as sj
    from sfm_jax.bundle import _lm

    barrier = _lm.optimization_barrier
    rows = []
    runs = [("cholesky", 0.1, "float64")] + [("pcg", e, "float64") for e in etas]
    runs += [("cholesky", 0.1, "float32"), ("pcg", 0.1, "float32")]
    lays = {m: sj.bundle.analyze(prob, pairs=m == "cholesky") for m in ("cholesky", "pcg")}

    def run(m, eta, prec):
        r = sj.bundle_adjust(
            prob, camera_model="bal", linear_solver=m, cg_rtol=eta, schur_precision=prec[:7], layout=lays[m]
        )
        jax.block_until_ready(r.problem.points)
        return r

    for k in runs:
        run(*k)
    best = {k: [float("inf"), float("inf"), None] for k in runs}
    for _ in range(2):
        for k in runs:
            t, c = time.perf_counter(), time.process_time()
            r = run(*k)
            best[k][0] = min(best[k][0], time.process_time() - c)
            best[k][1] = min(best[k][1], time.perf_counter() - t)
            best[k][2] = r
    # the engine without the optimisation barrier after its linearisation: retraced, so timed after the
    # interleaved runs (best of 2 after a warm-up), then the barrier restored
    _lm.optimization_barrier = lambda x: x
    jax.clear_caches()
    k = ("pcg", 0.1, "float64, no barrier (run last)")
    run(*k)
    best[k] = [float("inf"), float("inf"), None]
    for _ in range(2):
        t, c = time.perf_counter(), time.process_time()
        r = run(*k)
        best[k] = [min(best[k][0], time.process_time() - c), min(best[k][1], time.perf_counter() - t), r]
    _lm.optimization_barrier = barrier
    jax.clear_caches()
    for (m, eta, prec), (cpu, wall, r) in best.items():
        rows.append(
            {
                "solver": m,
                "cg_rtol": eta if m == "pcg" else None,
                "schur_precision": prec,
                "cpu_s": cpu,
                "wall_s": wall,
                "lm_steps": int(r.stats.num_steps),
                "rejected": int(r.stats.num_rejected),
                "cg_iterations": int(r.stats.cg_iterations),
                "final_cost": float(r.stats.final_cost),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def kernels(prob, spec, lay, base, kc, ks, obs, repeats):
    """The kernel-level alternatives (reduced matrix, matvec, linearisation, whole step)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sfm_jax.bundle import _blockops as bo
    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle import _solve as so

    R, T, S = prob.rotations, prob.translations, prob.points
    scale, mu = jnp.asarray(1.0), jnp.asarray(1e-4)
    lin = jax.jit(lambda R, T, kc, ks, S, lay: ln.linearize(R, T, kc, ks, S, base, obs, spec, lay, scale))
    b = lin(R, T, kc, ks, S, lay)
    ne = jax.jit(ln.normal_equations)(b, lay)
    diag = ln.damping(ne)
    Binv = ln.point_inverse(ne, mu, diag[1])
    C, P, N = lay.num_cameras, lay.num_points, b.Jc.shape[0]
    out = {}

    # --- reduced matrix: one flat list of same-point observation pairs, sorted by camera-pair block
    cam, pt = np.asarray(lay.cam), np.asarray(lay.pt)
    counts = np.bincount(pt, minlength=P)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    li, lj = [], []
    for n in np.unique(counts[counts > 1]):
        a, c = np.triu_indices(int(n), 1)
        sel = starts[counts == n]
        li.append((sel[:, None] + a[None]).ravel())
        lj.append((sel[:, None] + c[None]).ravel())
    pi, pj = np.concatenate(li), np.concatenate(lj)
    sw = cam[pi] > cam[pj]
    pi, pj = np.where(sw, pj, pi), np.where(sw, pi, pj)
    keep = cam[pi] != cam[pj]
    pi, pj = pi[keep], pj[keep]
    blk = cam[pi] * C + cam[pj]
    o = np.argsort(blk, kind="stable")
    pi, pj, blk = pi[o], pj[o], blk[o]
    ub, bk = np.unique(blk, return_inverse=True)
    PI, PJ, BK = (jnp.asarray(x, jnp.int32) for x in (pi, pj, bk))

    def yw(b, Binv):
        W = bo.outer(b.Jc, b.Jp)
        return bo.mat_mul(W, Binv[lay.pt]), W

    def flat(b, Binv, PI, PJ, BK, dt):
        Y, W = jax.lax.optimization_barrier(tuple(x.astype(dt) for x in yw(b, Binv)))
        prod = jnp.einsum("nas,nbs->nab", Y[PI], W[PJ])
        return jax.ops.segment_sum(prod, BK, len(ub), indices_are_sorted=True)

    def gathers(b, Binv, PI, PJ):
        Y, W = jax.lax.optimization_barrier(yw(b, Binv))
        return Y[PI], W[PJ]

    t = _interleaved(
        {
            "engine: chunked camera-pair tables (whole matrix)": (
                jax.jit(ln.reduced_matrix),
                (b, ne, lay, mu, diag, Binv),
            ),
            "flat sorted pair list + sorted segment_sum, float64": (
                jax.jit(lambda b, Bi, i, j, k: flat(b, Bi, i, j, k, jnp.float64)),
                (b, Binv, PI, PJ, BK),
            ),
            "flat sorted pair list + sorted segment_sum, float32": (
                jax.jit(lambda b, Bi, i, j, k: flat(b, Bi, i, j, k, jnp.float32)),
                (b, Binv, PI, PJ, BK),
            ),
            "the pair gathers alone (float64)": (jax.jit(gathers), (b, Binv, PI, PJ)),
        },
        repeats,
    )
    out["reduced_matrix"] = {"note": f"{len(pi):,} pairs into {len(ub)} camera-pair blocks", "times": t}
    print(json.dumps(out["reduced_matrix"]), flush=True)

    # --- matvec
    A = bo.add_diag(ne.U, mu * diag[0])
    xc = jax.random.normal(jax.random.key(0), (C, b.Jc.shape[-1]), b.Jc.dtype)

    def mv(b, A, Binv, xc):
        e = bo.apply(b.Jc, xc[lay.cam])
        h = bo.seg(bo.apply_t(b.Jp, e), lay.pt, P, True)
        fo = bo.apply(b.Jp, bo.bmv(Binv, h)[lay.pt])
        return bo.bmv(A, xc) - bo.seg(bo.apply_t(b.Jc, fo), lay.cam, C)

    def mv_soa(Jc, Jp, Bs, A, xc):
        xg = xc[lay.cam]
        e = [sum(Jc[r * 9 + d] * xg[:, d] for d in range(9)) for r in range(2)]
        h = jnp.stack([Jp[m] * e[0] + Jp[3 + m] * e[1] for m in range(3)], -1)
        h = jax.ops.segment_sum(h, lay.pt, P, indices_are_sorted=True)
        t = jnp.stack([sum(Bs[m * 3 + k] * h[:, k] for k in range(3)) for m in range(3)], -1)[lay.pt]
        fo = [sum(Jp[r * 3 + m] * t[:, m] for m in range(3)) for r in range(2)]
        g = jnp.stack([Jc[d] * fo[0] + Jc[9 + d] * fo[1] for d in range(9)], -1)
        return bo.bmv(A, xc) - jax.ops.segment_sum(g, lay.cam, C)

    def mv_w(Ws, Bs, A, xc):
        xg = xc[lay.cam]
        h = jnp.stack([sum(Ws[d * 3 + m] * xg[:, d] for d in range(9)) for m in range(3)], -1)
        h = jax.ops.segment_sum(h, lay.pt, P, indices_are_sorted=True)
        t = jnp.stack([sum(Bs[m * 3 + k] * h[:, k] for k in range(3)) for m in range(3)], -1)[lay.pt]
        g = jnp.stack([sum(Ws[d * 3 + m] * t[:, m] for m in range(3)) for d in range(9)], -1)
        return bo.bmv(A, xc) - jax.ops.segment_sum(g, lay.cam, C)

    Jc_s = jnp.transpose(b.Jc, (1, 2, 0)).reshape(18, N)
    Jp_s = jnp.transpose(b.Jp, (1, 2, 0)).reshape(6, N)
    Bs = jnp.transpose(Binv, (1, 2, 0)).reshape(9, P)
    Ws = jnp.transpose(bo.outer(b.Jc, b.Jp), (1, 2, 0)).reshape(27, N)
    f32 = jax.tree.map(lambda x: x.astype(jnp.float32), (b, A, Binv, xc))
    if b.Jc.shape[-1] == 9:
        t = _interleaved(
            {
                "engine: (N, 2, d) blocks, float64": (jax.jit(mv), (b, A, Binv, xc)),
                "structure of arrays, float64": (jax.jit(mv_soa), (Jc_s, Jp_s, Bs, A, xc)),
                "W_i = Jc_i^T Jp_i form, float64": (jax.jit(mv_w), (Ws, Bs, A, xc)),
                "engine, float32 blocks": (jax.jit(mv), f32),
            },
            4 * repeats,
        )
        out["matvec"] = {"note": "one implicit S x (PCG's product)", "times": t}
        print(json.dumps(out["matvec"]), flush=True)

    # --- linearisation: one jvp per argument
    from sfm_jax.bundle._linearize import Blocks, _residual_fn, camera_coords, intrinsics_per_obs

    def lin_jvp(R, T, kc, ks, S, lay):
        q, X, Rc = camera_coords(R, T, S, lay)
        kall = intrinsics_per_obs(kc, ks, base, spec, lay)
        prim = [*X, *[jnp.broadcast_to(kall[j], X[0].shape) for j in spec.free]]
        res = _residual_fn(obs, spec, scale)

        def f(*v):
            return res(v[0], v[1], v[2], list(v[3:]), kall)

        one = jnp.ones_like(X[0])
        cols = []
        for t in range(len(prim)):

            def g(x, t=t):
                v = list(prim)
                v[t] = x
                return f(*v)

            cols.append(jnp.stack(jax.jvp(g, (prim[t],), (one,))[1], -1))
        Aa = cols[:3]
        rot = [
            -Aa[1] * q[2][:, None] + Aa[2] * q[1][:, None],
            Aa[0] * q[2][:, None] - Aa[2] * q[0][:, None],
            -Aa[0] * q[1][:, None] + Aa[1] * q[0][:, None],
        ]
        Jc = jnp.stack(rot + Aa + cols[3:], axis=-1)
        Jp = jnp.stack([sum(Aa[k] * Rc[:, k, m, None] for k in range(3)) for m in range(3)], axis=-1)
        return Blocks(r=jnp.stack(f(*prim), -1), Jc=Jc, Jp=Jp, Js=jnp.zeros((N, 2, 0), Jc.dtype))

    if not spec.shared:
        t = _interleaved(
            {
                "engine: jax.linearize + vmap over the basis": (lin, (R, T, kc, ks, S, lay)),
                "one jax.jvp per argument": (jax.jit(lin_jvp), (R, T, kc, ks, S, lay)),
            },
            2 * repeats,
        )
        out["linearize"] = {"note": "residuals + Jacobian blocks", "times": t}
        print(json.dumps(out["linearize"]), flush=True)

    # --- a whole step, with and without a barrier after the linearisation
    args = so.Args(base=base, obs=obs, R0=R, scale=scale, lay=lay, spec=spec)
    y = (jnp.zeros((C, 3), S.dtype), prob.translations, kc, ks, S)

    def fn(y, a):
        return so._residuals(y, a), None

    from sfm_jax.bundle import _lm

    cases = {}
    barrier = _lm.optimization_barrier
    for method in ("pcg", "cholesky"):
        solver = so.BundleLM(rtol=1e-6, atol=1e-10, xtol=1e-8, linear_solver=method)
        state = solver.init(fn, y, args, {}, None, None, frozenset())
        for on in (True, False):
            _lm.optimization_barrier = barrier if on else (lambda x: x)
            step = jax.jit(lambda y, a, s, sv=solver: sv.step(fn, y, a, {}, s, frozenset()))
            jax.block_until_ready(step(y, args, state))  # traced now, with or without the barrier
            name = "engine (barrier after linearize)" if on else "without the barrier"
            cases[f"{method} step, {name}"] = (step, (y, args, state))
    _lm.optimization_barrier = barrier
    out["step"] = {"note": "one BundleLM.step at the file's start", "times": _interleaved(cases, repeats)}
    print(json.dumps(out["step"]), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--etas", nargs="*", type=float, default=[0.1, 0.2, 0.3, 0.5])
    args = ap.parse_args()
    from importlib.metadata import version

    import jax

    jax.config.update("jax_enable_x64", True)
    from sfm_jax.runtime import limit_blas_threads

    limit_blas_threads()
    load0 = os.getloadavg()
    prob, spec, lay, base, kc, ks, obs = _setup()
    solve_rows = solves(prob, args.etas)
    kern = kernels(prob, spec, lay, base, kc, ks, obs, args.repeats)
    machine = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "jaxlib": version("jaxlib"),
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bundle_ideas.json").write_text(
        json.dumps({"machine": machine, "solves": solve_rows, "kernels": kern}, indent=2)
    )
    lines = [
        "# Ideas for a faster bundle_adjust on problem-49, measured (benchmarks/bundle_ideas.py)",
        "",
        f"{machine['platform']}, {machine['cpus']} CPUs, jax {machine['jax']}; load average "
        f"{load0[0]:.1f} at the start, {machine['loadavg_end'][0]:.1f} at the end (the machine is shared: "
        "compare CPU times within a table, whose rows ran interleaved).",
        "",
        "## Whole steady solves (best of 2): rejected steps and PCG's forcing term",
        "",
        "| solver | cg_rtol | schur_precision | CPU s | wall s | LM steps | rejected | CG iterations | "
        "final cost |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in solve_rows:
        lines.append(
            f"| {r['solver']} | {r['cg_rtol'] if r['cg_rtol'] is not None else '-'} | "
            f"{r['schur_precision']} | {r['cpu_s']:.3f} | "
            f"{r['wall_s']:.3f} | {r['lm_steps']} | {r['rejected']} | {r['cg_iterations']} | "
            f"{r['final_cost']:,.4f} |"
        )
    for key, title in [
        ("reduced_matrix", "Forming the reduced camera matrix"),
        ("matvec", "One implicit Schur-complement product"),
        ("linearize", "Linearisation"),
        ("step", "One whole LM step"),
    ]:
        if key not in kern:
            continue
        lines += ["", f"## {title} ({kern[key]['note']})", ""]
        lines += ["| variant | CPU ms | wall ms |", "|---|---|---|"]
        lines += [f"| {k} | {c:.2f} | {w:.2f} |" for k, (c, w) in kern[key]["times"].items()]
    (RESULTS / "bundle_ideas.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
