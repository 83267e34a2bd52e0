"""Benchmark perspective refinement: sfm_jax (joint, alternating) against scipy and Ceres.

Every solver starts from the same paraperspective factorization of the same Poelman & Kanade scene
(section 6.1 motion, depth 5, 2 px noise) and minimises eq. (43) (squared loss):

* ``sfm_jax.refine`` with ``method="joint"`` (Schur-complement LM; Cholesky or PCG chosen automatically)
  and ``method="alternating"`` (the paper's per-frame / per-point fits);
* ``scipy.optimize.least_squares`` (TRF, finite-difference Jacobian with ``jac_sparsity``, LSMR);
* Ceres 2.2 through pycolmap's bundle adjuster (ITERATIVE_SCHUR + JACOBI preconditioner, 2 threads,
  SIMPLE_PINHOLE camera with fixed intrinsics, pixel residuals, same tolerances as sfm_jax's defaults).

Each (solver, size) runs in a fresh subprocess (peak RSS is that process's ``ru_maxrss``; the sfm_jax
runs use JAX's persistent compilation cache in a fresh directory per benchmark run, so the first process
compiles from cold and a second process on the same shapes reports the cached one-shot time). Times:
``one_shot`` = first call in the process (compile + solve), ``steady`` = best of ``--repeats`` calls after
it, ``compile`` = one_shot - steady. Final costs are compared in normalized units as ``0.5 sum r^2`` (the
engine's and Ceres' convention, half of eq. 43); Ceres' pixel cost is converted.

Usage::

    python benchmarks/refine.py                      # all sizes, all solvers
    python benchmarks/refine.py --sizes 60x60 200x1000 --solvers joint ceres
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
DEFAULT_SIZES = ["60x60", "200x1000", "500x2000", "1000x10000"]
LARGE_ONLY_JAX = {"1000x10000"}
SOLVERS = ["joint", "alternating", "scipy", "ceres"]
DEPTH = 5.0
NOISE_PX = 2.0


def _scene(F, P):
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import sfm_jax as sj
    from sfm_jax import synthetic

    scene = synthetic.poelman_kanade_scene(
        jax.random.PRNGKey(0), DEPTH, noise_px=NOISE_PX, num_frames=F, num_points=P
    )
    init = sj.factorize(scene.tracks, "paraperspective", throw=False)
    # Wait for the scene and the factorization (dispatched asynchronously): otherwise the first timed
    # refine call also waits for them (at 1000x10000 the factorization alone takes about a minute).
    jax.block_until_ready([x for x in jax.tree.leaves((scene, init)) if isinstance(x, jax.Array)])
    # the better of the mirror pair, as refine would keep: solve only that one in every solver
    return scene, init, np


def _init_params(init, np):
    R = np.asarray(init.rotations)
    t = np.asarray(init.positions)
    T = -np.einsum("fij,fj->fi", R, t)
    S = np.asarray(init.points)
    return R, T, S


def run_sfm_jax(F, P, method, repeats):
    import jax

    import sfm_jax as sj

    sj.runtime.enable_compilation_cache()
    sj.runtime.limit_blas_threads()  # opt-in since refine stopped doing it (SFM_JAX_BLAS_THREADS)
    scene, init, np = _scene(F, P)
    kw = dict(method=method, try_mirror=False, throw=False)
    if method == "alternating":
        kw["max_steps"] = 200
    t0 = time.perf_counter()
    rec = sj.refine(scene.tracks, init, **kw)
    jax.block_until_ready(rec.points)
    one_shot = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rec = sj.refine(scene.tracks, init, **kw)
        jax.block_until_ready(rec.points)
        times.append(time.perf_counter() - t0)
    st = rec.stats
    steady = min(times)
    return {
        "one_shot_s": one_shot,
        "steady_s": steady,
        "compile_s": max(one_shot - steady, 0.0),
        "iterations": int(st.num_steps),
        "accepted": int(st.num_accepted),
        "rejected": int(st.num_rejected),
        "cg_iterations": int(st.cg_iterations),
        "linear_solver": st.linear_solver,
        "initial_cost": float(st.initial_cost),
        "final_cost": float(st.final_cost),
        "rms_px": float(st.rms * scene.focal_px),
        "result": str(rec.result == sj.RESULTS.successful),
    }


def _rodrigues(w, np):
    th = np.linalg.norm(w, axis=1)[:, None, None]
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K = K - np.transpose(K, (0, 2, 1))
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)
    return np.eye(3)[None] + a * K + b * (K @ K)


def run_scipy(F, P, repeats):
    import scipy.optimize
    import scipy.sparse

    scene, init, np = _scene(F, P)
    R0, T0, S0 = _init_params(init, np)
    u = np.asarray(scene.tracks)

    def residual(x):
        w = x[: 3 * F].reshape(F, 3)
        T = x[3 * F : 6 * F].reshape(F, 3)
        S = x[6 * F :].reshape(P, 3)
        R = _rodrigues(w, np) @ R0
        X = np.einsum("fij,pj->fpi", R, S) + T[:, None, :]
        return (X[..., :2] / X[..., 2:3] - u).ravel()

    f_idx, p_idx = np.meshgrid(np.arange(F), np.arange(P), indexing="ij")
    rows = np.arange(2 * F * P).reshape(F, P, 2)
    r_all, c_all = [], []
    for k in range(3):
        for blk, base in ((f_idx, 0), (f_idx, 3 * F)):
            r_all.append(rows.reshape(-1))
            c_all.append(np.repeat((base + 3 * blk + k).reshape(-1), 2))
        r_all.append(rows.reshape(-1))
        c_all.append(np.repeat((6 * F + 3 * p_idx + k).reshape(-1), 2))
    sparsity = scipy.sparse.coo_matrix(
        (np.ones(sum(len(r) for r in r_all)), (np.concatenate(r_all), np.concatenate(c_all))),
        shape=(2 * F * P, 6 * F + 3 * P),
    ).tocsr()
    x0 = np.concatenate([np.zeros(3 * F), T0.ravel(), S0.ravel()])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = scipy.optimize.least_squares(
            residual,
            x0,
            jac_sparsity=sparsity,
            method="trf",
            x_scale="jac",
            ftol=1e-6,
            xtol=1e-8,
            gtol=1e-10,
            tr_solver="lsmr",
        )
        times.append(time.perf_counter() - t0)
    return {
        "one_shot_s": times[0],
        "steady_s": min(times),
        "compile_s": 0.0,
        "iterations": int(sol.njev),
        "function_evaluations": int(sol.nfev),
        "initial_cost": float(0.5 * np.sum(residual(x0) ** 2)),
        "final_cost": float(sol.cost),
        "rms_px": float(np.sqrt(np.mean(sol.fun**2)) * float(scene.focal_px)),
        "result": str(sol.success),
    }


def run_ceres(F, P, repeats, threads):
    import pycolmap

    scene, init, np = _scene(F, P)
    R0, T0, S0 = _init_params(init, np)
    f = float(scene.focal_px)
    c = 256.0
    px = np.asarray(scene.tracks) * f + c

    def build():
        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=512, height=512, params=[f, c, c], camera_id=1)
        rec.add_camera_with_trivial_rig(cam)
        for i in range(F):
            img = pycolmap.Image(name=f"{i}", keypoints=px[i], camera_id=1, image_id=i + 1)
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R0[i]), T0[i])
            rec.add_image_with_trivial_frame(img, pose)
        for p in range(P):
            track = pycolmap.Track()
            for i in range(F):
                track.add_element(i + 1, p)
            rec.add_point3D(S0[p], track)
        return rec

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.refine_sensor_from_rig = False
    opts.print_summary = False
    co = opts.ceres
    co.auto_select_solver_type = False
    so = co.solver_options
    so.linear_solver_type = type(so.linear_solver_type).ITERATIVE_SCHUR
    so.preconditioner_type = type(so.preconditioner_type).JACOBI
    so.num_threads = threads
    so.max_num_iterations = 100
    so.function_tolerance = 1e-6
    so.gradient_tolerance = 1e-10
    so.parameter_tolerance = 1e-8
    co.min_num_residuals_for_cpu_multi_threading = 1
    times, summaries = [], []
    initial_cost = None
    for _ in range(repeats):
        rec = build()
        config = pycolmap.BundleAdjustmentConfig()
        for i in range(F):
            config.add_image(i + 1)
        adjuster = pycolmap.create_default_bundle_adjuster(opts, config, rec)
        t0 = time.perf_counter()
        summary = adjuster.solve()
        times.append(time.perf_counter() - t0)
        summaries.append(summary)
    s = summaries[-1]
    ceres_summary = getattr(s, "ceres_summary", s)
    final = getattr(ceres_summary, "final_cost", float("nan"))
    initial = getattr(ceres_summary, "initial_cost", float("nan"))
    iters = getattr(ceres_summary, "num_successful_steps", 0) + getattr(
        ceres_summary, "num_unsuccessful_steps", 0
    )
    return {
        "one_shot_s": times[0],
        "steady_s": min(times),
        "compile_s": 0.0,
        "iterations": int(iters),
        "accepted": int(getattr(ceres_summary, "num_successful_steps", -1)),
        "rejected": int(getattr(ceres_summary, "num_unsuccessful_steps", -1)),
        "initial_cost": initial / f**2 if initial_cost is None else initial_cost,
        "final_cost": final / f**2,
        "rms_px": float(np.sqrt(2.0 * final / (2 * F * P))),
        "threads": threads,
        "result": str(getattr(ceres_summary, "termination_type", "?")),
    }


def worker(args):
    F, P = (int(x) for x in args.size.split("x"))
    if args.solver in ("joint", "alternating"):
        out = run_sfm_jax(F, P, args.solver, args.repeats)
    elif args.solver == "scipy":
        out = run_scipy(F, P, args.repeats)
    else:
        out = run_ceres(F, P, args.repeats, args.threads)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print("RESULT " + json.dumps(out), flush=True)


_CACHE_DIR = [""]


def _spawn(solver, size, repeats, threads, timeout):
    cmd = [sys.executable, __file__, "--worker", "--solver", solver, "--size", size]
    cmd += ["--repeats", str(repeats), "--threads", str(threads)]
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(threads))
    env["SFM_JAX_CACHE"] = _CACHE_DIR[0]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout} s"}
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    return {"error": (proc.stderr or proc.stdout)[-2000:]}


def _load():
    try:
        return os.getloadavg()
    except OSError:  # pragma: no cover
        return (float("nan"),) * 3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=DEFAULT_SIZES, help="FxP, e.g. 60x60 200x1000")
    ap.add_argument("--solvers", nargs="+", default=SOLVERS, choices=SOLVERS)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=1800.0)
    ap.add_argument("--out", default=str(RESULTS / "refine"))
    ap.add_argument("--replace", action="store_true", help="drop earlier runs instead of merging")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--solver", help=argparse.SUPPRESS)
    ap.add_argument("--size", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)

    import jax
    import numpy as np

    runs = []
    load_before = _load()
    _CACHE_DIR[0] = tempfile.mkdtemp(prefix="sfm_jax_refine_bench_cache_")
    for size in args.sizes:
        for solver in args.solvers:
            if size in LARGE_ONLY_JAX and solver != "joint":
                continue
            repeats = 1 if (solver in ("scipy", "alternating") and size != "60x60") else args.repeats
            if size in LARGE_ONLY_JAX:
                repeats = 1
            print(f"{size} {solver} ...", flush=True)
            res = _spawn(solver, size, repeats, args.threads, args.timeout)
            if solver == "joint" and "error" not in res:
                res["second_process"] = _spawn(solver, size, 1, args.threads, args.timeout)
            res.update(solver=solver, size=size, load=_load())
            print("   ", json.dumps(res)[:400], flush=True)
            runs.append(res)
    shutil.rmtree(_CACHE_DIR[0], ignore_errors=True)
    # same final cost within 1% of the joint solve
    for size in args.sizes:
        ref = [r for r in runs if r["size"] == size and r["solver"] == "joint" and "final_cost" in r]
        for r in runs:
            if r["size"] == size and ref and "final_cost" in r:
                r["cost_vs_joint"] = r["final_cost"] / ref[0]["final_cost"] - 1.0
                r["same_cost_1pct"] = abs(r["cost_vs_joint"]) <= 0.01
    meta = {
        "cpu_count": os.cpu_count(),
        "load_before": load_before,
        "load_after": _load(),
        "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "numpy": np.__version__,
        "depth": DEPTH,
        "noise_px": NOISE_PX,
    }
    for mod in ("scipy", "optimistix", "pycolmap"):
        try:
            meta[mod] = __import__(mod).__version__
        except Exception:  # pragma: no cover
            meta[mod] = None
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not args.replace and out.with_suffix(".json").exists():
        # keep the earlier runs of sizes / solvers not rerun now (so `--sizes 60x60` refreshes one row set)
        old = json.loads(out.with_suffix(".json").read_text())
        done = {(r["size"], r["solver"]) for r in runs}
        kept = [r for r in old.get("runs", []) if (r["size"], r["solver"]) not in done]
        order = {s: i for i, s in enumerate(DEFAULT_SIZES)}
        runs = sorted(kept + runs, key=lambda r: (order.get(r["size"], 99), SOLVERS.index(r["solver"])))
        meta["earlier_runs_meta"] = old.get("meta")
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "runs": runs}, indent=1))
    out.with_suffix(".md").write_text(_markdown(meta, runs))
    print(_markdown(meta, runs))


def _markdown(meta, runs):
    lines = [
        "# Perspective refinement benchmark (benchmarks/refine.py)",
        "",
        f"Machine: {meta['cpu_count']} CPUs, {meta['platform']}; load average before {meta['load_before']}, "
        f"after {meta['load_after']} (every row ran in this one process). jax {meta['jax']}, numpy "
        f"{meta['numpy']}, scipy {meta['scipy']}, optimistix {meta['optimistix']}, pycolmap (Ceres) "
        f"{meta['pycolmap']}. Scene: Poelman & Kanade section 6.1 motion, depth {meta['depth']}, "
        f"{meta['noise_px']} px noise, paraperspective start.",
        "",
        "| F x P | solver | steady s | one-shot s | compile s | 2nd-process one-shot s | iters (acc/rej) "
        "| final cost | vs joint | RMS px | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        if "error" in r:
            lines.append(f"| {r['size']} | {r['solver']} | error: {r['error'][:80]!r} |||||||||")
            continue
        second = r.get("second_process", {}).get("one_shot_s")
        acc = f"{r['iterations']} ({r.get('accepted', '-')}/{r.get('rejected', '-')})"
        lines.append(
            f"| {r['size']} | {r['solver']}{' (' + r['linear_solver'] + ')' if 'linear_solver' in r else ''} "
            f"| {r['steady_s']:.4f} | {r['one_shot_s']:.3f} | {r['compile_s']:.2f} | "
            f"{'' if second is None else f'{second:.3f}'} | {acc} | {r['final_cost']:.6g} | "
            f"{r.get('cost_vs_joint', float('nan')):+.2e} | {r['rms_px']:.3f} | {r['peak_rss_mb']:.0f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
