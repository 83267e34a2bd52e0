"""Benchmark ``sj.bundle_adjust`` against Ceres (through pycolmap) on BAL, and its scaling.

BAL part: Ladybug ``problem-49-7776-pre`` and its 1,800-point ``shrink-1800`` subsample, from the files'
own start, and ``synthetic-1M``: the start of ``sj.bundle.synthetic_sequence(2000, 40000,
track_length=(10, 40), camera_model="bal", perturb=0.01)`` (998,325 observations) written with
``sj.io.save_bal``. ``sj.bundle_adjust(camera_model="bal")`` (per-camera f, k1, k2; points behind a camera
dropped, as COLMAP does) with its defaults and with each linear solver and precision; Ceres 2.2 through
pycolmap 4.2.1 with each BAL camera its own RADIAL camera (principal point fixed at 0; the conversion is the
exact y/z flip of ``sj.io.load_bal``), DENSE_SCHUR, SPARSE_SCHUR and ITERATIVE_SCHUR + SCHUR_JACOBI, 2
threads; the same tolerances everywhere (function 1e-6, gradient 1e-10, parameter 1e-8). On
``synthetic-1M`` only the defaults (PCG) and Ceres' SPARSE_SCHUR run, one solve each.

Each run is a fresh subprocess (peak RSS = its ``ru_maxrss``). For sfm_jax: ``one_shot`` = the first call
(compile + solve), ``steady`` = the best of ``REPEATS`` calls after it (5 on problem-49, 20 on
shrink-1800, 1 on synthetic-1M), ``compile`` = one_shot - steady, ``second_process`` = the one-shot time
of another process reading JAX's persistent compilation cache that the first one wrote (not on
``synthetic-1M``). Ceres has no compilation: its time is the best of as many solves from the file's start
(``ceres_total_s``, Ceres' own total time, preprocessing included). The whole set runs in ``--rounds``
interleaved rounds (default 2), and each row is the solver's best round, with all rounds' times kept.

Scale part (``--scale``): synthetic sequences of 2,000 frames, tracks of 10-40 frames, 100k / 300k / 1M /
2.5M observations, PCG, a few LM steps: seconds per LM iteration and peak RSS; the log-log slope of time
per iteration against observations.

The machine is shared: load averages are recorded with every figure.

Usage::

    python benchmarks/bundle.py            # BAL part
    python benchmarks/bundle.py --problems problem-49   # rerun one problem, keep the other rows
    python benchmarks/bundle.py --scale    # scaling part
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
BAL_DIR = Path(os.environ.get("SFM_JAX_BAL", "/work/shared/data/bal"))
PROBLEMS = {
    "problem-49": BAL_DIR / "problem-49-7776-pre.txt",
    "shrink-1800": HERE.parent / "tests" / "data" / "bal-ladybug-problem-49-7776-pre-shrink-1800.txt",
    # written by _synthetic_1m() on first use (998,325 observations)
    "synthetic-1M": HERE.parent / "out" / "bundle" / "synthetic-2000-40000.txt",
}
CERES_REFERENCE = {"problem-49": 13308.48, "shrink-1800": 2945.24, "synthetic-1M": 232164.68}
CERES_SOLVERS = ["DENSE_SCHUR", "SPARSE_SCHUR", "ITERATIVE_SCHUR"]
#: The million-observation problem: 2,000 cameras (18,000 reduced unknowns, too many for DENSE_SCHUR and
#: for our Cholesky); the defaults (PCG) against Ceres' fastest solver there (SPARSE_SCHUR; its
#: ITERATIVE_SCHUR took about three times as long), one solve each.
LARGE = {"synthetic-1M": (["defaults"], ["SPARSE_SCHUR"])}
#: Steady solves per process (the best one is kept), for sfm_jax and Ceres alike: enough that a problem's
#: solves add up to a second or more, so that the minimum is not one lucky or unlucky scheduling slice
#: (a shrink-1800 solve takes 0.06-0.25 s, and with 3 solves its best varied by 1.5x between rounds).
REPEATS = {"problem-49": 5, "shrink-1800": 20, "synthetic-1M": 1}
OURS = ["defaults", "cholesky", "cholesky-f32", "cholesky-f32j", "pcg", "pcg-f32", "pcg-f32j"]
_F64 = {"schur_precision": "float64", "jacobian_precision": "float64"}
#: ``sj.LMOptions`` of each of our rows (``defaults``: ``LMOptions()``; ``-f32``:
#: ``schur_precision="float32"``; ``-f32j``: and ``jacobian_precision="float32"``, float32 Jacobian
#: blocks; the others float64)
OUR_OPTIONS: dict[str, dict[str, Any]] = {
    "defaults": {},
    "cholesky": {"linear_solver": "cholesky", **_F64},
    "cholesky-f32": {**_F64, "linear_solver": "cholesky", "schur_precision": "float32"},
    "cholesky-f32j": {
        "linear_solver": "cholesky",
        "schur_precision": "float32",
        "jacobian_precision": "float32",
    },
    "pcg": {"linear_solver": "pcg", **_F64},
    "pcg-f32": {**_F64, "linear_solver": "pcg", "schur_precision": "float32"},
    "pcg-f32j": {"linear_solver": "pcg", "schur_precision": "float32", "jacobian_precision": "float32"},
}


def _synthetic_1m(path: Path) -> Path:
    """``synthetic_sequence(2000, 40000, track_length=(10, 40), camera_model="bal", perturb=0.01)``'s start
    as a BAL file (written once)."""
    if not path.exists():
        import jax

        jax.config.update("jax_enable_x64", True)
        import sfm_jax as sj

        _, init = sj.bundle.synthetic_sequence(
            2000, 40000, track_length=(10, 40), camera_model="bal", perturb=0.01
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        sj.io.save_bal(path, init)
    return path


def _ours_worker(path, solver, cache, repeats=3):
    import jax

    jax.config.update("jax_enable_x64", True)
    import sfm_jax as sj
    from sfm_jax.runtime import enable_compilation_cache, limit_blas_threads

    limit_blas_threads()  # opt-in (SFM_JAX_BLAS_THREADS), as the CLI does
    enable_compilation_cache(cache)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = sj.io.load_bal(path)
    t = time.perf_counter()
    res = sj.bundle_adjust(prob, options=sj.LMOptions(**OUR_OPTIONS[solver]))
    jax.block_until_ready(res.problem.points)
    one_shot = time.perf_counter() - t
    steady, steady_cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        r = sj.bundle_adjust(prob, options=sj.LMOptions(**OUR_OPTIONS[solver]))
        jax.block_until_ready(r.problem.points)
        steady.append(time.perf_counter() - t)
        steady_cpu.append(time.process_time() - c)
    st = res.stats
    return {
        "solver": f"sfm_jax {solver}",
        "one_shot_s": one_shot,
        "steady_s": min(steady),
        "steady_cpu_s": min(steady_cpu),
        "compile_s": one_shot - min(steady),
        "analyze_s": r.stats.time_analyze,
        "initial_cost": float(st.initial_cost),
        "final_cost": float(st.final_cost),
        "iterations": int(st.num_steps),
        "cg_iterations": int(st.cg_iterations),
        "result": str(res.result),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "loadavg": os.getloadavg(),
    }


def _second_process_worker(path, solver, cache):
    import jax

    jax.config.update("jax_enable_x64", True)
    import sfm_jax as sj
    from sfm_jax.runtime import enable_compilation_cache, limit_blas_threads

    limit_blas_threads()  # opt-in (SFM_JAX_BLAS_THREADS), as the CLI does
    enable_compilation_cache(cache)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = sj.io.load_bal(path)
    t = time.perf_counter()
    res = sj.bundle_adjust(prob, options=sj.LMOptions(**OUR_OPTIONS[solver]))
    jax.block_until_ready(res.problem.points)
    return {"second_process_s": time.perf_counter() - t, "loadavg": os.getloadavg()}


def _scale_worker(num_obs):
    import jax

    jax.config.update("jax_enable_x64", True)
    import sfm_jax as sj
    from sfm_jax.bundle import analyze, synthetic_sequence

    sj.runtime.limit_blas_threads()

    C = 2000
    P = int(round(num_obs / 25.0))
    t = time.perf_counter()
    truth, init = synthetic_sequence(
        C, P, track_length=(10, 40), camera_model="pinhole", noise_px=0.5, perturb=0.01, seed=0
    )
    t_gen = time.perf_counter() - t
    opts: dict[str, Any] = dict(
        options=sj.LMOptions(linear_solver="pcg", rtol=0.0, atol=0.0, xtol=0.0),
        fixed=("f", "cx", "cy"),
        max_steps=3,
        throw=False,
    )
    t = time.perf_counter()
    lay = analyze(init, pairs=False)
    t_an = time.perf_counter() - t
    t = time.perf_counter()
    r = sj.bundle_adjust(init, layout=lay, **opts)
    jax.block_until_ready(r.problem.points)
    one = time.perf_counter() - t
    t = time.perf_counter()
    r = sj.bundle_adjust(init, layout=lay, **opts)
    jax.block_until_ready(r.problem.points)
    steady = time.perf_counter() - t
    n = int(r.stats.num_steps)
    return {
        "observations": int(init.num_observations),
        "cameras": C,
        "points": P,
        "generate_s": t_gen,
        "analyze_s": t_an,
        "one_shot_s": one,
        "steady_s": steady,
        "lm_steps": n,
        "cg_iterations": int(r.stats.cg_iterations),
        "s_per_lm_iteration": steady / max(n, 1),
        "s_per_cg_iteration": steady / max(int(r.stats.cg_iterations), 1),
        "initial_cost": float(r.stats.initial_cost),
        "final_cost": float(r.stats.final_cost),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "loadavg": os.getloadavg(),
    }


def _run(args, timeout=1800) -> dict[str, Any]:
    # no OPENBLAS_NUM_THREADS: Ceres runs in its default environment, and sfm_jax's workers opt in to one
    # LAPACK thread through sfm_jax.runtime.limit_blas_threads, as the command line does
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, env=env, timeout=timeout
    )
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        return {"error": (out.stderr or out.stdout)[-2000:]}
    return json.loads(lines[-1])


def _machine():
    from importlib.metadata import version

    import jax

    info = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": version("jaxlib"),
        "loadavg_start": os.getloadavg(),
    }
    try:
        import pycolmap

        info["pycolmap"] = pycolmap.__version__
    except ImportError:  # pragma: no cover
        pass
    return info


def bal_part(problems, rounds=1, ours_solvers=None):
    """Every solver on every problem, ``rounds`` times interleaved; per solver the round with the best time.

    On a machine whose speed drifts by 10-20% over minutes, interleaved rounds give every solver the same
    chances; each row keeps the times of all its rounds (``steady_rounds_s``).
    """
    best: dict[tuple[str, str], dict] = {}
    times: dict[tuple[str, str], list] = {}
    for name in problems:
        if name == "synthetic-1M":
            _synthetic_1m(PROBLEMS[name])
    for _ in range(rounds):
        for name in problems:
            path = str(PROBLEMS[name])
            ours, ceres = LARGE.get(name, (ours_solvers or OURS, CERES_SOLVERS))
            repeats = str(REPEATS.get(name, 3))
            for solver in ours:
                cache = tempfile.mkdtemp(prefix="sfm_jax_bundle_cache_")
                row = _run(["--worker", "ours", path, solver, cache, repeats], timeout=3600)
                if "error" not in row and name not in LARGE:
                    row.update(_run(["--worker", "second", path, solver, cache]))
                row.update(problem=name, repeats=int(repeats))
                _keep(best, times, row, "steady_s")
            for solver in ceres:
                row = _run(["--worker", "ceres", path, solver, repeats], timeout=3600)
                row.update(problem=name, repeats=int(repeats))
                row["solver"] = f"Ceres {solver}" + (" + SCHUR_JACOBI" if solver == "ITERATIVE_SCHUR" else "")
                _keep(best, times, row, "ceres_total_s")
    rows = []
    for key, row in best.items():
        row["steady_rounds_s"] = times[key]
        rows.append(row)
    return rows


def _keep(best, times, row, field):
    print(json.dumps(row), flush=True)
    key = (row["problem"], row.get("solver", "?"))
    times.setdefault(key, []).append(row.get(field))
    old = best.get(key)
    if old is None or "error" in old or ("error" not in row and row[field] < old[field]):
        best[key] = row


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def _with_kept_rows(rows, problems):
    """The new rows, plus the committed rows of the problems not rerun (each row keeps its own load)."""
    path = RESULTS / "bundle.json"
    if not path.exists():
        return rows
    kept = [r for r in json.loads(path.read_text())["rows"] if r["problem"] not in problems]
    order = {name: i for i, name in enumerate(PROBLEMS)}
    return sorted(kept + rows, key=lambda r: order.get(r["problem"], len(order)))


def write_bal(rows, machine):
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bundle.json").write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
    lines = [
        "# bundle_adjust vs Ceres on BAL (benchmarks/bundle.py)",
        "",
        f"{machine['platform']}, {machine['cpus']} CPUs, jax {machine['jax']}, pycolmap "
        f"{machine.get('pycolmap', '-')}. Compare solvers within this table: they ran interleaved in "
        "one run.",
        "",
        "Steady time: the best of `solves` solves per process, for sfm_jax and for Ceres alike; the whole "
        f"set ran in {machine.get('rounds', 1)} interleaved round(s), each row is the solver's best round "
        "and `rounds` lists every round's time.",
        "",
        "| problem | solver | steady s | rounds s | solves | steady CPU s | compile s | one-shot s | "
        "2nd-process s | iterations | final cost | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['problem']} | {r.get('solver', '?')} | error | | | | | | | | | |")
            continue
        steady = r.get("steady_s", r.get("ceres_total_s"))
        lines.append(
            f"| {r['problem']} | {r['solver']} | {_fmt(steady, '.3f')} | "
            f"{' / '.join(_fmt(t, '.3f') for t in r.get('steady_rounds_s', []))} | {r.get('repeats', 3)} | "
            f"{_fmt(r.get('steady_cpu_s'), '.3f')} | {_fmt(r.get('compile_s'), '.1f')} | "
            f"{_fmt(r.get('one_shot_s'), '.1f')} | {_fmt(r.get('second_process_s'), '.2f')} | "
            f"{r['iterations']} | "
            f"{r['final_cost']:,.2f} | {r['peak_rss_mb']:.0f} |"
        )
    for name in dict.fromkeys(r["problem"] for r in rows):
        ours = [
            r
            for r in rows
            if r["problem"] == name and r.get("solver", "").startswith("sfm_jax") and "error" not in r
        ]
        ceres = [
            r
            for r in rows
            if r["problem"] == name and r.get("solver", "").startswith("Ceres") and "error" not in r
        ]
        if ours and ceres:
            best_o = min(ours, key=lambda r: r["steady_s"])
            best_c = min(ceres, key=lambda r: r["ceres_total_s"])
            lines += [
                "",
                f"**{name}**: best sfm_jax ({best_o['solver']}) {best_o['steady_s']:.3f} s, best Ceres "
                f"({best_c['solver']}) {best_c['ceres_total_s']:.3f} s: "
                f"{best_c['ceres_total_s'] / best_o['steady_s']:.2f}x; final cost "
                f"{best_o['final_cost']:,.3f} vs {best_c['final_cost']:,.3f} (reference "
                f"{CERES_REFERENCE[name]:,.2f}).",
            ]
    (RESULTS / "bundle.md").write_text("\n".join(lines) + "\n")


def scale_part(sizes):
    import numpy as np

    rows = []
    for n in sizes:
        row = _run(["--worker", "scale", str(n)], timeout=3600)
        row["requested"] = n
        rows.append(row)
        print(json.dumps(row), flush=True)
    ok = [r for r in rows if "error" not in r]
    slope = None
    if len(ok) >= 2:
        x = np.log([r["observations"] for r in ok])
        y = np.log([r["s_per_lm_iteration"] for r in ok])
        slope = float(np.polyfit(x, y, 1)[0])
    return rows, slope


def write_scale(rows, slope, machine):
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bundle_scale.json").write_text(
        json.dumps({"machine": machine, "rows": rows, "slope": slope}, indent=2)
    )
    lines = [
        "# bundle_adjust scaling (benchmarks/bundle.py --scale)",
        "",
        "Synthetic sequence, 2,000 frames, tracks of 10-40 frames, pinhole camera with f, cx, cy fixed, "
        "PCG (block-Jacobi), 3 LM steps (tolerances off). Shared machine: load averages per run.",
        "",
        "| observations | points | s / LM iteration | s / CG iteration | CG iterations | one-shot s | "
        "peak RSS MB | load (1 min) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['requested']} | error | | | | | | |")
            continue
        lines.append(
            f"| {r['observations']:,} | {r['points']:,} | {r['s_per_lm_iteration']:.2f} | "
            f"{r['s_per_cg_iteration']:.3f} | {r['cg_iterations']} | {r['one_shot_s']:.1f} | "
            f"{r['peak_rss_mb']:.0f} | {r['loadavg'][0]:.1f} |"
        )
    lines += [
        "",
        f"log-log slope of time per LM iteration against observations: "
        f"{'-' if slope is None else f'{slope:.2f}'}",
    ]
    (RESULTS / "bundle_scale.md").write_text("\n".join(lines) + "\n")


def main():
    if len(sys.argv) > 2 and sys.argv[1] == "--worker":
        kind = sys.argv[2]
        if kind == "ours":
            print(json.dumps(_ours_worker(sys.argv[3], sys.argv[4], sys.argv[5], int(sys.argv[6]))))
        elif kind == "second":
            print(json.dumps(_second_process_worker(sys.argv[3], sys.argv[4], sys.argv[5])))
        elif kind == "ceres":
            sys.path.insert(0, str(HERE))
            from _ceres_bal import solve

            print(json.dumps(solve(sys.argv[3], sys.argv[4], 2, int(sys.argv[5]))))
        elif kind == "scale":
            print(json.dumps(_scale_worker(int(sys.argv[3]))))
        return
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--scale", action="store_true", help="run the scaling part instead of BAL")
    ap.add_argument("--problems", nargs="*", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (best per solver)")
    ap.add_argument("--solvers", nargs="*", default=OURS, choices=OURS, help="sfm_jax rows on the BAL files")
    ap.add_argument("--sizes", nargs="*", type=int, default=[100_000, 300_000, 1_000_000, 2_500_000])
    args = ap.parse_args()
    machine = _machine()
    if args.scale:
        rows, slope = scale_part(args.sizes)
        machine["loadavg_end"] = os.getloadavg()
        write_scale(rows, slope, machine)
    else:
        rows = bal_part(args.problems, args.rounds, args.solvers)
        rows = _with_kept_rows(rows, args.problems)
        machine["rounds"] = args.rounds
        machine["loadavg_end"] = os.getloadavg()
        write_bal(rows, machine)


if __name__ == "__main__":
    main()
