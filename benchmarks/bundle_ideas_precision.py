"""Measured ideas for a faster ``sj.bundle_adjust`` on BAL problem-49, fifth round (issue 15's 2x target).

The sequel of ``benchmarks/bundle_ideas.py``; the same method: alternatives timed against the engine's
code interleaved (A, B, A, B, ...) in one process, the minimum over repeats of the process CPU time (all
threads) and of the wall time, at the file's start (``mu = 1e-4``), with float32 blocks where the row says.

* ``linearize``: the engine's forward-mode linearisation in float64 and with ``jacobian_dtype="float32"``
  (kept: ``bundle_adjust(jacobian_precision="float32")``), against a hand-derived (closed-form) BAL
  Jacobian, and that closed form without its final stacking into ``(N, 2, d)`` blocks;
* ``matvec``: one implicit Schur product with float32 blocks: the engine against camera-major padded
  blocks (``(C, m, 2, 9)``, a batched product and a reshape-sum instead of the camera gather / scatter),
  and the point sum as a reshape-sum over observations regrouped by their point's count (no scatter);
* ``normal_equations``: the engine's padded per-camera products against a segment sum of the packed
  per-observation outer products;
* ``compile options``: one jitted ``BundleLM.step`` (pcg, float32 Jacobian and Schur products) and
  ``model_decrease`` compiled with XLA:CPU's defaults and without its YNNPACK library fusions
  (``xla_cpu_experimental_ynn_fusion_type=""``, kept: ``sfm_jax.bundle._solve.SOLVE_COMPILER_OPTIONS``);
* ``solve``: whole steady ``bundle_adjust`` solves, pcg with float32 Schur products, float64 against
  float32 Jacobian blocks.

Usage::

    python benchmarks/bundle_ideas_precision.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
import warnings
from typing import Any

from bundle_ideas import BAL, RESULTS, _interleaved

NO_YNN = {"xla_cpu_experimental_ynn_fusion_type": ""}


def _setup():
    import jax
    import jax.numpy as jnp

    import sfm_jax as sj
    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle import _solve as so
    from sfm_jax.intrinsics import get_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = sj.io.load_bal(str(BAL))
    model = get_model("bal")
    _, free, base = so._intrinsics_layout(prob, model, None, ())
    spec = ln.Spec(project=model.project, num_intrinsics=3, free=free, shared=False, loss="squared")
    lay = so.analyze(prob, pairs=False)
    kc = base[:, jnp.asarray(free)]
    obs = prob.observations[lay.order]
    d: dict[str, Any] = dict(
        prob=prob, spec=spec, lay=lay, kc=kc, base=base, obs=obs, ks=jnp.zeros((0,), kc.dtype)
    )
    d["sc"] = jnp.asarray(1.0)
    d["R"], d["T"], d["S"] = prob.rotations, prob.translations, prob.points
    d["spec32"] = dataclasses.replace(spec, jacobian_dtype="float32")
    d["b32"] = jax.jit(
        lambda: ln.linearize(d["R"], d["T"], kc, d["ks"], d["S"], base, obs, d["spec32"], lay, d["sc"])
    )()
    return d


def _closed_form(R, T, kc, S, obs, lay, stack=True):
    """The BAL camera's Jacobian written out by hand (squared loss, points behind dropped)."""
    import jax.numpy as jnp

    from sfm_jax.bundle._linear import Blocks, camera_coords

    q, X, Rc = camera_coords(R, T, S, lay)
    k = kc[lay.cam]
    f, k1, k2 = k[:, 0], k[:, 1], k[:, 2]
    valid = X[2] > 0
    iz = jnp.where(valid, 1.0 / jnp.where(valid, X[2], 1.0), 0.0)
    px, py = X[0] * iz, X[1] * iz
    r2 = px * px + py * py
    dd = 1.0 + r2 * (k1 + k2 * r2)
    a, g = f * dd, 2.0 * f * (k1 + 2.0 * k2 * r2)
    r = [jnp.where(valid, a * px - obs[:, 0], 0.0), jnp.where(valid, a * py - obs[:, 1], 0.0)]
    m00, m01, m11 = (a + g * px * px) * iz, g * px * py * iz, (a + g * py * py) * iz
    A = [[m00, m01, -(m00 * px + m01 * py)], [m01, m11, -(m01 * px + m11 * py)]]
    vf = valid.astype(px.dtype)
    B = [[dd * p * vf, f * r2 * p * vf, f * r2 * r2 * p * vf] for p in (px, py)]

    def rot(a):
        return [-a[1] * q[2] + a[2] * q[1], a[0] * q[2] - a[2] * q[0], -a[0] * q[1] + a[1] * q[0]]

    jc = [rot(A[u]) + A[u] + B[u] for u in range(2)]
    jp = [
        [A[u][0] * Rc[:, 0, m] + A[u][1] * Rc[:, 1, m] + A[u][2] * Rc[:, 2, m] for m in range(3)]
        for u in range(2)
    ]
    if not stack:
        return r, jc, jp
    st = [jnp.stack(c, -1) for c in jc]
    return Blocks(
        r=jnp.stack(r, -1),
        Jc=jnp.stack(st, 1),
        Jp=jnp.stack([jnp.stack(c, -1) for c in jp], 1),
        Js=jnp.zeros((r[0].shape[0], 2, 0), px.dtype),
    )


