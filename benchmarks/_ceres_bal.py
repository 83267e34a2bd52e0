"""Ceres (through pycolmap) on a BAL problem: each BAL camera its own COLMAP RADIAL camera, principal point 0.

Run as a script (one process per solver, so that peak memory is per run):

    python benchmarks/_ceres_bal.py FILE SOLVER THREADS [REPEATS]   ->  prints one JSON line
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
import warnings

import numpy as np


def build(problem):
    """A pycolmap Reconstruction of a ``BundleProblem`` (package convention = COLMAP's: +z forward)."""
    import pycolmap

    R = np.asarray(problem.rotations)
    T = np.asarray(problem.translations)
    K = np.asarray(problem.per_camera_intrinsics())
    obs = np.asarray(problem.observations)
    cam = np.asarray(problem.camera_index)
    pt = np.asarray(problem.point_index)
    X = np.asarray(problem.points)
    rec = pycolmap.Reconstruction()
    C = len(R)
    point2d_idx = np.zeros(len(obs), np.int64)
    for c in range(C):
        f, k1, k2 = K[c]
        camera = pycolmap.Camera(
            model="RADIAL", width=2000, height=2000, params=[f, 0.0, 0.0, k1, k2], camera_id=c + 1
        )
        rec.add_camera_with_trivial_rig(camera)
        sel = np.nonzero(cam == c)[0]
        point2d_idx[sel] = np.arange(len(sel))
        image = pycolmap.Image(name=f"{c}", keypoints=obs[sel], camera_id=c + 1, image_id=c + 1)
        pose = pycolmap.Rigid3d(np.concatenate([R[c], T[c][:, None]], axis=1))
        rec.add_image_with_trivial_frame(image, pose)
    order = np.argsort(pt, kind="stable")
    bounds = np.searchsorted(pt[order], np.arange(len(X) + 1))
    for p in range(len(X)):
        track = pycolmap.Track()
        for i in order[bounds[p] : bounds[p + 1]]:
            track.add_element(int(cam[i]) + 1, int(point2d_idx[i]))
        rec.add_point3D(X[p], track)
    return rec


def bundle_adjustment_options(
    solver: str, threads: int, function=1e-6, gradient=1e-10, parameter=1e-8, max_steps=100
):
    """``pycolmap.BundleAdjustmentOptions`` for the benchmarks' Ceres runs.

    Focal length and extra parameters refined, principal point fixed (COLMAP's default); ``solver`` a
    Ceres linear solver type (ITERATIVE_SCHUR with the SCHUR_JACOBI preconditioner) or ``"auto"``
    (COLMAP's own choice); the tolerances are Ceres' function, gradient and parameter tolerances.
    """
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = True
    opts.refine_principal_point = False
    opts.refine_extra_params = True
    so = opts.ceres.solver_options
    if solver != "auto":
        opts.ceres.auto_select_solver_type = False
        so.linear_solver_type = getattr(type(so.linear_solver_type), solver)
        if solver == "ITERATIVE_SCHUR":
            so.preconditioner_type = type(so.preconditioner_type).SCHUR_JACOBI
    so.num_threads = threads
    so.function_tolerance = function
    so.gradient_tolerance = gradient
    so.parameter_tolerance = parameter
    so.max_num_iterations = max_steps
    return opts


def timed_solve(opts, rec):
    """One COLMAP bundle adjustment of ``rec`` (every registered image); ``(setup_s, solve_s, summary)``."""
    import pycolmap

    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    t0 = time.perf_counter()
    adjuster = pycolmap.create_default_bundle_adjuster(opts, config, rec)
    t1 = time.perf_counter()
    summary = adjuster.solve()
    t2 = time.perf_counter()
    cs = summary.ceres_summary if hasattr(summary, "ceres_summary") else summary
    return t1 - t0, t2 - t1, cs.todict() if hasattr(cs, "todict") else {}


def solve(path, solver, threads, repeats=3):
    """Load, build, solve ``repeats`` times from the file's start; return the figures of the fastest solve.

    Each solve gets a fresh reconstruction (a solve refines it in place), so every repeat starts at the
    file's values; ``ceres_total_s`` is Ceres' own ``total_time_in_seconds`` (preprocessing included),
    the best of the repeats as for sfm_jax's steady state, and ``ceres_total_all_s`` lists them all.
    """

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    import jax

    jax.config.update("jax_enable_x64", True)
    import sfm_jax as sj

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        problem = sj.io.load_bal(path)
    opts = bundle_adjustment_options(solver, threads)
    opts.ceres.min_num_residuals_for_cpu_multi_threading = 1
    runs = []
    for _ in range(repeats):
        setup_s, solve_s, d = timed_solve(opts, build(problem))
        runs.append((d.get("total_time_in_seconds", solve_s), setup_s, solve_s, d))
    total, setup, solve_s, d = min(runs, key=lambda r: r[0])
    return {
        "solver": solver,
        "threads": threads,
        "setup_s": setup,
        "solve_s": solve_s,
        "ceres_total_s": total,
        "ceres_total_all_s": [r[0] for r in runs],
        "initial_cost": d.get("initial_cost"),
        "final_cost": d.get("final_cost"),
        "iterations": d.get("num_successful_steps", 0) + d.get("num_unsuccessful_steps", 0),
        "successful_steps": d.get("num_successful_steps"),
        "termination": str(d.get("termination_type")),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "loadavg": os.getloadavg(),
    }


if __name__ == "__main__":
    repeats = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    print(json.dumps(solve(sys.argv[1], sys.argv[2], int(sys.argv[3]), repeats)))
