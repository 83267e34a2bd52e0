"""Interleaved A/B timing of the dense ``sj.refine`` against an older checkout, robust to machine load.

Two worker processes, one per version (``PYTHONPATH`` = this tree, or ``--old`` = a checkout of an older
commit, e.g. ``git worktree add ../old COMMIT``), each build the same Poelman & Kanade scene (section
6.1 motion, depth 5, 2 px noise, paraperspective start), compile, then time one call per round, in the
order old, new, new, old, ...: ``full`` is the whole eager ``sj.refine(tracks, init, try_mirror=False)``
(argument checks, layout choice, the compiled program), ``core`` the compiled dense program alone
(``_refine_one``). CPU time (``time.process_time``, all threads of the worker) and wall time are both
recorded; the ratio new / old is taken per round, so a load change between rounds cancels out. BLAS is
limited to one thread in both (the old code did it inside ``refine``, the new one through
``sj.runtime.limit_blas_threads``).

Usage::

    git worktree add ../old COMMIT
    python benchmarks/experiments/refine_ab.py --old ../old --size 500x2000 --rounds 16

Writes ``benchmarks/results/refine_ab.json`` and ``refine_ab.md``; the two versions are recorded by their
commits, not by their paths.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def _commit(root: str) -> str:
    """The checked-out commit of ``root`` (``git describe --always --dirty``), or ``unknown``."""
    try:
        out = subprocess.run(
            ["git", "-C", root, "describe", "--always", "--dirty"], capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.stdout.strip()


def worker(F: int, P: int) -> None:
    """Build, compile, then answer each 'go' line on stdin with one JSON line of timings."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import lineax as lx
    import optimistix as optx

    import sfm_jax as sj
    from sfm_jax import synthetic

    try:
        from sfm_jax import refinement as m

        new = True
        sj.runtime.limit_blas_threads(1)
    except ImportError:  # before the split of sfm_jax.refine (a callable module then)
        import importlib

        m = importlib.import_module("sfm_jax.refine")
        new = False
        m._auto_limit_blas()
    with jax.numpy_rank_promotion("allow"):  # old code broadcast implicitly in sj.project
        scene = synthetic.poelman_kanade_scene(
            jax.random.PRNGKey(0), 5.0, noise_px=2.0, num_frames=F, num_points=P
        )
        init = sj.factorize(scene.tracks, "paraperspective", throw=False)
    jax.block_until_ready([x for x in jax.tree.leaves((scene, init)) if isinstance(x, jax.Array)])
    n = 6 * F + 3 * P
    adjoint = optx.ImplicitAdjoint(
        linear_solver=lx.SVD() if n <= 3000 else lx.CG(rtol=1e-10, atol=1e-14, max_steps=10 * n)
    )
    opts = dict(
        method="joint",
        loss="squared",
        linear_solver="pcg" if F > 32 else "cholesky",
        preconditioner="jacobi",
        max_steps=100,
        rtol=1e-6,
        atol=1e-10,
        xtol=1e-8,
        adjoint=adjoint,
    )
    d = scene.tracks.dtype
    args = [scene.tracks, None, *(jnp.asarray(a, d) for a in (init.rotations, init.positions, init.points))]
    args += [jnp.asarray(init.singular_values), jnp.asarray(init.Q), None]
    if new:
        args += [init.result, False]

    def full():
        return sj.refine(scene.tracks, init, method="joint", try_mirror=False, throw=False)

    def core():
        return m._refine_one(*args, **opts)

    for fn in (full, core):
        jax.block_until_ready(fn().points)
    rec = full()
    print(
        json.dumps({"steps": int(rec.stats.num_steps), "cost": float(rec.stats.final_cost)}),
        flush=True,
    )
    for line in sys.stdin:
        if line.strip() == "quit":
            break
        out = {}
        for name, fn in (("full", full), ("core", core)):
            c0, w0 = time.process_time(), time.perf_counter()
            jax.block_until_ready(fn().points)
            out[name] = {"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0}
        print(json.dumps(out), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=False, help="root of the older checkout (holds sfm_jax/)")
    ap.add_argument("--size", default="500x2000")
    ap.add_argument("--rounds", type=int, default=16)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    F, P = (int(x) for x in args.size.split("x"))
    if args.worker:
        worker(F, P)
        return 0
    if not args.old:
        ap.error("--old is required")
    roots = {"old": str(Path(args.old).resolve()), "new": str(ROOT)}
    commits = {k: _commit(r) for k, r in roots.items()}

    def start(root):
        env = dict(os.environ, PYTHONPATH=root, OPENBLAS_NUM_THREADS="1")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--size", args.size]
        return subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd="/"
        )

    procs = {k: start(r) for k, r in roots.items()}
    info = {k: json.loads(p.stdout.readline()) for k, p in procs.items()}
    res: dict[str, list] = {"old": [], "new": []}
    loads = [os.getloadavg()]
    for i in range(args.rounds):
        for k in ("old", "new") if i % 2 == 0 else ("new", "old"):
            procs[k].stdin.write("go\n")
            procs[k].stdin.flush()
            res[k].append(json.loads(procs[k].stdout.readline()))
        loads.append(os.getloadavg())
    for p in procs.values():
        p.stdin.write("quit\n")
        p.stdin.flush()
        p.wait()
    summary = {}
    for part in ("full", "core"):
        for k in res:
            w = [r[part]["wall"] for r in res[k]]
            c = [r[part]["cpu"] for r in res[k]]
            summary[f"{k}_{part}"] = {
                "wall_min": min(w),
                "wall_median": statistics.median(w),
                "cpu_min": min(c),
                "cpu_median": statistics.median(c),
            }
        cpu = [n[part]["cpu"] / o[part]["cpu"] for o, n in zip(res["old"], res["new"], strict=True)]
        wall = [n[part]["wall"] / o[part]["wall"] for o, n in zip(res["old"], res["new"], strict=True)]
        summary[f"ratio_{part}"] = {
            "cpu_median": statistics.median(cpu),
            "wall_median": statistics.median(wall),
        }
    out = ROOT / "benchmarks" / "results" / "refine_ab"
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "size": args.size,
        "rounds": args.rounds,
        "commits": commits,
        "info": info,
        "loads": loads,
        "summary": summary,
        "runs": res,
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    lines = [
        f"# refine A/B, {args.size}, {args.rounds} interleaved rounds (benchmarks/experiments/refine_ab.py)",
        "",
        f"old = {commits['old']}, new = {commits['new']}; load average {loads[0]} before, {loads[-1]} after.",
        "",
        "| part | version | CPU min s | CPU median s | wall min s | wall median s |",
        "|---|---|---|---|---|---|",
    ]
    for part in ("full", "core"):
        for k in ("old", "new"):
            s = summary[f"{k}_{part}"]
            lines.append(
                f"| {part} | {k} | {s['cpu_min']:.3f} | {s['cpu_median']:.3f} | {s['wall_min']:.3f} | "
                f"{s['wall_median']:.3f} |"
            )
    lines.append("")
    for part in ("full", "core"):
        r = summary[f"ratio_{part}"]
        lines.append(
            f"* {part}: new / old per round, median CPU {r['cpu_median']:.3f}, wall {r['wall_median']:.3f}"
        )
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
