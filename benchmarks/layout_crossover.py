"""Benchmark ``sfm_jax.refine``'s two layouts against the observed fraction: where ``"auto"`` should switch.

``refine(..., layout="dense")`` solves on ``(F, P)`` grids with a weight of 0 for what is missing
(:class:`sfm_jax.solve.GridSystem`, ``O(F P)`` per pass); ``layout="sparse"`` on the list of the N
observed entries (:class:`sfm_jax.solve.ListSystem`, ``O(N)``). ``layout="auto"`` picks sparse up to
``sfm_jax.refinement.AUTO_SPARSE_MAX_DENSITY`` observed. This script measures both layouts on the same
problems at several densities, so that the rule's threshold can be read off a committed table.

Problem: a Poelman & Kanade section 6.1 scene (depth 5, 2 px noise), ``--frames`` x ``--points``
(default 100 x 1,000). At density d each point is observed in one run of ``round(d F)`` consecutive
frames starting at a random frame (features entering and leaving the view, as tracks do), given to
``refine`` as ``mask=``. Both layouts start from the paraperspective factorization of the complete
tracks (``try_mirror=False``) and minimise the same cost; their final costs are reported.

Times: ``compile`` = first call minus steady (each density is a new observation pattern, so the sparse
layout compiles one program per density; the dense one compiles once for all densities), ``steady`` =
best of ``--repeats`` calls after the first, the two layouts' repeats interleaved so that machine load
affects both alike; CPU time of the same calls is reported too. Writes
``benchmarks/results/layout_crossover.json`` and ``layout_crossover.md``.

Usage: ``python benchmarks/layout_crossover.py [--frames 100] [--points 1000] [--repeats 3]
[--densities 0.05,0.1,0.15,0.2,0.3,1.0]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

# One BLAS thread (set before numpy loads): threaded OpenBLAS collapses on a shared machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sfm_jax as sj  # noqa: E402
from sfm_jax.refinement import AUTO_SPARSE_MAX_DENSITY  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
LAYOUTS = ("dense", "sparse")


def band_mask(rng: np.random.Generator, F: int, P: int, density: float) -> np.ndarray:
    """``(F, P)`` bool: point p seen in ``round(density F)`` consecutive frames from a random start."""
    length = min(F, max(2, round(density * F)))
    starts = rng.integers(0, F - length + 1, size=P)
    frames = np.arange(F)[:, None]
    return (frames >= starts[None]) & (frames < starts[None] + length)


def timed(fn):
    """``(result, wall s, CPU s)`` of one blocking call."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    jax.block_until_ready(out.points)
    return out, time.perf_counter() - t0, time.process_time() - c0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--densities", default="0.05,0.1,0.15,0.2,0.3,1.0")
    args = ap.parse_args(argv)
    F, P = args.frames, args.points
    densities = [float(d) for d in args.densities.split(",")]

    scene = sj.synthetic.poelman_kanade_scene(
        jax.random.key(0), 5.0, noise_px=2.0, num_frames=F, num_points=P
    )
    init = sj.factorize(scene.tracks, "paraperspective", throw=False)
    jax.block_until_ready([x for x in jax.tree.leaves((scene, init)) if isinstance(x, jax.Array)])
    rng = np.random.default_rng(1)
    load_start = os.getloadavg()
    rows = []
    for density in densities:
        mask = band_mask(rng, F, P, density)

        def call(layout, mask=mask):
            return sj.refine(scene.tracks, init, mask=mask, layout=layout, try_mirror=False, throw=False)

        row: dict = {
            "density": float(mask.mean()),
            "requested_density": density,
            "observations": int(mask.sum()),
        }
        first = {layout: timed(lambda layout=layout: call(layout)) for layout in LAYOUTS}
        wall: dict[str, list[float]] = {layout: [] for layout in LAYOUTS}
        cpu: dict[str, list[float]] = {layout: [] for layout in LAYOUTS}
        last = {}
        for _ in range(args.repeats):
            for layout in LAYOUTS:
                rec, w, c = timed(lambda layout=layout: call(layout))
                wall[layout].append(w)
                cpu[layout].append(c)
                last[layout] = rec
        for layout in LAYOUTS:
            st = last[layout].stats
            steady = min(wall[layout])
            row[layout] = {
                "steady_s": steady,
                "steady_cpu_s": min(cpu[layout]),
                "compile_s": max(first[layout][1] - steady, 0.0),
                "iterations": int(st.num_steps),
                "final_cost": float(st.final_cost),
                "rms_px": float(st.rms * scene.focal_px),
                "layout_used": st.layout,
                "linear_solver": st.linear_solver,
                "result": str(last[layout].result == sj.RESULTS.successful),
            }
        row["dense_over_sparse"] = row["dense"]["steady_s"] / row["sparse"]["steady_s"]
        row["cost_rel_diff"] = abs(row["dense"]["final_cost"] - row["sparse"]["final_cost"]) / row["dense"][
            "final_cost"
        ]
        row["auto_picks"] = "sparse" if row["density"] <= AUTO_SPARSE_MAX_DENSITY else "dense"
        rows.append(row)
        print(
            f"density {row['density']:.3f}: dense {row['dense']['steady_s']:.4f} s, sparse "
            f"{row['sparse']['steady_s']:.4f} s, dense/sparse {row['dense_over_sparse']:.2f}, load "
            f"{os.getloadavg()[0]:.1f}",
            flush=True,
        )
    out = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "jax": jax.__version__,
            "numpy": np.__version__,
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
            "loadavg_start": load_start,
            "loadavg_end": os.getloadavg(),
        },
        "frames": F,
        "points": P,
        "repeats": args.repeats,
        "auto_sparse_max_density": AUTO_SPARSE_MAX_DENSITY,
        "rows": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "layout_crossover.json").write_text(json.dumps(out, indent=1))
    (RESULTS / "layout_crossover.md").write_text(markdown(out))
    print(markdown(out))


