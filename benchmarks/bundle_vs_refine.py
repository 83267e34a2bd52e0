"""``sj.refine``'s two layouts on its own problem: dense ``(F, P)`` arrays vs the observation list.

``layout="dense"`` (the factored Schur LM of ``sfm_jax._refine``) against ``layout="sparse"`` (the bundle
adjuster's engine over the N observed entries), and what ``layout="auto"`` picks
(``sj.refinement.AUTO_SPARSE_MAX_DENSITY``), on synthetic sequences (``sj.bundle.synthetic_sequence``:
a camera moving past the scene, each point seen by a run of frames) from fully visible down to 5 %
density. Steady state = best of ``REPEATS`` calls after a first (compiling) call, all in one process; the
sparse times include the per-call host preparation (listing the observations, ``analyze``). Writes
benchmarks/results/bundle_vs_refine.{json,md} (the layout table, and with ``--memory`` the peak-memory table;
each run replaces its own part).

    python benchmarks/bundle_vs_refine.py [--quick]   # --quick: three cases, printed only
    python benchmarks/bundle_vs_refine.py --memory   # peak RSS of each layout at 400 x 10,000, 1.5 %
"""

# ruff: noqa: E402, E501, B023

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

import sfm_jax as sj

sj.runtime.limit_blas_threads()  # opt-in, as the CLI does
from sfm_jax._results import RESULTS
from sfm_jax.bundle import synthetic_sequence
from sfm_jax.reconstruction import Reconstruction
from sfm_jax.refinement import AUTO_SPARSE_MAX_DENSITY, RefineStats

REPEATS = 3
# (F, P, track length range or None for fully visible)
CASES = [
    (30, 300, None),
    (100, 1000, None),
    (100, 1000, (65, 85)),
    (100, 1000, (40, 60)),
    (100, 1000, (25, 35)),
    (100, 1000, (15, 25)),
    (100, 1000, (5, 15)),
    (100, 1000, (3, 7)),
    (200, 2000, (10, 30)),
]
QUICK = [(30, 300, None), (100, 1000, (25, 35)), (100, 1000, (5, 15))]


def recon(R, t, S):
    F, P = R.shape[0], S.shape[0]
    return Reconstruction(
        rotations=R,
        positions=t,
        points=S,
        depths=jnp.ones(F),
        M=jnp.zeros((2 * F, 3)),
        T=jnp.zeros(2 * F),
        singular_values=jnp.zeros(min(2 * F, P)),
        Q=jnp.eye(3),
        result=RESULTS.successful,
        model="perspective",
    )


def timed(fn):
    t = time.perf_counter()
    r = fn()
    jax.block_until_ready(r.points)
    one = time.perf_counter() - t
    ts = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        r = fn()
        jax.block_until_ready(r.points)
        ts.append(time.perf_counter() - t)
    return r, one, min(ts)


MEMORY_CASE = (400, 10000, (4, 8))  # 1.5 % observed: 4M entries, 60k observations


def memory_worker(layout):
    """Peak RSS of one refine call (5 LM steps) in this fresh process, after the inputs are built."""
    import resource

    F, P, tl = MEMORY_CASE
    _, init = synthetic_sequence(
        F, P, track_length=tl, camera_model="normalized", noise_px=1e-3, perturb=0.01
    )
    tracks = np.full((F, P, 2), np.nan)
    tracks[np.asarray(init.camera_index), np.asarray(init.point_index)] = np.asarray(init.observations)
    rec0 = recon(init.rotations, init.positions, init.points)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t = time.perf_counter()
    r = sj.refine(tracks, rec0, layout=layout, try_mirror=False, max_steps=5, throw=False)
    jax.block_until_ready(r.points)
    seconds = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(
        "RESULT "
        + json.dumps(
            {
                "layout": layout,
                "rss_inputs_mb": before,
                "peak_rss_mb": after,
                "seconds_with_compile": seconds,
                "observations": int(init.num_observations),
                "F": F,
                "P": P,
                "tracks_mb": tracks.nbytes / 2**20,
            }
        ),
        flush=True,
    )


def memory_rows():
    import subprocess
    import sys

    rows = []
    for layout in ("sparse", "dense"):
        proc = subprocess.run(
            [sys.executable, __file__, "--memory-worker", layout], capture_output=True, text=True
        )
        line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
        rows.append(json.loads(line[0][7:]) if line else {"layout": layout, "error": proc.stderr[-500:]})
        print(rows[-1], flush=True)
    return rows


RESULTS_DIR = Path(__file__).resolve().parent / "results"


