"""Images in, cameras out: ``sj.reconstruct_images`` against COLMAP (pycolmap) on the Middlebury templeRing.

46 calibrated real views on a ring around a 0.20 m object (tests/data/temple_ring, upright, in ring order).
All pipelines get the same 46 PNG files and are scored by ``sj.tracking.camera_errors`` against the
calibration: camera centres after the best similarity alignment in % of the bounding-box diagonal, and
rotation angles (RMS, degrees).

* **COLMAP, incremental** and **COLMAP, global** (GLOMAP's mapper in COLMAP 4): SIFT on the CPU,
  exhaustive matching, one shared PINHOLE camera at the mean calibration, held fixed (``K given``); and the
  incremental mapper with a SIMPLE_RADIAL camera whose focal length is refined (``focal unknown``). One
  thread each (the machine is shared). Time: extraction + matching + mapping, in one call (no compilation).
* **sfm_jax**: ``sj.reconstruct_images(images, intrinsics=K)`` with the per-view calibration matrices, and
  ``sj.reconstruct_images(images)`` without (one shared focal length estimated, with its sigma). ``compile``
  is the first call's time less the second's (``steady``), both in this process.

Results: benchmarks/results/images_to_cameras.json and .md.

Usage::

    python benchmarks/images_to_cameras.py [--skip-colmap] [--skip-unknown]

``--skip-colmap`` keeps the COLMAP rows of the previous results file (they do not depend on sfm_jax).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
IMAGES = ROOT / "tests" / "data" / "temple_ring"
sys.path.insert(0, str(ROOT / "tests"))


def _score(R, pos, cams):
    from sfm_jax import tracking

    reg = np.isfinite(np.asarray(pos)).all(1)
    e = tracking.camera_errors(
        np.asarray(R)[reg], np.asarray(pos)[reg], cams["R"][reg], cams["positions"][reg], cams["scene_size"]
    )
    return {
        "registered": int(reg.sum()),
        "position_pct": 100 * e["position"],
        "rotation_deg": e["rotation_deg"],
    }


def _colmap(mapper: Literal["incremental", "global"], cams, names, *, focal_known: bool):
    from _pycolmap_sfm import run_sfm

    work = Path(tempfile.mkdtemp(prefix="colmap_"))
    try:
        K = cams["K"].mean(0)  # fx, fy, cx, cy (0-based pixel centres)
        recs, times = run_sfm(
            work,
            IMAGES,
            names,
            camera_model="PINHOLE" if focal_known else "SIMPLE_RADIAL",
            # COLMAP: the first pixel's centre at 0.5
            camera_params=f"{K[0]},{K[1]},{K[2] + 0.5},{K[3] + 0.5}" if focal_known else None,
            mapper=mapper,
            refine_intrinsics=not focal_known,
        )
        rec = recs[max(recs, key=lambda k: recs[k].num_reg_images())]
        F = len(names)
        R, pos = np.full((F, 3, 3), np.nan), np.full((F, 3), np.nan)
        focal = float("nan")
        for img in rec.images.values():
            if not img.has_pose:
                continue
            f = names.index(img.name)
            T = img.cam_from_world()
            R[f] = T.rotation.matrix()
            pos[f] = -R[f].T @ np.asarray(T.translation)
            focal = float(rec.cameras[img.camera_id].params[0])
        out = _score(R, pos, cams)
        out.update(**times, total_s=sum(times.values()), focal=focal)
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _ours(images, cams, *, focal_known: bool):
    import sfm_jax as sj

    Kp = cams["K"]
    K = np.zeros((len(Kp), 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = Kp[:, 0], Kp[:, 1], Kp[:, 2], Kp[:, 3], 1.0
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        r = sj.reconstruct_images(images, intrinsics=K if focal_known else None)
        times.append(time.perf_counter() - t0)
    out = _score(r.rotations, r.positions, cams)
    out.update(
        first_s=times[0],
        steady_s=times[1],
        compile_s=times[0] - times[1],
        focal=r.focal,
        focal_std=r.focal_std,
        k1=r.k1,
        rms_px=r.stages[-1].rms_px,
        stages={
            s.name: {
                "seconds": s.seconds,
                "tracks": s.tracks,
                "observations": s.observations,
                "rms_px": s.rms_px,
                "note": s.note,
            }
            for s in r.stages
        },
        summary=r.summary(),
    )
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument(
        "--skip-colmap", action="store_true", help="only sfm_jax; keep the previous COLMAP rows"
    )
    parser.add_argument("--skip-unknown", action="store_true", help="only the K-given rows")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from helpers import load_temple_ring
    from tracking import load_now, run_meta

    load_before = load_now()
    images, cams = load_temple_ring()
    meta_cams = json.loads((IMAGES / "cameras.json").read_text())["cameras"]
    names = [c["file"] for c in meta_cams]
    rows = []
    cases = [True] if args.skip_unknown else [True, False]
    previous = RESULTS / "images_to_cameras.json"
    kept = json.loads(previous.read_text())["rows"] if args.skip_colmap and previous.exists() else []
    for known in cases:
        label = "K given" if known else "focal unknown"
        if args.skip_colmap:
            rows += [r for r in kept if r["pipeline"].startswith("COLMAP") and r["case"] == label]
        else:
            for mapper in ("incremental", "global") if known else ("incremental",):
                r = _colmap(mapper, cams, names, focal_known=known)
                rows.append({"pipeline": f"COLMAP {mapper}", "case": label, **r})
                print(rows[-1], flush=True)
        r = _ours(images, cams, focal_known=known)
        rows.append({"pipeline": "sfm_jax reconstruct_images", "case": label, **r})
        print({k: v for k, v in rows[-1].items() if k != "stages"}, flush=True)
    meta = run_meta(load_before)
    try:
        import pycolmap

        meta["pycolmap"] = pycolmap.__version__
    except ImportError:  # pragma: no cover
        meta["pycolmap"] = None
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "images_to_cameras.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# Images to cameras on the templeRing: sfm_jax against COLMAP (benchmarks/images_to_cameras.py)",
        "",
        f"{meta['machine']}, {meta['cpus']} CPUs, jax {meta['jax']}, pycolmap {meta['pycolmap']}; load "
        f"{meta['load_before']} before, {meta['load_after']} after. 46 views in ring order; errors after a "
        "similarity alignment to the calibration (centres in % of the 0.2034 m box diagonal, rotation RMS).",
        "",
        "| pipeline | case | registered | centres % | rotation deg | focal px | compile s | steady s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        focal = f"{r['focal']:.1f}" + (f" +/- {r['focal_std']:.1f}" if r.get("focal_std") else "")
        if "steady_s" in r:
            comp, steady = f"{r['compile_s']:.1f}", f"{r['steady_s']:.1f}"
        else:
            comp = "-"
            steady = f"{r['total_s']:.1f} ({r['extract_s']:.1f} + {r['match_s']:.1f} + {r['map_s']:.1f})"
        lines.append(
            f"| {r['pipeline']} | {r['case']} | {r['registered']} | {r['position_pct']:.2f} | "
            f"{r['rotation_deg']:.2f} | {focal} | {comp} | {steady} |"
        )
    lines += ["", "COLMAP's steady time is extraction + matching + mapping."]
    if args.skip_colmap and kept:
        lines += ["The COLMAP rows are those of an earlier run of this script (not rerun with sfm_jax's)."]
    md = "\n".join(lines) + "\n"
    (RESULTS / "images_to_cameras.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
