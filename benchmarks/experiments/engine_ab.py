"""A/B of the one Levenberg-Marquardt engine against an older checkout, interleaved in one run.

Two workloads, each a user's call with the defaults:

* ``refine``: ``sj.refine`` on the 500 x 2000 Poelman & Kanade scene of benchmarks/refine.py (section 6.1
  motion, depth 5, 2 px noise) from its paraperspective factorization, ``try_mirror=False``;
* ``bundle``: ``sj.bundle_adjust(problem, camera_model="bal")`` on BAL Ladybug problem-49.

Each side is a persistent worker process (its own ``PYTHONPATH``: this checkout, or ``--old``) that
compiles once and then runs one timed call per request; the driver asks the sides in turn, round after round
(A B B A ...), so that the machine's load affects both alike, and reports each side's best and median
steady time and the final cost. The old side calls ``sj.runtime.limit_blas_threads()`` first, as the old
benchmark scripts did (its solvers did not limit the BLAS threads themselves); the new side does not (the
solvers scope the limit to each call). Variants of the new side with other :class:`sfm_jax.LMOptions` run
beside them.

Usage::

    git worktree add /tmp/old 9f3c0a2
    python benchmarks/experiments/engine_ab.py --old /tmp/old --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
RESULTS = ROOT / "benchmarks" / "experiments" / "results"
BAL = Path("/work/shared/data/bal/problem-49-7776-pre.txt")

WORKER = r"""
import json, os, sys, time, warnings
sys.path = [sys.argv[5]] + [p for p in sys.path if p not in ("", os.getcwd())]  # this side's checkout first
import jax
jax.config.update("jax_enable_x64", True)
import sfm_jax as sj
workload, old, variant = sys.argv[1], sys.argv[2] == "1", json.loads(sys.argv[3])
if old:
    sj.runtime.limit_blas_threads()
kw = {}
if variant:
    kw["options"] = sj.LMOptions(**variant)
if workload == "refine":
    from sfm_jax import synthetic
    scene = synthetic.poelman_kanade_scene(jax.random.PRNGKey(0), 5.0, noise_px=2.0, num_frames=500,
                                           num_points=2000)
    init = jax.block_until_ready(sj.factorize(scene.tracks, "paraperspective", throw=False))
    def call():
        rec = sj.refine(scene.tracks, init, try_mirror=False, throw=False, **kw)
        jax.block_until_ready(rec.points)
        return rec.stats
else:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = sj.io.load_bal(sys.argv[4])
    def call():
        res = sj.bundle_adjust(prob, camera_model="bal", throw=False, **kw)
        jax.block_until_ready(res.problem.points)
        return res.stats
t = time.perf_counter()
st = call()
first = time.perf_counter() - t
print(json.dumps({"first_s": first}), flush=True)
for line in sys.stdin:
    t, c = time.perf_counter(), time.process_time()
    st = call()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    print(json.dumps({"wall_s": wall, "cpu_s": cpu, "final_cost": float(st.final_cost),
                      "initial_cost": float(st.initial_cost), "steps": int(st.num_steps),
                      "linear_solver": st.linear_solver}), flush=True)
"""

#: The new side's variants (name -> LMOptions fields); {} is the defaults.
VARIANTS = {
    "refine": {"new": {}, "new schur_jacobi": {"preconditioner": "schur_jacobi"}},
    "bundle": {
        "new": {},
        "new cholesky f32": {"schur_precision": "float32", "jacobian_precision": "float32"},
    },
}


class Worker:
    def __init__(self, name, root, workload, old, variant):
        env = dict(
            os.environ, PYTHONPATH=str(root), OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "")
        )
        if not env["OPENBLAS_NUM_THREADS"]:
            del env["OPENBLAS_NUM_THREADS"]
        args = [sys.executable, "-c", WORKER, workload, "1" if old else "0", json.dumps(variant), str(BAL)]
        args.append(str(Path(root).resolve()))
        self.name = name
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self.first = json.loads(self._read())["first_s"]
        self.runs: list[dict] = []

    def _read(self):
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.name} died")
        return line

    def run(self):
        assert self.proc.stdin is not None
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        self.runs.append(json.loads(self._read()))

    def close(self):
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait()


def ab(workload, old_root, rounds):
    sides = [("old", old_root, True, {})] + [(n, ROOT, False, v) for n, v in VARIANTS[workload].items()]
    workers = [Worker(n, root, workload, old, v) for n, root, old, v in sides]
    try:
        for r in range(rounds):
            order = workers if r % 2 == 0 else workers[::-1]
            for w in order:
                w.run()
    finally:
        for w in workers:
            w.close()
    rows = []
    for w in workers:
        walls = sorted(x["wall_s"] for x in w.runs)
        rows.append(
            {
                "workload": workload,
                "side": w.name,
                "first_s": w.first,
                "best_s": walls[0],
                "median_s": walls[len(walls) // 2],
                "best_cpu_s": min(x["cpu_s"] for x in w.runs),
                "final_cost": w.runs[-1]["final_cost"],
                "initial_cost": w.runs[-1]["initial_cost"],
                "steps": w.runs[-1]["steps"],
                "linear_solver": w.runs[-1]["linear_solver"],
                "walls_s": [x["wall_s"] for x in w.runs],
            }
        )
    base = rows[0]["best_s"]
    for row in rows:
        row["best_vs_old"] = row["best_s"] / base
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", required=True, help="checkout of the code before the engine (e.g. 9f3c0a2)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--workloads", nargs="+", default=["refine", "bundle"])
    args = p.parse_args(argv)
    meta = {
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "old": str(args.old),
        "rounds": args.rounds,
        "loadavg_before": os.getloadavg(),
    }
    rows = []
    for workload in args.workloads:
        rows += ab(workload, Path(args.old), args.rounds)
    meta["loadavg_after"] = os.getloadavg()
    meta["date"] = time.strftime("%Y-%m-%d")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "engine_ab.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = [
        "# engine_ab: the one LM engine against the code before it",
        "",
        f"{meta['cpus']} CPUs ({meta['processor'] or meta['machine']}); {args.rounds} interleaved rounds per "
        "side, steady wall time after one compiling call. Compare the rows of one workload with each "
        "other: they ran interleaved in one run.",
        "",
        "| workload | side | best s | median s | best CPU s | vs old (best) | first call s | steps | solver "
        "| final cost |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['workload']} | {r['side']} | {r['best_s']:.3f} | {r['median_s']:.3f} | "
            f"{r['best_cpu_s']:.3f} | "
            f"{r['best_vs_old']:.2f} | {r['first_s']:.1f} | {r['steps']} | {r['linear_solver']} | "
            f"{r['final_cost']:.6g} |"
        )
    lines += [
        "",
        "Costs: the old `refine` reported eq. (43)'s `sum rho`; the engine reports `0.5 sum rho` everywhere,",
        "so the old refine row's cost is twice the new one's at the same optimum.",
    ]
    (RESULTS / "engine_ab.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
