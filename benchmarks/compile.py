"""Benchmark: first-call (compile) and steady time of the public entry points at the shipped examples' size.

Each entry point runs in two fresh subprocesses that share a new, empty persistent compilation cache
(``SFM_JAX_CACHE`` pointed at a temporary folder, no ``JAX_COMPILATION_CACHE_DIR``): in the first (empty
cache) the first call's wall time is what a user waits for in a new process, the best of three further calls
(same shapes, same process) is the steady time; the second process repeats the first call with the cache
that the first one filled: JAX's (only programs that took 1 s or more to compile are stored, its default
threshold) and the package's stored programs (``sfm_jax-programs``: loaded without tracing, whatever their
compile time). ``warm first - steady`` is what a warm first call still costs over a steady one. The
baseline, in two more processes with a cache of their own, repeats both with the package's stored
programs switched off (JAX's cache only: every program traced and lowered in each process, as before
they were stored); its warm first call is reported. The child also counts the XLA compilations of the
first call (``jax_log_compiles``'s "Finished XLA compilation" lines, which JAX also writes for a program
read from its persistent cache; a stored program that is loaded writes none) and sums their times. The
command line ``sfm-jax reconstruct example_tracks.csv --refine`` is timed as a whole command (process
start to exit, wall and CPU), with an empty and a warm cache, and the warm command of the baseline.

Inputs: the example tracks (``sfm_jax/data/example_tracks.csv``, 24 frames x 40 points with missing entries),
the first 10 hotel frames for ``track``, a small synthetic BAL-style problem for ``bundle_adjust``.

Run: ``python benchmarks/compile.py [NAME ...]``. Writes ``benchmarks/results/compile.json`` and
``compile.md``; a run of some entry points keeps the other rows of the previous results (the table says
which were rerun).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/_compile_log.py
from _compile_log import PREAMBLE  # noqa: E402

SETUP = PREAMBLE + r"""
import jax.numpy as jnp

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
        "_, prob = sj.bundle.synthetic_sequence(24, 400, camera_model='bal', perturb=0.01)",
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
compiles.clear()  # count the call's own programs, not the set-up's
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


# the baseline: JAX's cache only (the package's stored programs neither read nor written)
NO_STORED = "import sfm_jax._program_cache as _pc\n_pc.CachedProgram._path = lambda self, key: None\n"


def _child(code: str, cache: str) -> tuple[dict, float]:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(SFM_JAX_CACHE=cache, PYTHONPATH=str(ROOT))
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t
    if proc.returncode:
        return {"error": proc.stderr.strip().splitlines()[-1][:300]}, wall
    return json.loads(proc.stdout.strip().splitlines()[-1]), wall


def run_case(name: str) -> dict:
    prep, call = CASES[name]
    code = CHILD.format(setup=SETUP, prep=prep, call=call)
    with tempfile.TemporaryDirectory() as cache:
        out, wall = _child(code, cache)
        if "error" in out:
            return out
        out["process_s"] = wall
        warm, wall = _child(code, cache)
        if "error" not in warm:
            out |= {"warm_first_s": warm["first_s"], "warm_compiles": warm["compiles"]}
            out["warm_process_s"] = wall
    with tempfile.TemporaryDirectory() as cache:  # the baseline: its own JAX cache, no stored programs
        _child(NO_STORED + code, cache)
        base, _ = _child(NO_STORED + code, cache)
        if "error" not in base:
            out["warm_first_jax_cache_only_s"] = base["first_s"]
    return out