def linearize_table(d, repeats):
    import jax

    from sfm_jax.bundle import _linear as ln

    a = (d["R"], d["T"], d["kc"], d["S"], d["obs"], d["lay"])

    def eng(spec):
        return jax.jit(
            lambda R, T, kc, S, obs, lay: ln.linearize(
                R, T, kc, d["ks"], S, d["base"], obs, spec, lay, d["sc"]
            )
        )

    cases = {
        "engine, float64": (eng(d["spec"]), a),
        "engine, float32 Jacobian (jacobian_dtype)": (eng(d["spec32"]), a),
        "closed-form BAL Jacobian, float64": (jax.jit(_closed_form), a),
        "closed form, columns not stacked": (jax.jit(lambda *x: _closed_form(*x, stack=False)), a),
    }
    return _interleaved(cases, repeats)


def matvec_table(d, repeats):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle._blockops import apply, apply_t, bmv, pad_rows, seg

    b, lay = d["b32"], d["lay"]
    C, P, N = lay.num_cameras, lay.num_points, b.r.shape[0]
    ne = ln.normal_equations(b, lay)
    Bi = ln.point_inverse(ne, jnp.asarray(1e-4), ln.damping(ne)[1]).astype(jnp.float32)
    Jc, Jp = b.Jc, b.Jp
    ct = np.asarray(lay.cam_tab)
    m = ct.shape[1]
    pos = np.zeros(N, np.int64)
    rows, cols = np.nonzero(ct < N)
    pos[ct[rows, cols]] = rows * m + cols
    pos = jnp.asarray(pos, jnp.int32)
    Jc_pad = pad_rows(Jc)[lay.cam_tab]
    pt = np.asarray(lay.pt)
    cnt = np.bincount(pt, minlength=P)
    o2 = np.lexsort((np.arange(N), pt, cnt[pt]))
    groups, start, order = [], 0, []
    for n in np.unique(cnt):
        sel = np.nonzero(cnt == n)[0]
        groups.append((start, len(sel), int(n)))
        start += len(sel) * int(n)
        order.append(sel)
    inv = np.empty(P, np.int64)
    inv[np.concatenate(order)] = np.arange(P)
    inv, o2 = jnp.asarray(inv, jnp.int32), jnp.asarray(o2, jnp.int32)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(C, 9)), jnp.float32)

    def engine(Jc, Jp, Bi, lay, x):
        h = seg(apply_t(Jp, apply(Jc, x[lay.cam])), lay.pt, P, True)
        return seg(apply_t(Jc, apply(Jp, bmv(Bi, h)[lay.pt])), lay.cam, C)

    def camera_major(Jc_pad, Jp, Bi, lay, pos, x):
        e = jnp.einsum("cmkd,cd->cmk", Jc_pad, x).reshape(-1, 2)[pos]
        fo = apply(Jp, bmv(Bi, seg(apply_t(Jp, e), lay.pt, P, True))[lay.pt])
        return jnp.einsum("cmkd,cmk->cd", Jc_pad, pad_rows(fo)[lay.cam_tab])

    def grouped_point_sum(Jp, e):
        v = apply_t(Jp, e)
        parts = [v[s : s + k * n].reshape(k, n, 3).sum(1) for s, k, n in groups]
        return jnp.concatenate(parts)[inv]

    e0 = apply(Jc, x[lay.cam])
    cases = {
        "engine product (float32 blocks)": (jax.jit(engine), (Jc, Jp, Bi, lay, x)),
        "camera-major padded blocks (einsum)": (jax.jit(camera_major), (Jc_pad, Jp, Bi, lay, pos, x)),
        "point sum: engine sorted segment_sum": (
            jax.jit(lambda Jp, lay, e: seg(apply_t(Jp, e), lay.pt, P, True)),
            (Jp, lay, e0),
        ),
        "point sum: regrouped by count, reshape-sums": (jax.jit(grouped_point_sum), (Jp[o2], e0[o2])),
    }
    return _interleaved(cases, repeats)


def normal_table(d, repeats):
    import jax
    import jax.numpy as jnp

    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle._blockops import seg

    b, lay = d["b32"], d["lay"]

    def seg_gram(Jc, r, lay):
        Jr = jnp.concatenate([Jc.astype(r.dtype), r[:, :, None]], -1)
        return seg(
            Jc[:, 0, :, None] * Jr[:, 0, None, :] + Jc[:, 1, :, None] * Jr[:, 1, None, :],
            lay.cam,
            lay.num_cameras,
        )

    cases = {
        "engine normal_equations (float32 blocks)": (jax.jit(ln.normal_equations), (b, lay)),
        "camera sums as a segment sum of (N, 9, 10) products": (jax.jit(seg_gram), (b.Jc, b.r, lay)),
    }
    return _interleaved(cases, repeats)


