"""Benchmark: first-call (compile) and steady time of the public entry points at the shipped examples' size.

Each entry point runs in a fresh subprocess with no persistent compilation cache (``SFM_JAX_CACHE=0``, no
``JAX_COMPILATION_CACHE_DIR``): the first call's wall time is what a user waits for in a new process, the
second call (same shapes, same process) is the steady time. The child also counts the XLA compilations of the
first call (``jax_log_compiles``) and sums their reported compile times. The baseline a user would compare
with is the steady time: the compile overhead is ``first - steady``.

Inputs: the example tracks (``sfm_jax/data/example_tracks.csv``, 24 frames x 40 points with missing entries),
the first 10 hotel frames for ``track``, a small synthetic BAL-style problem for ``bundle_adjust``.

Run: ``python benchmarks/compile.py [NAME ...]``. Writes ``benchmarks/results/compile.json`` and
``compile.md``.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"
ROOT = Path(__file__).resolve().parents[1]

SETUP = r"""
import json, logging, re, sys, time
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_log_compiles", True)
import numpy as np
import jax.numpy as jnp
import sfm_jax as sj

compiles = []


class _Count(logging.Handler):
    def emit(self, record):
        m = re.search(r"Finished XLA compilation of (.*) in ([0-9.e-]+) s", record.getMessage())
        if m:
            compiles.append((m.group(1)[:80], float(m.group(2))))


logging.getLogger("jax").addHandler(_Count())
logging.getLogger("jax").setLevel(logging.DEBUG)
for h in logging.getLogger().handlers:
    h.setLevel(logging.WARNING)
ex = sj.data.load_example()
tracks_full = jnp.asarray(ex.normalized(fill=0.0))
mask = jnp.asarray(ex.mask)
"""

CASES = {
    "factorize orthographic": (
        "T = jnp.where(mask[..., None], tracks_full, tracks_full.mean(axis=1, keepdims=True))",
        "sj.factorize(T, 'orthographic', throw=False)",
    ),
    "factorize scaled_orthographic": (
        "T = jnp.where(mask[..., None], tracks_full, tracks_full.mean(axis=1, keepdims=True))",
        "sj.factorize(T, 'scaled_orthographic', throw=False)",
    ),
    "factorize paraperspective": (
        "T = jnp.where(mask[..., None], tracks_full, tracks_full.mean(axis=1, keepdims=True))",
        "sj.factorize(T, 'paraperspective', throw=False)",
    ),
    "factorize paraperspective, mask": (
        "",
        "sj.factorize(tracks_full, 'paraperspective', mask=mask, throw=False)",
    ),
    "lowrank.affine_low_rank": (
        "from sfm_jax.camera import measurement_matrix\nW = measurement_matrix(tracks_full)\n"
        "M2 = jnp.concatenate([mask, mask])",
        "sj.lowrank.affine_low_rank(W, M2)",
    ),
    "refine": (
        "init = sj.factorize(tracks_full, 'paraperspective', mask=mask, throw=False)",
        "sj.refine(tracks_full, init, mask=mask, throw=False)",
    ),
    "reconstruct_robust": ("", "sj.reconstruct_robust(tracks_full, 'paraperspective', mask=mask)"),
    "uniqueness.analyze": (
        "T = jnp.where(mask[..., None], tracks_full, tracks_full.mean(axis=1, keepdims=True))",
        "sj.uniqueness.analyze(T)",
    ),
    "flow.fit": (
        "rng = np.random.default_rng(0)\nxy = jnp.asarray(rng.normal(size=(200, 2)))\n"
        "uv = jnp.asarray(0.01 * rng.normal(size=(200, 2)))",
        "sj.flow.fit(xy, uv)",
    ),
    "bundle_adjust": (
        "prob = sj.bundle.synthetic_sequence(24, 400, camera_model='bal', perturb=0.01)",
        "sj.bundle.bundle_adjust(prob, camera_model='bal')",
    ),
    "track": (
        "from sfm_jax.data import _datasets\nimport glob\n"
        "imgs = sorted(glob.glob(str(_datasets.hotel_path().parent / 'hotel' / '*.png')))[:10]",
        "sj.tracking.track(imgs)",
    ),
}

CHILD = r"""
{setup}
{prep}
t = time.perf_counter()
out = {call}
jax.block_until_ready(out)
first = time.perf_counter() - t
n_first, c_first = len(compiles), sum(c for _, c in compiles)
steady = []
for _ in range(3):
    t = time.perf_counter()
    jax.block_until_ready({call})
    steady.append(time.perf_counter() - t)
print(json.dumps({{"first_s": first, "steady_s": min(steady), "compiles": n_first,
                  "compile_s": c_first, "recompiles_steady": len(compiles) - n_first,
                  "programs": sorted(compiles, key=lambda x: -x[1])[:5]}}))
"""


def run_case(name: str) -> dict:
    prep, call = CASES[name]
    code = CHILD.format(setup=SETUP, prep=prep, call=call)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(SFM_JAX_CACHE="0", PYTHONPATH=str(ROOT))
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t
    if proc.returncode:
        return {"error": proc.stderr.strip().splitlines()[-1][:300], "process_s": wall}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_s"] = wall
    return out


def main(names: list[str]) -> None:
    names = names or list(CASES)
    load0 = os.getloadavg()
    rows = {}
    for name in names:
        rows[name] = run_case(name)
        print(name, rows[name], flush=True)
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_before": load0,
        "load_after": os.getloadavg(),
    }
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / "compile.json").write_text(json.dumps({"meta": meta, "results": rows}, indent=1) + "\n")
    lines = [
        "# First call (compile) and steady time of the entry points",
        "",
        f"Fresh process per entry point, no persistent cache; {meta['cpus']} CPUs, load average "
        f"{load0[0]:.1f} before, {meta['load_after'][0]:.1f} after. Example size: 24 frames x 40 points.",
        "",
        "| entry point | first call (s) | steady (s) | XLA compilations | their compile time (s) "
        "| steady recompiles |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        if "error" in r:
            lines.append(f"| {name} | error: {r['error']} | | | | |")
            continue
        lines.append(
            f"| {name} | {r['first_s']:.2f} | {r['steady_s']:.4f} | {r['compiles']} | {r['compile_s']:.2f} | "
            f"{r['recompiles_steady']} |"
        )
    (RESULTS_DIR / "compile.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
