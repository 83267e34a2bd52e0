"""``sfm-jax adjust MODEL_DIR --out DIR``: bundle-adjust a COLMAP model, with camera uncertainties.

Reads the COLMAP sparse model in MODEL_DIR (``sj.io.load_colmap``), refines it with ``sj.bundle_adjust``
(shared intrinsics when the model has one camera, per image otherwise; the principal point fixed unless
``--fixed`` says otherwise; robust loss optional), and writes under DIR:

* the refined model (``cameras``, ``images``, ``points3D``; binary, or text with ``--text``): DIR is a
  COLMAP model directory;
* ``report.json`` and ``report.txt``: the cost (``0.5 sum rho``, pixels squared) and COLMAP's mean
  reprojection error before and after, and each image's centre with its first-order standard deviations
  and its orientation's (degrees), from ``sj.bundle.camera_covariance`` with the gauge of ``--gauge``;
* ``cameras.png``: the cameras with their centres' uncertainty ellipsoids (``--no-plots``: none);
* ``transforms.json`` (+ ``sparse_pc.ply``) with ``--transforms``: the model for nerfstudio / instant-ngp.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["add_parser"]

#: The most reduced-system unknowns (cameras x parameters) for which the covariance is computed by
#: default (a dense eigendecomposition, cubic in this size).
MAX_COVARIANCE_UNKNOWNS = 4000

ADJUST_OUTPUTS = ("report.json", "report.txt", "cameras.png", "transforms.json", "sparse_pc.ply")


def add_parser(sub, positive_int, positive_float, add_cache_options):
    """Register the ``adjust`` subcommand on the argparse ``sub`` (called by ``build_parser``)."""
    p = sub.add_parser(
        "adjust",
        help="bundle-adjust a COLMAP sparse model; report camera uncertainties",
        description="Read a COLMAP sparse model (cameras, images, points3D; .bin or .txt), bundle-adjust "
        "it (sfm_jax.bundle_adjust), and write the refined model, report.json / report.txt (cost before "
        "and after; each camera's centre and orientation standard deviations from the first-order "
        "covariance, gauge fixed by --gauge) and cameras.png (uncertainty ellipsoids) under --out.",
    )
    p.add_argument("model", metavar="MODEL_DIR", help="COLMAP sparse model directory (e.g. sparse/0)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--loss",
        choices=("squared", "huber", "cauchy"),
        default="squared",
        help="loss on each observation's squared reprojection error (default: squared)",
    )
    p.add_argument(
        "--loss-scale",
        type=positive_float,
        metavar="PX",
        help="robust loss scale in pixels (default: 2.5 robust sigmas of the initial errors)",
    )
    p.add_argument(
        "--fixed",
        metavar="NAMES",
        help="comma-separated intrinsics to hold fixed (e.g. 'cx,cy,k2'), 'all' or 'none' (default: the "
        "principal point, as COLMAP does)",
    )
    p.add_argument(
        "--gauge",
        choices=("cameras", "first_camera"),
        default="cameras",
        help="how the covariance's similarity gauge is fixed: the camera centres' centroid, orientation "
        "and scale (default), or the first camera's pose and its distance to the second (COLMAP's)",
    )
    p.add_argument(
        "--max-steps", type=positive_int, default=100, metavar="N", help="LM iterations (default 100)"
    )
    p.add_argument("--text", action="store_true", help="write the model as text files (default: binary)")
    p.add_argument("--transforms", action="store_true", help="also write transforms.json and sparse_pc.ply")
    p.add_argument("--no-covariance", action="store_true", help="skip the camera covariance")
    p.add_argument("--no-plots", action="store_true", help="do not write cameras.png")
    add_cache_options(p)
    p.set_defaults(func=_cmd_adjust)


def _fixed(text, names):
    from ._common import _CLIError

    if text is None:
        return None
    if text.strip().lower() == "all":
        return tuple(names)
    if text.strip().lower() == "none":
        return ()
    out = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in out if n not in names]
    if bad:
        raise _CLIError(f"--fixed: {', '.join(bad)} not among the model's intrinsics {', '.join(names)}")
    return out


def _cmd_adjust(args) -> int:
    import equinox as eqx
    import numpy as np

    from .. import io
    from .._results import is_hard_failure, result_name
    from ..bundle import bundle_adjust, camera_covariance
    from ..intrinsics import get_model
    from ._common import _StepFailed
    from ._outputs import check_out_dir, remove_created, remove_stale

    out = Path(args.out)
    model = io.load_colmap(args.model)
    problem = model.problem
    names = get_model(problem.camera_model).names
    fixed = _fixed(args.fixed, names)
    created = check_out_dir(out)
    print(
        f"{args.model}: {model.num_images} images, {problem.num_points} points, {problem.num_observations} "
        f"observations, camera model {problem.camera_model} "
        f"({'shared' if problem.shared_intrinsics else 'per image'})",
        file=sys.stderr,
    )
    mre0 = model.mean_reprojection_error()
    res = bundle_adjust(
        problem,
        fixed=fixed,
        loss=args.loss,
        loss_scale=args.loss_scale,
        max_steps=args.max_steps,
        throw=False,
    )
    st = res.stats
    if bool(is_hard_failure(res.result)):
        remove_created(created)
        raise _StepFailed(f"bundle adjustment failed: {result_name(res.result)}")
    refined = eqx.tree_at(lambda m: m.problem, model, res.problem)
    report: dict = {
        "model": str(args.model),
        "camera_model": problem.camera_model,
        "images": model.num_images,
        "points": problem.num_points,
        "observations": problem.num_observations,
        "loss": args.loss,
        "fixed": list(get_model(problem.camera_model).fixed if fixed is None else fixed),
        "result": str(result_name(res.result)),
        "cost_before": float(st.initial_cost),
        "cost_after": float(st.final_cost),
        "rms_before_px": float(st.initial_rms),
        "rms_after_px": float(st.rms),
        "mean_reprojection_error_before_px": mre0,
        "mean_reprojection_error_after_px": refined.mean_reprojection_error(),
        "lm_steps": int(st.num_steps),
        "solve_s": float(st.time_solve),
        "intrinsics": np.asarray(res.problem.intrinsics).tolist(),
    }
    cov = None
    dc = 6 + (0 if problem.shared_intrinsics else len(names) - len(report["fixed"]))
    if args.no_covariance:
        report["covariance"] = "skipped (--no-covariance)"
    elif problem.num_cameras * dc > MAX_COVARIANCE_UNKNOWNS:
        report["covariance"] = (
            f"skipped: {problem.num_cameras * dc} unknowns in the reduced camera system, more than "
            f"{MAX_COVARIANCE_UNKNOWNS} (dense)"
        )
    else:
        cov = camera_covariance(res.problem, fixed=fixed, gauge=args.gauge)
        report["covariance"] = {
            "gauge": args.gauge,
            "sigma_px": float(cov.sigma),
            "rank_deficiency": int(cov.rank_deficiency),
            "note": "first order (Gauss-Newton) at the optimum, the free intrinsics marginalised, the noise "
            "sigma estimated from the residuals; orientation sigmas about the world x, y, z axes",
        }
    cams = []
    t = np.asarray(res.problem.positions)
    for i in range(model.num_images):
        row: dict = {
            "image_id": int(model.image_ids[i]),
            "name": model.image_names[i],
            "center": t[i].tolist(),
        }
        if cov is not None:
            row["center_sigma"] = np.asarray(cov.center_std[i]).tolist()
            row["orientation_sigma_deg"] = np.degrees(np.asarray(cov.rotation_std[i])).tolist()
        cams.append(row)
    report["cameras"] = cams
    written = [io.save_colmap(out, refined, binary=not args.text)]
    text = _report_text(report)
    from ..io._files import atomic_write_text

    atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out / "report.txt", text)
    written += [out / "report.json", out / "report.txt"]
    if cov is not None and not args.no_plots:
        from ..plotting import plot_camera_uncertainty

        plot_camera_uncertainty(
            t,
            np.asarray(res.problem.rotations),
            np.asarray(cov.center_cov),
            np.asarray(res.problem.points),
            title=f"{model.num_images} cameras, gauge {args.gauge!r}",
            path=out / "cameras.png",
        )
        written.append(out / "cameras.png")
    if args.transforms:
        written += [io.save_transforms_json(out / "transforms.json", refined), out / "sparse_pc.ply"]
    remove_stale(out, written, ADJUST_OUTPUTS)
    print(text, end="")
    return 0


def _report_text(r: dict) -> str:
    lines = [
        f"{r['model']}: {r['images']} images, {r['points']} points, {r['observations']} observations, "
        f"{r['camera_model']}, loss {r['loss']}, fixed {', '.join(r['fixed']) or 'none'}",
        f"cost (0.5 sum rho, px^2): {r['cost_before']:.6g} -> {r['cost_after']:.6g} in {r['lm_steps']} steps "
        f"({r['result']})",
        f"mean reprojection error (px): {r['mean_reprojection_error_before_px']:.4f} -> "
        f"{r['mean_reprojection_error_after_px']:.4f}",
    ]
    cov = r["covariance"]
    if isinstance(cov, str):
        lines.append(f"covariance: {cov}")
    else:
        lines.append(
            f"first-order camera uncertainty (gauge {cov['gauge']!r}, noise sigma {cov['sigma_px']:.3g} px):"
        )
        lines.append(
            f"{'image':>8}  {'name':<24} {'centre sigma x, y, z':>36}  {'orientation sigma (deg)':>30}"
        )
        for c in r["cameras"]:
            s = " ".join(f"{v:11.4g}" for v in c["center_sigma"])
            o = " ".join(f"{v:9.3g}" for v in c["orientation_sigma_deg"])
            name = c["name"] if len(c["name"]) <= 24 else "..." + c["name"][-21:]
            lines.append(f"{c['image_id']:>8}  {name:<24} {s:>36}  {o:>30}")
    return "\n".join(lines) + "\n"
