"""Benchmark: the defaults on templeRing's SIFT tracks (47 x 7,484), first call and steady, fresh processes.

The case is ``tests/data/temple_sift_tracks.npz``: templeRing's SIFT tracks from COLMAP, 47 frames x 7,484
tracks, 46,906 observations (13% of the matrix), normalized by the calibration. Two calls, each with the
library's defaults:

* ``factorize``: ``sj.factorize(tracks, "paraperspective", mask=mask)`` (the missing-data path: five random
  starts of the low-rank fit, the metric step, the polish; one compiled program);
* ``reconstruct_robust``: ``sj.reconstruct_robust(tracks, mask=mask)`` (factorize, then twice: reject,
  re-factorize, refine under perspective).

Each call runs in a fresh subprocess with a new, empty persistent compilation cache (``SFM_JAX_CACHE``
pointed at a temporary folder): the first call's wall and CPU time (process user + system, both cores) is
what a user waits for in a new process, compilation included; the second call in the same process is the
steady time. The child counts the XLA compilations of each call (``jax_log_compiles``) and sums their
reported compile times (wall), and reports the result and, for ``reconstruct_robust``, the features rejected
in each round and the reprojection RMS of the final reconstruction.

The baseline a user would compare with is the same call on another checkout of the package
(``--baseline PATH``, e.g. the commit before a change): the two run in alternation, ``--repeats`` times, so
that a change in the machine's load affects both alike. Without ``--baseline`` only this checkout runs.

Run: ``python benchmarks/sift_tracks.py [--baseline PATH] [--repeats N] [--calls factorize,...]``.
Writes ``benchmarks/results/sift_tracks.json`` and ``sift_tracks.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/_compile_log.py
from _compile_log import PREAMBLE  # noqa: E402

RESULTS_DIR = Path(__file__).resolve().parent / "results"
DATA = ROOT / "tests" / "data" / "temple_sift_tracks.npz"

CHILD = PREAMBLE + r"""
for h in logging.getLogger().handlers:
    h.setLevel(logging.ERROR)
logging.getLogger("sfm_jax").setLevel(logging.ERROR)
d = np.load(sys.argv[1])
tracks, mask = d["tracks"], d["mask"]
what = sys.argv[2]


def rms(rec, m):
    p = np.asarray(sj.project(rec.points, rec.rotations, rec.positions, rec.model))
    return float(np.sqrt(np.sum(np.where(m[..., None], p - tracks, 0.0) ** 2) / (2 * m.sum())))


out = []
for _ in range(2):
    compiles.clear()
    w, c = time.perf_counter(), time.process_time()
    if what == "factorize":
        rec = sj.factorize(tracks, "paraperspective", mask=mask)
        jax.block_until_ready(rec.points)
        extra = {"rms": rms(rec, mask)}
    else:
        res = sj.reconstruct_robust(tracks, mask=mask)
        rec = res.reconstruction
        jax.block_until_ready(rec.points)
        extra = {"rms": rms(rec, np.asarray(res.mask)), "rejected": np.asarray(res.rejected).tolist()}
    w, c = time.perf_counter() - w, time.process_time() - c
    out.append(dict(wall_s=w, cpu_s=c, result=str(rec.result).split("<")[-1].rstrip(">"),
                    compilations=len(compiles), compile_s=sum(t for _, t in compiles), **extra))
print("RESULT " + json.dumps(out))
"""


def run_child(code_root: Path, what: str) -> list[dict]:
    with tempfile.TemporaryDirectory() as cache:
        env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
        env.update(SFM_JAX_CACHE=cache, PYTHONPATH=str(code_root), OPENBLAS_NUM_THREADS="1")
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(DATA), what],
            capture_output=True,
            text=True,
            env=env,
            cwd=code_root,
            timeout=3600,
        )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{what} in {code_root} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT ") :])


def commit(path: Path) -> str:
    try:
        out = subprocess.run(["git", "-C", str(path), "rev-parse", "--short", "HEAD"], capture_output=True)
        dirty = subprocess.run(
            ["git", "-C", str(path), "status", "--porcelain", "--untracked-files=no", "sfm_jax"],
            capture_output=True,
        )
        return (out.stdout.decode().strip() or "unknown") + ("+changes" if dirty.stdout.strip() else "")
    except OSError:
        return "unknown"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main():
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--baseline", type=Path, help="another checkout of the package to compare with")
    ap.add_argument("--repeats", type=int, default=1, help="alternations of baseline and this checkout")
    ap.add_argument("--calls", default="factorize,reconstruct_robust")
    args = ap.parse_args()
    versions = [("this", ROOT)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    rows = []
    for what in args.calls.split(","):
        for rep in range(args.repeats):
            for name, path in versions[::-1] if rep % 2 else versions:
                first, steady = run_child(path, what)
                row = dict(call=what, code=name, commit=commit(path), repeat=rep, first=first, steady=steady)
                rows.append(row)
                print(json.dumps(rows[-1]), flush=True)
    meta = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": __import__("importlib.metadata").metadata.version("jax"),
        "case": "templeRing SIFT tracks, 47 x 7,484, 46,906 observations (tests/data/temple_sift_tracks.npz)",
    }
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / "sift_tracks.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    lines = [
        "# The defaults on templeRing's SIFT tracks (47 x 7,484)",
        "",
        f"{meta['cpu']}, {meta['cores']} cores; jax {meta['jax']}. Each row is a fresh process with an empty "
        "persistent compilation cache: the first call (compilation included) and a second, steady call. CPU "
        "is the process's user + system time over both cores; compile is the sum of XLA's reported compile "
        "times (wall). Rows of one call alternate between the checkouts.",
        "",
        "| call | code | first wall (s) | first CPU (s) | compilations | compile (s) | steady wall (s) "
        "| steady CPU (s) | result | RMS | rejected |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f, s = r["first"], r["steady"]
        lines.append(
            f"| {r['call']} | {r['code']} ({r['commit']}) | {f['wall_s']:.1f} | {f['cpu_s']:.1f} | "
            f"{f['compilations']} | {f['compile_s']:.1f} | {s['wall_s']:.1f} | {s['cpu_s']:.1f} | "
            f"{s['result']} | {s['rms']:.3e} | {s.get('rejected', '')} |"
        )
    (RESULTS_DIR / "sift_tracks.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