def _children_cpu() -> float:
    """User + system CPU seconds of this process's finished children."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_cli() -> dict:
    """``sfm-jax reconstruct example_tracks.csv --refine`` as a whole command: empty, then warm cache."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        cache, dest = os.path.join(tmp, "cache"), os.path.join(tmp, "out")
        env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
        env.update(SFM_JAX_CACHE=cache, PYTHONPATH=str(ROOT))
        args = ["reconstruct", "sfm_jax/data/example_tracks.csv", "--refine", "--out", dest]
        cmd = [sys.executable, "-m", "sfm_jax", *args]
        main = f"import sys\nfrom sfm_jax.cli import main\nsys.exit(main({args!r}))"
        base = [sys.executable, "-c", NO_STORED + main]
        runs = [("empty_cache_s", cmd, cache), ("warm_cache_s", cmd, cache)]
        # the baseline: a cache of its own, filled by a first run, without stored programs
        runs += [("", base, cache + "-base"), ("warm_jax_cache_only_s", base, cache + "-base")]
        for label, run, where in runs:
            env["SFM_JAX_CACHE"] = where
            t, cpu = time.perf_counter(), _children_cpu()
            proc = subprocess.run(run, capture_output=True, text=True, env=env, cwd=ROOT)
            if not label:
                continue
            out[label] = time.perf_counter() - t
            out[label.removesuffix("_s") + "_cpu_s"] = _children_cpu() - cpu
            if proc.returncode:
                return {"error": proc.stderr.strip().splitlines()[-1][:300]}
            out[label.removesuffix("_s") + "_stages"] = next(
                line.split(None, 2)[2] for line in proc.stdout.splitlines() if line.startswith("time (s)")
            )
    return out


def main(names: list[str]) -> None:
    names = names or list(CASES)
    load0 = os.getloadavg()
    rows = {}
    for name in names:
        rows[name] = run_case(name)
        print(name, rows[name], flush=True)
    cli = run_cli()
    print("cli", cli, flush=True)
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_before": load0,
        "load_after": os.getloadavg(),
        "jax": importlib.metadata.version("jax"),
    }
    RESULTS_DIR.mkdir(exist_ok=True)
    previous = RESULTS_DIR / "compile.json"
    if names != list(CASES) and previous.exists():  # a partial run keeps the other rows' last values
        kept = json.loads(previous.read_text()).get("results", {})
        rows = {name: rows.get(name, kept.get(name)) for name in CASES if name in rows or name in kept}
    data = {"meta": meta, "results": rows, "cli": cli}
    (RESULTS_DIR / "compile.json").write_text(json.dumps(data, indent=1) + "\n")
    lines = [
        "# First call (compile) and steady time of the entry points",
        "",
        f"Fresh processes per entry point, sharing a new persistent cache; {meta['cpus']} CPUs, load "
        f"average {load0[0]:.1f} before, {meta['load_after'][0]:.1f} after (times scale with the load: "
        "compare the columns of a row). Example size: 24 frames x 40 points."
        + ("" if names == list(CASES) else f" Rerun: {', '.join(names)}; the other rows: an earlier run."),
        "",
        "| entry point | first call, empty cache (s) | first call, warm cache (s) | steady (s) "
        "| warm first - steady (s) | warm first, JAX cache only (s) | XLA compilations "
        "| their compile time (s) | warm compilations | steady recompiles |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        if "error" in r:
            lines.append(f"| {name} | error: {r['error']} | | | | | | | | |")
            continue
        warm = f"{r['warm_first_s']:.2f}" if "warm_first_s" in r else ""
        gap = f"{r['warm_first_s'] - r['steady_s']:.2f}" if "warm_first_s" in r else ""
        base = f"{r['warm_first_jax_cache_only_s']:.2f}" if "warm_first_jax_cache_only_s" in r else ""
        lines.append(
            f"| {name} | {r['first_s']:.2f} | {warm} | {r['steady_s']:.4f} | {gap} | {base} | "
            f"{r['compiles']} | {r['compile_s']:.2f} | {r.get('warm_compiles', '')} | "
            f"{r['recompiles_steady']} |"
        )
    if "error" in cli:
        lines += ["", f"`sfm-jax reconstruct example_tracks.csv --refine`: error: {cli['error']}"]
    else:
        lines += [
            "",
            "`sfm-jax reconstruct sfm_jax/data/example_tracks.csv --refine`, the whole command in a fresh "
            f"process: {cli['empty_cache_s']:.1f} s with an empty cache ({cli['empty_cache_cpu_s']:.1f} s of "
            f"CPU), {cli['warm_cache_s']:.1f} s with a warm one ({cli['warm_cache_cpu_s']:.1f} s of CPU); "
            f"with the warm cache but without the stored programs (JAX's cache only) "
            f"{cli['warm_jax_cache_only_s']:.1f} s ({cli['warm_jax_cache_only_cpu_s']:.1f} s of CPU).",
        ]
    (RESULTS_DIR / "compile.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
