"""Benchmark sfm_jax.lowrank.low_rank / affine_low_rank on hard missing-data problems.

Problems:

* ``dino``: the Oxford dinosaur (``sfm_jax/data/dino.txt``, real data: 72 x 319, 23% observed, 77%
  missing), rank 4 with no centring; best known RMS 1.084673 (Hong & Fitzgibbon 2015). "Success" is an
  RMS within 1e-4 relative of it. Also ``affine_low_rank`` (the rank-3 affine fit under
  ``factorize(..., mask=)``).
* ``band80``: a 60 x 200 rank-3 matrix with 0.01 noise, 80% missing in a band (features entering and
  leaving, a flyover).
* ``hotel_band75``: the real CMU hotel tracks (``sfm_jax/data/hotel_tracks.csv``, 102 x 491) with 75% of
  the entries removed in a band (the hotel notebook's case); rank 4 and affine.

For each: compile time (first batch of 20 starts minus a steady one), seconds per random start at steady
state (starts one after another, the default; one vmapped batch of ``LOWRANK_VMAP_STARTS`` (20) for
comparison), median accepted iterations, and how many of ``LOWRANK_STARTS`` (100) random starts
(``LOWRANK_ABLATION_STARTS``, 40, for ``affine_low_rank``) reach the optimum: the known one for the dinosaur,
else the best cost found by any method on that model (within 1e-6 relative). Baselines a user would
write, in the same run, from random starts: alternating least squares in NumPy (batched normal
equations, stopping at a relative decrease of 1e-10 or 2,000 sweeps; ``LOWRANK_ALS_STARTS``, 5, starts)
and ``scipy.optimize.least_squares`` (trf, sparse Jacobian, lsmr) on the joint (U, V) objective
(``LOWRANK_SCIPY_STARTS``, 3). The counts used are in the results. The machine load is recorded before
and after. Writes ``benchmarks/results/lowrank.json`` and ``lowrank.md``.
"""

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

# One BLAS thread: on a shared, oversubscribed machine OpenBLAS's threaded LAPACK (the 288 x 288 Cholesky
# of each Levenberg-Marquardt step) measured 50-100x slower than single-threaded. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.optimize  # noqa: E402
import scipy.sparse  # noqa: E402

import sfm_jax as sj  # noqa: E402
from sfm_jax.lowrank import affine_low_rank, low_rank  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
NUM_STARTS = int(os.environ.get("LOWRANK_STARTS", 100))
BATCH = 20
ABLATION_STARTS = int(os.environ.get("LOWRANK_ABLATION_STARTS", 40))
VMAP_STARTS = int(os.environ.get("LOWRANK_VMAP_STARTS", 20))
SCIPY_STARTS = int(os.environ.get("LOWRANK_SCIPY_STARTS", 3))
ALS_STARTS = int(os.environ.get("LOWRANK_ALS_STARTS", 5))
SAME = 1e-6  # relative cost tolerance for "reached the best optimum"


# ----------------------------------------------------------------------------------------------
# Problems.
# ----------------------------------------------------------------------------------------------