def markdown(out: dict) -> str:
    """The results as a markdown page."""
    m = out["machine"]
    la, lb = m["loadavg_start"], m["loadavg_end"]
    lines = [
        "# refine: dense grid against observation-list layout by observed fraction",
        "",
        f"{out['frames']} frames x {out['points']} points (Poelman & Kanade section 6.1 scene, depth 5, 2 px "
        "noise), each point observed in one run of consecutive frames; paraperspective start, "
        f"`try_mirror=False`; steady = best of {out['repeats']} interleaved calls. Machine: "
        f"{m['cpu_count']} CPUs shared with other jobs, load average (1 min) {la[0]:.1f} at the start and "
        f"{lb[0]:.1f} at the end; jax {m['jax']}, numpy {m['numpy']}, float64. `layout=\"auto\"` picks "
        f"sparse up to a density of {out['auto_sparse_max_density']:g}.",
        "",
        "| density | observations | dense steady (s) | sparse steady (s) | dense / sparse "
        "| per iteration, dense / sparse | iterations (dense / sparse) | linear solver (dense / sparse) "
        "| dense compile (s) | sparse compile (s) | converged | cost rel. diff | auto picks |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in out["rows"]:
        d, s = r["dense"], r["sparse"]
        per_iteration = (d["steady_s"] / d["iterations"]) / (s["steady_s"] / s["iterations"])
        converged = "yes" if d["result"] == s["result"] == "True" else f"{d['result']} / {s['result']}"
        lines.append(
            f"| {r['density']:.3f} | {r['observations']:,} | {d['steady_s']:.4f} | {s['steady_s']:.4f} | "
            f"{r['dense_over_sparse']:.2f} | {per_iteration:.2f} | {d['iterations']} / {s['iterations']} | "
            f"{d['linear_solver']} / {s['linear_solver']} | {d['compile_s']:.2f} | {s['compile_s']:.2f} | "
            f"{converged} | {r['cost_rel_diff']:.1e} | {r['auto_picks']} |"
        )
    lines += [
        "",
        "dense / sparse above 1: the observation list is faster (per iteration: the same ratio divided by "
        "the ratio of the iteration counts). Each layout runs with its own `linear_solver=\"auto\"` choice, "
        "as a default call does. converged: both results `successful` (else `False`: the step limit, 100). "
        "Compile: the dense program is compiled once, at the first density; the sparse layout compiles one "
        "program per observation pattern.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys

    if sys.argv[1:] == ["--table"]:  # rewrite layout_crossover.md from layout_crossover.json
        (RESULTS / "layout_crossover.md").write_text(
            markdown(json.loads((RESULTS / "layout_crossover.json").read_text()))
        )
    else:
        main()
