"""Where one LM iteration of ``sj.bundle_adjust`` spends its time, phase by phase, on BAL problem-49.

Each phase of ``sfm_jax.bundle._solve.BundleLM.step`` is jitted on its own and timed at the file's
starting point (``mu = 1e-4``): residuals + Jacobian blocks (``linearize``), the normal equations'
camera / point sums (``normal_equations``), the point-block inverses, the reduced right-hand side, the
explicit reduced camera matrix (Cholesky path), its dense Cholesky solve, one PCG solve (PCG path; its
iteration count given), the back-substitution of the points, the model decrease and the trial step's
cost. The index layout is passed as an argument, as in the solver (not folded into constants).
``full step`` is one whole jitted ``BundleLM.step``; ``solve`` is a whole ``bundle_adjust`` in steady
state, per LM iteration.

The machine is shared: every figure is the minimum over repeats of the process CPU time (all threads)
and of the wall time; the load average is recorded. CPU time is the steadier measure under load.

Usage::

    python benchmarks/bundle_profile.py [--problem problem-49|shrink-1800] [--repeats 20]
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
BAL_DIR = Path(os.environ.get("SFM_JAX_BAL", "/work/shared/data/bal"))
PROBLEMS = {
    "problem-49": BAL_DIR / "problem-49-7776-pre.txt",
    "shrink-1800": HERE.parent / "tests" / "data" / "bal-ladybug-problem-49-7776-pre-shrink-1800.txt",
}


def _time(f, *a, repeats):
    import jax

    out = f(*a)
    jax.block_until_ready(out)
    wall = cpu = float("inf")
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = f(*a)
        jax.block_until_ready(out)
        wall = min(wall, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return 1e3 * wall, 1e3 * cpu, out


def profile(name, repeats):
    import jax
    import jax.numpy as jnp

    import sfm_jax as sj
    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle import _solve as so
    from sfm_jax.intrinsics import get_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = sj.io.load_bal(str(PROBLEMS[name]))
    model = get_model("bal")
    shared, free, base = so._intrinsics_layout(prob, model, None, ())
    spec = ln.Spec(project=model.project, num_intrinsics=3, free=free, shared=shared, loss="squared")
    lay = so.analyze(prob, pairs=True)
    kc = base[:, jnp.asarray(free)]
    ks = jnp.zeros((0,), kc.dtype)
    obs = prob.observations[lay.order]
    R, T, S = prob.rotations, prob.translations, prob.points
    scale = jnp.asarray(1.0)
    mu = jnp.asarray(1e-4)
    rows = []

    def add(phase, f, *a, note=""):
        wall, cpu, out = _time(jax.jit(f), *a, repeats=repeats)
        rows.append({"phase": phase, "wall_ms": wall, "cpu_ms": cpu, "note": note})
        print(json.dumps(rows[-1]), flush=True)
        return out

    b = add(
        "linearize (residuals + Jacobian blocks)",
        lambda R, T, kc, ks, S, lay: ln.linearize(R, T, kc, ks, S, base, obs, spec, lay, scale),
        R,
        T,
        kc,
        ks,
        S,
        lay,
    )
    ne = add("normal_equations (camera + point sums)", ln.normal_equations, b, lay)
    diag = ln.damping(ne)
    Binv = add("point_inverse (3x3 closed form)", lambda ne, mu: ln.point_inverse(ne, mu, diag[1]), ne, mu)
    rc, rs = add("reduced_rhs", ln.reduced_rhs, b, ne, lay, Binv)
    Sf = add("reduced_matrix (explicit Schur complement)", ln.reduced_matrix, b, ne, lay, mu, diag, Binv)
    xc, xs = add(f"dense_solve (Cholesky {Sf.shape[0]})", ln.dense_solve, Sf, rc, rs)
    (_, _), it = add(
        "pcg_solve (SCHUR_JACOBI, eta 0.1)",
        lambda b, ne, lay, mu, Bi, rc, rs: ln.pcg_solve(b, ne, lay, mu, diag, Bi, rc, rs, 0.1, 100),
        b,
        ne,
        lay,
        mu,
        Binv,
        rc,
        rs,
    )
    rows[-1]["note"] = f"{int(it)} CG iterations at the start"
    e = add("camera_step_residual (Jc dc)", ln.camera_step_residual, b, lay, xc, xs)
    dp = add("back_substitute", ln.back_substitute, b, ne, lay, Binv, e)
    add("model_decrease", ln.model_decrease, b, ne, lay, xc, xs, dp, e)
    add(
        "half_cost (trial step)",
        lambda R, T, kc, ks, S, lay: ln.half_cost(R, T, kc, ks, S, base, obs, spec, lay, scale),
        R,
        T,
        kc,
        ks,
        S + dp,
        lay,
    )
    args = so.Args(base=base, obs=obs, R0=R, scale=scale, lay=lay, spec=spec)
    y = (jnp.zeros((prob.num_cameras, 3), S.dtype), T, kc, ks, S)

    def _fn(y, a):  # the (residuals, aux) function optimistix hands to the solver
        return so._residuals(y, a), None

    for method in ("cholesky", "pcg"):
        solver = so.BundleLM(rtol=1e-6, atol=1e-10, xtol=1e-8, linear_solver=method)
        state = solver.init(_fn, y, args, {}, None, None, frozenset())
        add(
            f"full step ({method})",
            lambda y, a, s, sv=solver: sv.step(_fn, y, a, {}, s, frozenset()),
            y,
            args,
            state,
        )
    for method in ("cholesky", "pcg"):
        r = sj.bundle_adjust(prob, linear_solver=method)
        jax.block_until_ready(r.problem.points)
        wall = cpu = float("inf")
        for _ in range(3):
            t, c = time.perf_counter(), time.process_time()
            r = sj.bundle_adjust(prob, linear_solver=method)
            jax.block_until_ready(r.problem.points)
            wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
        n = int(r.stats.num_steps)
        rows.append(
            {
                "phase": f"solve ({method}), per LM iteration",
                "wall_ms": 1e3 * wall / n,
                "cpu_ms": 1e3 * cpu / n,
                "note": f"{n} iterations, {int(r.stats.cg_iterations)} CG, "
                f"final cost {float(r.stats.final_cost):,.2f}, "
                f"whole solve {wall:.2f} s wall / {cpu:.2f} s CPU",
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--problem", default="problem-49", choices=list(PROBLEMS))
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    from importlib.metadata import version

    import jax

    jax.config.update("jax_enable_x64", True)
    from sfm_jax.runtime import limit_blas_threads

    limit_blas_threads()
    load0 = os.getloadavg()
    rows = profile(args.problem, args.repeats)
    machine = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "jaxlib": version("jaxlib"),
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
    }
    RESULTS.mkdir(exist_ok=True)
    stem = "bundle_profile" + ("" if args.problem == "problem-49" else f"_{args.problem}")
    (RESULTS / f"{stem}.json").write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
    lines = [
        f"# One LM iteration of bundle_adjust on {args.problem}, phase by phase "
        "(benchmarks/bundle_profile.py)",
        "",
        f"{machine['platform']}, {machine['cpus']} CPUs, jax {machine['jax']}; load average "
        f"{load0[0]:.1f} at the start, {machine['loadavg_end'][0]:.1f} at the end (the machine is shared). "
        f"Minimum over {args.repeats} repeats of the process CPU time (all threads) and of the wall time.",
        "",
        "| phase | CPU ms | wall ms | note |",
        "|---|---|---|---|",
    ]
    lines += [f"| {r['phase']} | {r['cpu_ms']:.2f} | {r['wall_ms']:.2f} | {r['note']} |" for r in rows]
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