def band(seed=1, m=60, n=200, r=3, missing=0.8, noise=0.01):
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(m, r)) @ rng.normal(size=(n, r)).T + noise * rng.normal(size=(m, n))
    length = int(round((1 - missing) * m))
    starts = np.clip(np.sort(rng.integers(-length // 2, m - length // 2, size=n)), 0, m - length)
    rows = np.arange(m)[:, None]
    return W, (rows >= starts[None]) & (rows < starts[None] + length)


def hotel_band(missing=0.75, seed=2):
    """The real CMU hotel tracks (complete, 51 x 491, pixels) with a synthetic band of missing frames."""
    import sfm_jax.data

    path = sfm_jax.data.hotel_path()
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    f, p = data[:, 0].astype(int), data[:, 1].astype(int)
    F, P = f.max() + 1, p.max() + 1
    W = np.zeros((2 * F, P))
    W[f, p], W[F + f, p] = data[:, 2], data[:, 3]
    rng = np.random.default_rng(seed)
    length = int(round((1 - missing) * F))
    starts = np.clip(np.sort(rng.integers(-length // 2, F - length // 2, size=P)), 0, F - length)
    frames = np.arange(F)[:, None]
    vis = (frames >= starts[None]) & (frames < starts[None] + length)
    return W, np.concatenate([vis, vis], axis=0)


# ----------------------------------------------------------------------------------------------
# Baselines.
# ----------------------------------------------------------------------------------------------


def _solve_rows(A, Wm, Dm, ridge=1e-12):
    """Weighted LS for each row of the unknown: min sum_j D_ij (x_i . a_j - W_ij)^2; A (n, r)."""
    G = np.einsum("ij,jk,jl->ikl", Dm, A, A)
    G += ridge * np.trace(G, axis1=1, axis2=2)[:, None, None] * np.eye(A.shape[1])[None]
    b = (Dm * Wm) @ A
    return np.linalg.solve(G, b[..., None])[..., 0]


def als(W, D, U0, max_sweeps=2000, rtol=1e-10):
    """Alternating least squares (the baseline a user would write), batched normal equations."""
    Wc = np.where(D > 0, W, 0.0)
    U = U0.copy()
    V = _solve_rows(U, Wc.T, D.T)
    cost = 0.5 * np.sum(D * (U @ V.T - Wc) ** 2)
    for sweep in range(1, max_sweeps + 1):
        U = _solve_rows(V, Wc, D)
        V = _solve_rows(U, Wc.T, D.T)
        new = 0.5 * np.sum(D * (U @ V.T - Wc) ** 2)
        if cost - new <= rtol * cost:
            return U, V, new, sweep, True
        cost = new
    return U, V, cost, max_sweeps, False


def scipy_lsq(W, D, U0, max_nfev=300):
    """scipy.optimize.least_squares (trf, sparse Jacobian, lsmr) on the joint (U, V) objective."""
    m, n = W.shape
    r = U0.shape[1]
    ii, jj = np.nonzero(D > 0)
    s = np.sqrt(D[ii, jj])
    w = W[ii, jj]
    V0 = _solve_rows(U0, np.where(D > 0, W, 0.0).T, D.T)
    nobs = ii.size
    rows = np.repeat(np.arange(nobs), 2 * r)
    ucols = (ii[:, None] * r + np.arange(r)[None]).ravel()
    vcols = (m * r + jj[:, None] * r + np.arange(r)[None]).ravel()
    cols = np.stack([ucols.reshape(nobs, r), vcols.reshape(nobs, r)], axis=1).ravel()

    def split(x):
        return x[: m * r].reshape(m, r), x[m * r :].reshape(n, r)

    def fun(x):
        U, V = split(x)
        return s * (np.einsum("ok,ok->o", U[ii], V[jj]) - w)

    def jac(x):
        U, V = split(x)
        vals = np.stack([s[:, None] * V[jj], s[:, None] * U[ii]], axis=1).ravel()
        return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(nobs, (m + n) * r))

    sol = scipy.optimize.least_squares(
        fun,
        np.concatenate([U0.ravel(), V0.ravel()]),
        jac=jac,  # pyright: ignore[reportArgumentType]  (scipy's stubs type jac as str; a callable is documented)
        method="trf",
        tr_solver="lsmr",
        max_nfev=max_nfev,
        xtol=1e-12,
        ftol=1e-10,
        gtol=1e-12,
    )
    U, V = split(sol.x)
    return U, V, 0.5 * np.sum(sol.fun**2), sol.nfev, sol.status > 0


def rms_of(W, mask, fit):
    return float(np.sqrt(np.sum(np.where(mask, fit - W, 0.0) ** 2) / mask.sum()))


# ----------------------------------------------------------------------------------------------
# Runs.
# ----------------------------------------------------------------------------------------------


def frac_at(costs, best):
    costs = np.asarray(costs, float)
    return float(np.mean(costs <= best * (1 + SAME) + 1e-300))


def bench_sfm(W, mask, rank, affine=False, label="", starts=NUM_STARTS, vmap=False, **kw):
    def fn(k, s):
        if affine:
            return affine_low_rank(W, mask, key=k, num_starts=s, vmap_starts=vmap, **kw)
        return low_rank(W, mask, rank, key=k, num_starts=s, vmap_starts=vmap, **kw)

    batch = min(BATCH, starts)
    cost, rms, iters, evals, codes, times, cpus = [], [], [], [], [], [], []
    for b in range(starts // batch):  # the first batch includes the compilation
        t0, c0 = time.perf_counter(), time.process_time()
        res = jax.block_until_ready(fn(b, batch))
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        cost += np.asarray(res.cost).tolist()
        rms += np.asarray(res.rms).tolist()
        iters += np.asarray(res.iterations).tolist()
        evals += np.asarray(res.evaluations).tolist()
        codes += np.asarray(res.result._value).tolist()
    if len(times) == 1:  # one batch: time a second call for the steady state
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(0, batch))
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    steady = float(np.mean(times[1:]))
    cpu_steady = float(np.mean(cpus[1:]))
    first, warm = times[0], steady  # compile = first batch - a steady batch
    total = steady * (len(cost) / batch)
    n = len(cost)
    name = "sfm_jax " + ("affine_low_rank" if affine else "low_rank")
    return {
        "method": name + (f" ({label})" if label else ""),
        "compile_s": first - warm,
        "per_start_s": total / n,
        "per_start_cpu_s": cpu_steady / batch,
        "starts": n,
        "vmapped": vmap,
        "options": {k: v for k, v in kw.items()},
        "best_rms": float(np.min(rms)),
        "best_cost": float(np.min(cost)),
        "costs": cost,
        "rms": rms,
        "iterations": iters,
        "median_iterations": float(np.median(iters)),
        "median_evaluations": float(np.median(evals)),
        "status_counts": {
            str(k): int(np.sum(np.asarray(codes) == v._value))
            for k, v in [
                ("successful", sj.RESULTS.successful),
                ("not_converged", sj.RESULTS.not_converged),
                ("stagnated", sj.RESULTS.stagnated),
            ]
        },
        "successful": int(np.sum(np.asarray(codes) == sj.RESULTS.successful._value)),
    }


def bench_baseline(name, fn, W, mask, rank, starts):
    D = mask.astype(float)
    rng = np.random.default_rng(42)
    costs, rmss, iters, times, cpus, conv = [], [], [], [], [], []
    for _ in range(starts):
        U0 = np.linalg.qr(rng.normal(size=(W.shape[0], rank)))[0]
        t0, c0 = time.perf_counter(), time.process_time()
        U, V, cost, it, ok = fn(W, D, U0)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        costs.append(float(cost))
        rmss.append(rms_of(W, mask, U @ V.T))
        iters.append(int(it))
        conv.append(bool(ok))
    return {
        "method": name,
        "per_start_s": float(np.mean(times)),
        "per_start_cpu_s": float(np.mean(cpus)),
        "starts": starts,
        "best_rms": float(min(rmss)),
        "best_cost": float(min(costs)),
        "costs": costs,
        "rms": rmss,
        "iterations": iters,
        "median_iterations": float(np.median(iters)),
        "successful": int(sum(conv)),
    }


def dino():
    from sfm_jax.data import dino_matrix

    return dino_matrix()


def summarize(pname, W, mask, rows):
    from sfm_jax.data import DINO_RANK4_RMS

    rank = {"dino": 4, "band80": 3, "hotel_band75": 4}[pname]
    best = min(r["best_cost"] for r in rows if "affine" not in r["method"])
    best_affine = min((r["best_cost"] for r in rows if "affine" in r["method"]), default=np.nan)
    for r in rows:
        if "affine" in r["method"]:
            r["reached"] = int(np.sum(np.asarray(r["costs"]) <= best_affine * (1 + SAME)))
        elif pname == "dino":
            r["reached"] = int(np.sum(np.abs(np.asarray(r["rms"]) - DINO_RANK4_RMS) <= 1e-4 * DINO_RANK4_RMS))
        else:
            r["reached"] = int(np.sum(np.asarray(r["costs"]) <= best * (1 + SAME)))
    return {
        "shape": list(W.shape),
        "missing": float(1 - mask.mean()),
        "rank": rank,
        "unique_column_patterns": int(len(np.unique(mask.T, axis=0))),
        "best_cost": best,
        "best_rms": min(r["best_rms"] for r in rows if "affine" not in r["method"]),
        "best_affine_rms": min((r["best_rms"] for r in rows if "affine" in r["method"]), default=None),
        "rows": rows,
    }


def main():
    wanted = os.environ.get("LOWRANK_PROBLEMS", "dino,band80,hotel_band75").split(",")
    makers = {"dino": dino, "band80": band, "hotel_band75": hotel_band}
    problems = {k: makers[k]() for k in wanted}
    out = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
            "loadavg_start": os.getloadavg(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "jax": jax.__version__,
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "device": str(jax.devices()[0]),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
            "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        },
        "num_starts": NUM_STARTS,
        "same_optimum_rtol": SAME,
        "problems": {},
    }

    for pname, (W, mask) in problems.items():
        rank = {"dino": 4, "band80": 3, "hotel_band75": 4}[pname]
        print(f"== {pname}: {W.shape}, {100 * (1 - mask.mean()):.1f}% missing, rank {rank}", flush=True)
        rows = []

        def add(row, rows=rows, pname=pname):
            rows.append(row)
            OUT.mkdir(exist_ok=True)  # progress, in case a long run is cut short
            (OUT / f"lowrank.progress{os.environ.get('LOWRANK_PART', '')}.json").write_text(
                json.dumps({pname: rows}, indent=1)
            )
            print(row["method"], f"{row['per_start_s']:.3f} s/start", os.getloadavg(), flush=True)

        add(bench_sfm(W, mask, rank, label="default: DRW2P + ridge continuation, loop of starts"))
        add(
            bench_sfm(
                W, mask, rank, label=f"vmapped batch of {VMAP_STARTS} starts", starts=VMAP_STARTS, vmap=True
            )
        )
        if pname in ("dino", "hotel_band75"):
            add(bench_sfm(W, mask, 4, affine=True, label="default", starts=ABLATION_STARTS))
        add(bench_baseline("numpy ALS", als, W, mask, rank, ALS_STARTS))
        add(bench_baseline("scipy least_squares (trf, lsmr)", scipy_lsq, W, mask, rank, SCIPY_STARTS))
        out["problems"][pname] = summarize(pname, W, mask, rows)
    out["machine"]["loadavg_end"] = os.getloadavg()
    OUT.mkdir(exist_ok=True)
    part = os.environ.get("LOWRANK_PART")  # several problems run as parallel processes, merged after
    if part:
        (OUT / f"lowrank.part{part}.json").write_text(json.dumps(out, indent=1))
        return
    write(out)
    (OUT / "lowrank.progress.json").unlink(missing_ok=True)


def merge_parts():
    """Merge ``lowrank.part*.json`` (from parallel runs with LOWRANK_PART) into lowrank.json / .md."""
    parts = [json.loads(p.read_text()) for p in sorted(OUT.glob("lowrank.part*.json"))]
    out = parts[0]
    out["machine"]["parts"] = [dict(p["machine"]) for p in parts]
    out["machine"]["loadavg_end"] = max((p["machine"]["loadavg_end"] for p in parts), key=lambda x: x[0])
    for p in parts[1:]:
        out["problems"].update(p["problems"])
    # runs cut short: their finished rows, from the progress files
    for f in sorted(OUT.glob("lowrank.progress*.json")):
        for pname, rows in json.loads(f.read_text()).items():
            if pname not in out["problems"]:
                makers = {"dino": dino, "band80": band, "hotel_band75": hotel_band}
                W, mask = makers[pname]()
                out["problems"][pname] = summarize(pname, W, mask, rows) | {"cut_short": True}
        f.unlink()
    write(out)
    for p in OUT.glob("lowrank.part*.json"):
        p.unlink()


def _compile(seconds) -> str:
    """The compile column: nan for the baselines, '-' for a negative (load-distorted) difference."""
    if seconds is None:
        return "nan"
    return f"{seconds:.1f}" if seconds >= 0 else "-"


def write(out):
    (OUT / "lowrank.json").write_text(json.dumps(out, indent=1))
    la, lb = out["machine"]["loadavg_start"], out["machine"]["loadavg_end"]
    lines = [
        "# low_rank: missing-data factorization (damped RW2 variable projection) vs baselines",
        "",
        f"Machine: {out['machine']['cpu_count']} CPUs shared with other jobs, load average (1, 5, 15 min) "
        f"{la[0]:.1f}, {la[1]:.1f}, {la[2]:.1f} at the start and {lb[0]:.1f}, {lb[1]:.1f}, {lb[2]:.1f} "
        f"at the end; jax {jax.__version__}, numpy {np.__version__}, scipy {scipy.__version__}; float64.",
        "",
        '"reached": starts that reach the optimum (dinosaur: RMS within 1e-4 of 1.084673; otherwise the '
        "best cost found by any method on that model, within 1e-6 relative). Time per start excludes "
        "compilation (reported separately: the first batch minus a steady one, '-' where a change of "
        "machine load between the two made the difference negative); sfm_jax starts run one after another "
        "(batches of 20 calls) "
        "unless noted. "
        '"status": successful / not_converged / stagnated counts.',
        "",
    ]
    for pname, p in out["problems"].items():
        lines += [
            f"## {pname}: {p['shape'][0]} x {p['shape'][1]}, {100 * p['missing']:.1f}% missing, rank "
            f"{p['rank']} ({p['unique_column_patterns']} distinct column patterns); best RMS "
            f"{p['best_rms']:.6f}" + (f", affine {p['best_affine_rms']:.6f}" if p["best_affine_rms"] else ""),
            "",
            "| method | reached / starts | time / start (s) | CPU / start (s) | compile (s) | median iters "
            "| best RMS | status |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in p["rows"]:
            st = r.get("status_counts")
            st = " / ".join(str(v) for v in st.values()) if st else f"{r['successful']} converged"
            lines.append(
                f"| {r['method']} | {r['reached']} / {r['starts']} | {r['per_start_s']:.3f} | "
                f"{r.get('per_start_cpu_s', float('nan')):.3f} | "
                f"{_compile(r.get('compile_s'))} | {r.get('median_iterations', float('nan')):.0f} | "
                f"{r.get('best_rms', float('nan')):.6f} | {st} |"
            )
        lines.append("")
    (OUT / "lowrank.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if sys.argv[1:] == ["--merge"]:
        merge_parts()
    elif sys.argv[1:] == ["--table"]:  # rewrite lowrank.md from lowrank.json
        write(json.loads((OUT / "lowrank.json").read_text()))
    else:
        main()