def _markdown(data):
    lines = [
        "# sj.refine's layouts: dense (F, P) arrays vs the observation list (normalized, squared loss)",
        "",
    ]
    rows, meta = data.get("rows"), data.get("meta", {})
    if rows:
        lines += [
            "Synthetic sequences (sj.bundle.synthetic_sequence), 1e-3 noise, start perturbed by 1%, no mirror; "
            f"steady state = best of {meta['repeats']} after a first (compiling) call, sparse times include the "
            f"host preparation. `auto` uses the sparse layout up to density {meta['AUTO_SPARSE_MAX_DENSITY']}. "
            f"{meta['cpu_count']} CPUs, jax {meta['jax']}; load average per row.",
            "",
            "| F x P | observations | density | dense s (steps, solver) | sparse s (steps, solver) | dense / sparse | auto picks (s) | compile dense / sparse s | rel. cost diff | load |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            d, s, a = r["dense"], r["sparse"], r["auto"]
            lines.append(
                f"| {r['F']} x {r['P']} | {r['observations']:,} | {r['density']:.2f} | {d['steady_s']:.3f} ({d['steps']}, {d['solver']}) | "
                f"{s['steady_s']:.3f} ({s['steps']}, {s['solver']}) | {r['dense_over_sparse']:.2f} | {a['layout']} ({a['steady_s']:.3f}) | "
                f"{d['compile_s']:.1f} / {s['compile_s']:.1f} | {r['relative_cost_difference']:.1e} | {r['loadavg'][0]:.1f} |"
            )
        lines.append("")
    memory = data.get("memory")
    if memory:
        F, P, tl = MEMORY_CASE
        lines += [
            f"## Peak memory: {F} x {P}, tracks of {tl[0]}-{tl[1]} frames, 5 LM steps",
            "",
            "Each layout in a fresh process; RSS after building the inputs and the process's peak after the call "
            "(compilation included).",
            "",
            "| layout | observations | tracks MB | RSS with inputs MB | peak RSS MB | seconds (with compile) |",
            "|---|---|---|---|---|---|",
        ]
        for r in memory["rows"]:
            if "error" in r:
                lines.append(f"| {r['layout']} | error |||||")
                continue
            lines.append(
                f"| {r['layout']} | {r['observations']:,} | {r['tracks_mb']:.0f} | {r['rss_inputs_mb']:.0f} | "
                f"{r['peak_rss_mb']:.0f} | {r['seconds_with_compile']:.1f} |"
            )
        lines.append("")
    return "\n".join(lines)


def write(part, value):
    """Update one part (``rows`` with ``meta``, or ``memory``) of results/bundle_vs_refine.{json,md}."""
    RESULTS_DIR.mkdir(exist_ok=True)
    path = RESULTS_DIR / "bundle_vs_refine.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data.update(value if part == "rows" else {"memory": value})
    path.write_text(json.dumps(data, indent=2) + "\n")
    (RESULTS_DIR / "bundle_vs_refine.md").write_text(_markdown(data))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="three cases only, printed (no results written)")
    ap.add_argument("--memory", action="store_true", help="only the peak-memory comparison")
    ap.add_argument("--memory-worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_worker:
        return memory_worker(args.memory_worker)
    if args.memory:
        write("memory", {"rows": memory_rows(), "loadavg": os.getloadavg()})
        return
    rows = []
    for F, P, tl in QUICK if args.quick else CASES:
        truth, init = synthetic_sequence(
            F, P, track_length=tl, camera_model="normalized", noise_px=1e-3, perturb=0.01, seed=0
        )
        tracks = np.full((F, P, 2), np.nan)
        tracks[np.asarray(init.camera_index), np.asarray(init.point_index)] = np.asarray(init.observations)
        tracks = jnp.asarray(tracks)
        rec0 = recon(init.rotations, init.positions, init.points)
        out = {
            "F": F,
            "P": P,
            "track_length": tl,
            "observations": int(init.num_observations),
            "density": init.num_observations / (F * P),
            "load_before": os.getloadavg(),
        }
        for layout in ("dense", "sparse", "auto"):
            r, one, steady = timed(
                lambda: sj.refine(tracks, rec0, layout=layout, try_mirror=False, throw=False)
            )
            st = r.stats
            assert isinstance(st, RefineStats)
            out[layout] = {
                "steady_s": steady,
                "one_shot_s": one,
                "compile_s": max(one - steady, 0.0),
                "final_cost": float(st.final_cost),
                "steps": int(st.num_steps),
                "solver": st.linear_solver,
                "layout": st.layout,
                "result": sj.result_name(r.result),
            }
        out["relative_cost_difference"] = abs(out["sparse"]["final_cost"] / out["dense"]["final_cost"] - 1)
        out["dense_over_sparse"] = out["dense"]["steady_s"] / out["sparse"]["steady_s"]
        out["loadavg"] = os.getloadavg()
        print(json.dumps(out), flush=True)
        rows.append(out)
    if args.quick:
        return
    meta = {
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "AUTO_SPARSE_MAX_DENSITY": AUTO_SPARSE_MAX_DENSITY,
        "repeats": REPEATS,
    }
    write("rows", {"meta": meta, "rows": rows})


if __name__ == "__main__":
    main()
