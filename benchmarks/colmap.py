"""Benchmark ``sj.bundle_adjust`` against COLMAP's own bundle adjuster (Ceres through pycolmap).

The model is a real COLMAP reconstruction of ``tests/data/temple_ring`` (Middlebury templeRing, 46
views): pycolmap's SIFT extraction (CPU), exhaustive matching and incremental mapping, one shared
SIMPLE_RADIAL camera. It is made once and cached in ``out/colmap_benchmark/`` (``SFM_JAX_COLMAP_WORK`` to
move it; the time it took is recorded).

Start: COLMAP's model perturbed (seeded): rotations by 0.1 degree, centres by 1% and points by 0.5% of the
scene's radius, the focal length by +2%, the radial coefficient set to 0. The start is written with
``sj.io.save_colmap`` and read by both sides (pycolmap and ``sj.io.load_colmap``), so both start from the
same numbers. Both refine every pose, every point, the shared focal length and ``k`` with the principal
point fixed (COLMAP's default), with the same tolerances (function 1e-6, gradient 1e-10, parameter 1e-8,
100 iterations). Ceres: ``pycolmap.bundle_adjustment``'s adjuster with COLMAP's default solver choice
(``auto_select_solver_type``) and with DENSE_SCHUR and SPARSE_SCHUR, all threads; sfm_jax:
``linear_solver="auto"``. Both final states are scored by the same function (``sj.bundle.cost``: 0.5 sum
of squared pixel errors).

Times: sfm_jax's ``compile`` = first call - steady, ``steady`` = the best of the timed calls (the whole
``bundle_adjust`` call, its host preparation ``analyze`` included); Ceres' ``time_s`` = the adjuster's
construction (``setup_s``) plus its solve (``solve_s``), the best of its calls. The calls
alternate (Ceres, sfm_jax, Ceres, ...) in one process, so that load affects both sides alike.

Usage::

    python benchmarks/colmap.py [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
IMAGES = ROOT / "tests" / "data" / "temple_ring"
WORK = Path(os.environ.get("SFM_JAX_COLMAP_WORK", ROOT / "out" / "colmap_benchmark"))
TOL = {"function": 1e-6, "gradient": 1e-10, "parameter": 1e-8, "max_steps": 100}
sys.path.insert(0, str(HERE))  # benchmarks/_ceres_bal.py: the Ceres options of every benchmark
CERES = ("auto", "DENSE_SCHUR", "SPARSE_SCHUR")


def make_model() -> tuple[Path, dict]:
    """COLMAP's reconstruction of the temple ring (cached): its directory and how it was made."""
    from _pycolmap_sfm import run_sfm

    model = WORK / "sparse" / "0"
    info_path = WORK / "model_info.json"
    if (model / "cameras.bin").exists() and info_path.exists():
        return model, json.loads(info_path.read_text())
    shutil.rmtree(WORK, ignore_errors=True)
    WORK.mkdir(parents=True)
    names = sorted(p.name for p in IMAGES.glob("temple_*.png"))
    recs, times = run_sfm(WORK, IMAGES, names, camera_model="SIMPLE_RADIAL")
    best = max(recs, key=lambda k: recs[k].num_reg_images())
    if best != 0:
        shutil.move(str(WORK / "sparse" / str(best)), str(WORK / "sparse" / "best"))
        model = WORK / "sparse" / "best"
    info = {
        "images": len(names),
        "registered": recs[best].num_reg_images(),
        "points": recs[best].num_points3D(),
        "observations": recs[best].compute_num_observations(),
        **times,
        "threads": 1,
        "directory": str(model.relative_to(ROOT)) if model.is_relative_to(ROOT) else str(model),
    }
    info_path.write_text(json.dumps(info, indent=2))
    return model, info


def perturbed_start(model_dir: Path, out: Path, seed: int = 0):
    """Write the perturbed start (module docstring) as a COLMAP model in ``out``; return it (ColmapModel)."""
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    import sfm_jax as sj
    from sfm_jax.rotations import rotation_from_axis_angle

    m = sj.io.load_colmap(model_dir)
    p = m.problem
    rng = np.random.default_rng(seed)
    t = np.asarray(p.positions)
    radius = float(np.median(np.linalg.norm(t - t.mean(0), axis=1)))
    dR = np.stack(
        [
            np.asarray(rotation_from_axis_angle(jnp.asarray(w)))
            for w in rng.normal(0, np.radians(0.1) / np.sqrt(3), (p.num_cameras, 3))
        ]
    )
    R = dR @ np.asarray(p.rotations)
    t0 = t + rng.normal(0, 0.01 * radius / np.sqrt(3), t.shape)
    S = np.asarray(p.points) + rng.normal(0, 0.005 * radius / np.sqrt(3), np.asarray(p.points).shape)
    K = np.asarray(p.intrinsics).copy()
    K[..., 0] *= 1.02
    K[..., 3] = 0.0
    start = sj.bundle.make_problem(p.observations, p.camera_index, p.point_index, R, t0, S, K, p.camera_model)
    m = eqx.tree_at(lambda x: x.problem, m, start)
    sj.io.save_colmap(out, m)
    return m


