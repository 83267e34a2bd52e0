"""Dense ``sj.refine`` vs the sparse engine (``sj.bundle.refine_sparse``) on refine's own problem.

Steady state (best of 2 after a compiling call), fully visible and low-density synthetic sequences.
Writes benchmarks/results/bundle_vs_refine.{json,md}.

    python benchmarks/bundle_vs_refine.py
"""

# ruff: noqa: E402, E501, B023

import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

import sfm_jax as sj

sj.runtime.limit_blas_threads()  # opt-in, as the CLI does
from sfm_jax._results import RESULTS
from sfm_jax.bundle import refine_sparse, synthetic_sequence
from sfm_jax.reconstruction import Reconstruction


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


rows = []
for F, P, tl in [(30, 300, None), (100, 1000, None), (200, 2000, (10, 30))]:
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
        "observations": int(init.num_observations),
        "density": init.num_observations / (F * P),
    }
    for name, fn in [
        ("refine (dense)", lambda: sj.refine(tracks, rec0, try_mirror=False, throw=False)),
        ("refine_sparse", lambda: refine_sparse(tracks, rec0, throw=False)),
    ]:
        t = time.perf_counter()
        r = fn()
        jax.block_until_ready(r.points)
        one = time.perf_counter() - t
        ts = []
        for _ in range(2):
            t = time.perf_counter()
            r = fn()
            jax.block_until_ready(r.points)
            ts.append(time.perf_counter() - t)
        out[name] = {
            "steady_s": min(ts),
            "one_shot_s": one,
            "final_cost": float(r.stats.final_cost),
            "steps": int(r.stats.num_steps),
            "solver": r.stats.linear_solver,
        }
    out["loadavg"] = os.getloadavg()
    print(json.dumps(out), flush=True)
    rows.append(out)
os.makedirs("benchmarks/results", exist_ok=True)
json.dump(rows, open("benchmarks/results/bundle_vs_refine.json", "w"), indent=2)
lines = [
    "# Dense sj.refine vs the sparse engine on refine's problem (normalized, squared loss)",
    "",
    "Synthetic sequences (sj.bundle.synthetic_sequence), 1e-3 noise, start perturbed by 1%; steady state = best of 2 "
    "after a first (compiling) call. Shared machine: load average per row.",
    "",
    "| F x P | observations | density | dense refine s (steps, solver) | refine_sparse s (steps, solver) | final cost dense / sparse | load |",
    "|---|---|---|---|---|---|---|",
]
for r in rows:
    d, s = r["refine (dense)"], r["refine_sparse"]
    lines.append(
        f"| {r['F']} x {r['P']} | {r['observations']:,} | {r['density']:.2f} | {d['steady_s']:.3f} ({d['steps']}, {d['solver']}) | "
        f"{s['steady_s']:.3f} ({s['steps']}, {s['solver']}) | {d['final_cost']:.6g} / {s['final_cost']:.6g} | {r['loadavg'][0]:.1f} |"
    )
open("benchmarks/results/bundle_vs_refine.md", "w").write("\n".join(lines) + "\n")