def options_table(d, repeats):
    import jax
    import jax.numpy as jnp

    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle import _solve as so

    lay = d["lay"]
    args = so.Args(base=d["base"], obs=d["obs"], R0=d["R"], scale=d["sc"], lay=lay, spec=d["spec32"])
    y = (jnp.zeros((lay.num_cameras, 3), d["S"].dtype), d["T"], d["kc"], d["ks"], d["S"])

    def fn(y, a):
        return so._residuals(y, a), None

    solver = so.BundleLM(rtol=1e-6, atol=1e-10, xtol=1e-8, linear_solver="pcg", schur_precision="float32")
    state = solver.init(fn, y, args, {}, None, None, frozenset())

    def step(y, a, s):
        return solver.step(fn, y, a, {}, s, frozenset())

    b = d["b32"]
    ne = ln.normal_equations(b, lay)
    xc = jnp.zeros((lay.num_cameras, 9))
    xs = jnp.zeros((0,))
    e = ln.camera_step_residual(b, lay, xc, xs)
    dp = jnp.ones((lay.num_points, 3)) * 1e-3
    md = (b, ne, lay, xc, xs, dp, e)
    cases = {
        "BundleLM.step, XLA:CPU defaults": (jax.jit(step), (y, args, state)),
        "BundleLM.step, no YNNPACK fusions": (jax.jit(step, compiler_options=NO_YNN), (y, args, state)),
        "model_decrease, XLA:CPU defaults": (jax.jit(ln.model_decrease), md),
        "model_decrease, no YNNPACK fusions": (jax.jit(ln.model_decrease, compiler_options=NO_YNN), md),
    }
    return _interleaved(cases, repeats)


def solve_table(d, repeats):
    import jax

    import sfm_jax as sj

    prob, lay = d["prob"], d["lay"]
    kw = dict(linear_solver="pcg", schur_precision="float32", layout=lay)
    runs = {
        "pcg, float32 Schur, float64 Jacobian": {},
        "pcg, float32 Schur, float32 Jacobian": {"jacobian_precision": "float32"},
    }
    out, last = {}, {}
    for extra in runs.values():
        jax.block_until_ready(sj.bundle_adjust(prob, **kw, **extra).problem.points)
    for _ in range(repeats):
        for name, extra in runs.items():
            t, c = time.perf_counter(), time.process_time()
            r = sj.bundle_adjust(prob, **kw, **extra)
            jax.block_until_ready(r.problem.points)
            cpu, wall = time.process_time() - c, time.perf_counter() - t
            o = out.setdefault(name, [float("inf"), float("inf")])
            o[0], o[1] = min(o[0], cpu), min(o[1], wall)
            last[name] = (int(r.stats.num_steps), int(r.stats.cg_iterations), float(r.stats.final_cost))
    return {k: (v[0], v[1], *last[k]) for k, v in out.items()}


def main():
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    load0 = os.getloadavg()
    d = _setup()
    tables = {
        "Linearisation (residuals + Jacobian blocks)": linearize_table(d, args.repeats),
        "One implicit Schur product and its point sum (float32 blocks)": matvec_table(d, args.repeats),
        "Normal equations (float32 blocks)": normal_table(d, args.repeats),
        "Compile options (one LM step, 4 CG iterations; the model decrease; 4x repeats)": options_table(
            d, 4 * args.repeats
        ),
    }
    solves = solve_table(d, max(2, args.repeats // 4))
    machine = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
    }
    (RESULTS / "bundle_ideas_precision.json").write_text(
        json.dumps({"machine": machine, "tables": tables, "solves": solves}, indent=2)
    )
    lines = [
        "# Faster bundle_adjust on problem-49, fifth round (benchmarks/bundle_ideas_precision.py)",
        "",
        f"{machine['platform']}, {machine['cpus']} CPUs, jax {machine['jax']}; load average "
        f"{load0[0]:.1f} at the start, {machine['loadavg_end'][0]:.1f} at the end (shared machine: compare "
        "CPU times within a table, whose rows ran interleaved).",
    ]
    for title, rows in tables.items():
        lines += ["", f"## {title}", "", "| variant | CPU ms | wall ms |", "|---|---|---|"]
        lines += [f"| {k} | {c:.2f} | {w:.2f} |" for k, (c, w) in rows.items()]
    lines += [
        "",
        "## Whole steady solves (interleaved, best CPU and wall)",
        "",
        "| configuration | CPU s | wall s | LM steps | CG iterations | final cost |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {k} | {c:.3f} | {w:.3f} | {s} | {g} | {f:,.4f} |" for k, (c, w, s, g, f) in solves.items()]
    (RESULTS / "bundle_ideas_precision.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