def ceres_solve(start_dir: Path, solver: str):
    """One Ceres solve from the start; ``(setup_s, solve_s, summary dict, refined directory)``."""
    import pycolmap
    from _ceres_bal import bundle_adjustment_options, timed_solve

    rec = pycolmap.Reconstruction(str(start_dir))
    opts = bundle_adjustment_options(solver, os.cpu_count() or 1, **TOL)
    setup_s, solve_s, d = timed_solve(opts, rec)
    out = Path(tempfile.mkdtemp(prefix="sfm_jax_colmap_ceres_"))
    rec.write_binary(str(out))
    return setup_s, solve_s, d, out


#: sfm_jax's rows: the defaults, and the float32 Schur products / Jacobian blocks of ``bundle_adjust``
OURS = {
    "default": {},
    "schur f32": {"schur_precision": "float32"},
    "schur + jacobian f32": {"schur_precision": "float32", "jacobian_precision": "float32"},
}


def ours_solve(problem, options):
    import jax

    import sfm_jax as sj

    t0 = time.perf_counter()
    lm = sj.LMOptions(rtol=TOL["function"], atol=TOL["gradient"], xtol=TOL["parameter"], **options)
    r = sj.bundle_adjust(problem, options=lm, max_steps=TOL["max_steps"], throw=False)
    jax.block_until_ready(r.problem.points)
    return time.perf_counter() - t0, r


def machine():
    from importlib.metadata import version

    import jax
    import pycolmap

    return {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": version("jaxlib"),
        "pycolmap": pycolmap.__version__,
        "loadavg_start": os.getloadavg(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="timed calls per solver (interleaved)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT))
    import sfm_jax as sj

    sj.runtime.limit_blas_threads()  # as the command line does (opt out: SFM_JAX_BLAS_THREADS)
    info = machine()
    model_dir, model_info = make_model()
    start_dir = Path(tempfile.mkdtemp(prefix="sfm_jax_colmap_start_"))
    start = perturbed_start(model_dir, start_dir)
    problem = sj.io.load_colmap(start_dir).problem  # exactly what pycolmap reads
    initial_cost = float(sj.bundle.cost(problem))
    one_shot = {name: ours_solve(problem, opts)[0] for name, opts in OURS.items()}
    ours_times: dict[str, list[float]] = {name: [] for name in OURS}
    ours_res: dict = {}
    ceres_rows: dict[str, list[dict]] = {s: [] for s in CERES}
    for _ in range(args.rounds):
        for s in CERES:
            setup, solve, d, out = ceres_solve(start_dir, s)
            final = float(sj.bundle.cost(sj.io.load_colmap(out).problem))
            shutil.rmtree(out, ignore_errors=True)
            ceres_rows[s].append(
                {
                    "setup_s": setup,
                    "solve_s": solve,
                    "time_s": setup + solve,
                    "summary": d,
                    "final_cost": final,
                    "loadavg": os.getloadavg(),
                }
            )
            print(json.dumps({"ceres": s, "solve_s": solve, "final_cost": final}), flush=True)
        for name, opts in OURS.items():
            t, ours_res[name] = ours_solve(problem, opts)
            ours_times[name].append(t)
            print(
                json.dumps({"sfm_jax": name, "s": t, "final_cost": float(ours_res[name].stats.final_cost)}),
                flush=True,
            )
    rows = []
    for s in CERES:
        best = min(ceres_rows[s], key=lambda r: r["time_s"])
        d = best["summary"]
        rows.append(
            {
                "solver": f"Ceres ({s})" if s != "auto" else "Ceres (COLMAP's default choice)",
                "linear_solver": str(d.get("linear_solver_type_used", s)).removeprefix("LinearSolverType."),
                "time_s": best["time_s"],
                "time_all_s": [r["time_s"] for r in ceres_rows[s]],
                "solve_s": best["solve_s"],
                "setup_s": best["setup_s"],
                "ceres_total_s": d.get("total_time_in_seconds"),
                "iterations": (d.get("num_successful_steps") or 0) + (d.get("num_unsuccessful_steps") or 0),
                "ceres_initial_cost": d.get("initial_cost"),
                "ceres_final_cost": d.get("final_cost"),
                "final_cost": best["final_cost"],
                "termination": str(d.get("termination_type")),
                "loadavg": best["loadavg"],
            }
        )
    fastest = min(rows, key=lambda r: r["time_s"])
    ours = []
    for name in OURS:
        r = ours_res[name]
        steady = min(ours_times[name])
        ours.append(
            {
                "solver": f"sfm_jax ({r.stats.linear_solver}, {name})",
                "options": OURS[name],
                "one_shot_s": one_shot[name],
                "steady_s": steady,
                "steady_all_s": ours_times[name],
                "compile_s": one_shot[name] - steady,
                "iterations": int(r.stats.num_steps),
                "final_cost": float(sj.bundle.cost(r.problem)),
                "result": str(sj.result_name(r.result)),
                "speedup_vs_fastest_ceres": fastest["time_s"] / steady,
                "cost_no_higher_than_every_ceres": all(
                    float(sj.bundle.cost(r.problem)) <= c["final_cost"] for c in rows
                ),
            }
        )
    info["loadavg_end"] = os.getloadavg()
    default = ours[0]
    summary = {
        "initial_cost": initial_cost,
        "ours_final_cost": default["final_cost"],
        "best_ceres_final_cost": min(r["final_cost"] for r in rows),
        "cost_no_higher_than_every_ceres": default["cost_no_higher_than_every_ceres"],
        "speedup_vs_fastest_ceres": default["speedup_vs_fastest_ceres"],
        "best_speedup_with_cost_no_higher": max(
            (o["speedup_vs_fastest_ceres"] for o in ours if o["cost_no_higher_than_every_ceres"]),
            default=None,
        ),
        "fastest_ceres": fastest["solver"],
    }
    doc = {
        "machine": info,
        "model": model_info,
        "start": {
            "cost": initial_cost,
            "camera_model": start.problem.camera_model,
            "images": start.num_images,
            "points": start.problem.num_points,
            "observations": start.problem.num_observations,
        },
        "tolerances": TOL,
        "sfm_jax": ours,
        "ceres": rows,
        "summary": summary,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "colmap.json").write_text(json.dumps(doc, indent=2) + "\n")
    (RESULTS / "colmap.md").write_text(markdown(doc))
    shutil.rmtree(start_dir, ignore_errors=True)
    print(json.dumps(summary, indent=2))


def markdown(doc) -> str:
    m, s, o = doc["machine"], doc["summary"], doc["sfm_jax"][0]
    st = doc["start"]
    lines = [
        "# sfm_jax.bundle_adjust against COLMAP's bundle adjuster (Ceres) on a real COLMAP model",
        "",
        f"Model: COLMAP's reconstruction of tests/data/temple_ring ({doc['model']['registered']} of "
        f"{doc['model']['images']} images registered, {st['points']} points, {st['observations']} "
        f"observations, one shared {st['camera_model']} camera) by pycolmap (SIFT on the CPU, exhaustive "
        f"matching, incremental mapping, one thread: "
        f"{doc['model']['extract_s'] + doc['model']['match_s'] + doc['model']['map_s']:.0f} s, cached). "
        f"Both start from the same perturbed model (cost {st['cost']:.6g}) and refine poses, points, the "
        "focal length and k with the principal point fixed; function / gradient / parameter tolerances "
        "1e-6 / 1e-10 / "
        "1e-8. Final costs are 0.5 sum of squared pixel errors, computed by the same function for both.",
        "",
        f"{m['platform']}, {m['cpus']} CPUs, jax {m['jax']}, pycolmap {m['pycolmap']}. Compare the rows "
        "with each other: both sides ran interleaved in one process.",
        "",
        "| solver | steady s (Ceres: setup + solve (solve)) | compile s | iterations | final cost |",
        "|---|---|---|---|---|",
    ]
    for o in doc["sfm_jax"]:
        lines.append(
            f"| {o['solver']} | {o['steady_s']:.3f} | {o['compile_s']:.1f} | {o['iterations']} | "
            f"{o['final_cost']:.6f} |"
        )
    for r in doc["ceres"]:
        lines.append(
            f"| {r['solver']}, {r['linear_solver']} | {r['time_s']:.3f} ({r['solve_s']:.3f}) | - | "
            f"{r['iterations']} | "
            f"{r['final_cost']:.6f} |"
        )
    lines += [
        "",
        f"With its defaults sfm_jax is {s['speedup_vs_fastest_ceres']:.2f}x faster than the fastest Ceres "
        "run "
        f"({s['fastest_ceres']}) in steady state; its final cost is "
        f"{'no higher than' if s['cost_no_higher_than_every_ceres'] else 'higher than'} every Ceres run's "
        f"({s['ours_final_cost']:.6f} against {s['best_ceres_final_cost']:.6f}). Times are the best of "
        f"{len(o['steady_all_s'])} interleaved calls; the compile time is the first call's excess (no "
        "persistent cache). The fastest sfm_jax row whose final cost is no higher than every Ceres run's is "
        + (
            f"{s['best_speedup_with_cost_no_higher']:.2f}x faster than the fastest Ceres run."
            if s["best_speedup_with_cost_no_higher"] is not None
            else "none."
        ),
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
