"""Benchmark sfm_jax.factorization.low_rank / affine_low_rank on hard missing-data problems.

Problems (synthetic, generated here with a fixed seed):

* ``turntable``: a 72 x 319 measurement matrix (36 frames, 319 points on a bumpy ellipsoid seen from a
  camera circling it at 20 degrees elevation, perspective, 720 x 576 pixels, 1 px noise), each point seen
  while it faces the camera: about 23% observed (77% missing), the size and pattern of the Oxford
  dinosaur sequence. Rank-4 ``low_rank`` (the usual benchmark) and ``affine_low_rank``.
* ``band80``: a 60 x 200 rank-3 matrix with 0.01 noise, 80% missing in a band (features entering and
  leaving, a flyover).
* ``hotel_band75``: the real CMU hotel tracks (``sfm_jax/data/hotel_tracks.csv``, 102 x 491) with 75% of
  the entries removed in a band; rank 4 and affine. (Its complete-data affine fit leaves 2.31 px RMS.)

For each: compile time, time per random start (steady state: the total of 20 starts, divided by 20),
iterations, the RMS over the observed entries (pixels for the turntable) and the fraction of the 20
random starts that reach the best optimum found (cost within 1e-6 relative of the best). Vmapping the
20 starts (through the private core) is timed against the Python loop. Baselines a user would write,
from the same starts, in the same run: alternating least squares in NumPy (batched normal equations,
stopping at a relative decrease of 1e-10 or 2,000 sweeps) and ``scipy.optimize.least_squares`` (trf,
sparse Jacobian, lsmr) on the joint (U, V) objective. Writes ``benchmarks/results/lowrank.json`` and
``lowrank.md``.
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

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.optimize  # noqa: E402
import scipy.sparse  # noqa: E402

from sfm_jax.factorization import low_rank  # noqa: E402
from sfm_jax.lowrank import affine_low_rank  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
NUM_STARTS = int(os.environ.get("LOWRANK_STARTS", 20))
SCIPY_STARTS = int(os.environ.get("LOWRANK_SCIPY_STARTS", 3))
ALS_STARTS = int(os.environ.get("LOWRANK_ALS_STARTS", 5))
SAME = 1e-6  # relative cost tolerance for "reached the best optimum"


# ----------------------------------------------------------------------------------------------
# Problems.
# ----------------------------------------------------------------------------------------------


def turntable(seed=0, F=36, P=319, observed=0.23, noise_px=1.0, focal=2000.0, distance=8.0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(P, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    axes = np.array([1.0, 0.7, 1.3])
    pts = d * axes * (1 + 0.1 * rng.normal(size=(P, 1)))
    nrm = d / axes
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    elev = np.deg2rad(20.0)
    W = np.zeros((2 * F, P))
    score = np.zeros((F, P))
    for f, t in enumerate(2 * np.pi * np.arange(F) / F):
        c = np.array([np.cos(t) * np.cos(elev), np.sin(t) * np.cos(elev), np.sin(elev)])
        k = -c
        i = np.cross(k, [0.0, 0.0, 1.0])
        i /= np.linalg.norm(i)
        j = np.cross(k, i)
        X = pts - distance * c
        x, y, z = X @ i, X @ j, X @ k
        W[f] = focal * x / z + 360.0
        W[F + f] = focal * y / z + 288.0
        score[f] = nrm @ c
    vis = score > np.quantile(score, 1 - observed)
    for p in range(P):  # every point in at least two frames
        if vis[:, p].sum() < 2:
            vis[np.argsort(-score[:, p])[:2], p] = True
    W = W + noise_px * rng.normal(size=W.shape)
    return W, np.concatenate([vis, vis], axis=0)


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
        jac=jac,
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


def bench_sfm(name, W, mask, rank, affine=False):
    fn = (
        (lambda k, s: affine_low_rank(W, mask, key=k, num_starts=s))
        if affine
        else (lambda k, s: low_rank(W, mask, rank, key=k, num_starts=s))
    )
    key = jax.random.key(42)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(jax.random.key(0), 1))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(fn(jax.random.key(0), 1))
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = jax.block_until_ready(fn(key, NUM_STARTS))
    total = time.perf_counter() - t0
    cost = np.asarray(res.cost)
    codes = np.asarray(res.result._value)
    return {
        "method": "sfm_jax " + ("affine_low_rank" if affine else "low_rank") + " (RW2P, loop)",
        "compile_s": first - one,
        "per_start_s": total / NUM_STARTS,
        "starts": NUM_STARTS,
        "best_rms": float(np.min(np.asarray(res.rms))),
        "best_cost": float(cost.min()),
        "costs": cost.tolist(),
        "rms": np.asarray(res.rms).tolist(),
        "iterations": np.asarray(res.iterations).tolist(),
        "median_iterations": float(np.median(np.asarray(res.iterations))),
        "successful": int(np.sum(codes == 0)),
    }


def bench_vmap(W, mask, rank):
    """The same starts vmapped through the private core (for the loop-versus-vmap decision)."""
    from sfm_jax import lowrank as lr

    Wj = jnp.asarray(W)
    _, D, Wc, _ = lr._prepare("bench", Wj, jnp.asarray(mask), None, 1, 1)
    Dg, group = lr._groups(D)
    prob = lr._Problem(Wc=Wc, D=D, C=jnp.zeros((W.shape[1], 0), Wj.dtype), Dg=Dg, group=group)
    keys = jax.random.split(jax.random.key(42), NUM_STARTS)
    U0 = jax.vmap(lambda k: jax.random.normal(k, (W.shape[0], rank), Wj.dtype))(keys)
    f = jax.jit(jax.vmap(lambda u: lr._solve(prob, u, 1000, 1e-10)))
    t0 = time.perf_counter()
    jax.block_until_ready(f(U0))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(U0))
    total = time.perf_counter() - t0
    return {
        "method": "sfm_jax core, vmapped starts",
        "compile_s": first - total,
        "per_start_s": total / NUM_STARTS,
        "starts": NUM_STARTS,
        "best_cost": float(np.min(out[3])),
    }


def bench_baseline(name, fn, W, mask, rank, starts):
    D = mask.astype(float)
    rng = np.random.default_rng(42)
    costs, rmss, iters, times, conv = [], [], [], [], []
    for _ in range(starts):
        U0 = np.linalg.qr(rng.normal(size=(W.shape[0], rank)))[0]
        t0 = time.perf_counter()
        U, V, cost, it, ok = fn(W, D, U0)
        times.append(time.perf_counter() - t0)
        costs.append(float(cost))
        rmss.append(rms_of(W, mask, U @ V.T))
        iters.append(int(it))
        conv.append(bool(ok))
    return {
        "method": name,
        "per_start_s": float(np.mean(times)),
        "starts": starts,
        "best_rms": float(min(rmss)),
        "best_cost": float(min(costs)),
        "costs": costs,
        "rms": rmss,
        "iterations": iters,
        "median_iterations": float(np.median(iters)),
        "successful": int(sum(conv)),
    }


def main():
    problems = {"turntable": turntable(), "band80": band()}
    hotel = hotel_band()
    if hotel is not None and os.environ.get("LOWRANK_HOTEL", "1") == "1":
        problems["hotel_band75"] = hotel
    out = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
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
        rank = {"turntable": 4, "band80": 3, "hotel_band75": 4}[pname]
        print(f"== {pname}: {W.shape}, {100 * (1 - mask.mean()):.1f}% missing, rank {rank}", flush=True)
        rows = [bench_sfm(pname, W, mask, rank)]
        print(rows[-1]["method"], rows[-1]["per_start_s"], flush=True)
        if pname in ("turntable", "hotel_band75"):
            rows.append(bench_sfm(pname, W, mask, 4, affine=True))
            print(rows[-1]["method"], rows[-1]["per_start_s"], flush=True)
        if pname != "hotel_band75":
            rows.append(bench_vmap(W, mask, rank))
            print(rows[-1]["method"], rows[-1]["per_start_s"], flush=True)
        rows.append(bench_baseline("numpy ALS", als, W, mask, rank, ALS_STARTS))
        print(rows[-1]["method"], rows[-1]["per_start_s"], flush=True)
        rows.append(bench_baseline("scipy least_squares (trf, lsmr)", scipy_lsq, W, mask, rank, SCIPY_STARTS))
        print(rows[-1]["method"], rows[-1]["per_start_s"], flush=True)
        # "reached the best optimum": against the best cost found by any method with this model
        best = min(r["best_cost"] for r in rows if r["method"] != "sfm_jax affine_low_rank (RW2P, loop)")
        for r in rows:
            ref = r["best_cost"] if "affine" in r["method"] else best
            if "costs" in r:
                r["frac_at_best"] = frac_at(r["costs"], ref)
        out["problems"][pname] = {
            "shape": list(W.shape),
            "missing": float(1 - mask.mean()),
            "rank": rank,
            "unique_column_patterns": int(len(np.unique(mask.T, axis=0))),
            "best_cost": best,
            "rows": rows,
        }
    OUT.mkdir(exist_ok=True)
    (OUT / "lowrank.json").write_text(json.dumps(out, indent=1))
    lines = [
        "# low_rank: missing-data factorization (damped Wiberg / RW2P) vs baselines",
        "",
        f"Machine: {out['machine']['cpu_count']} CPUs, load `{out['machine']['uptime']}`; jax "
        f"{jax.__version__}, numpy {np.__version__}, scipy {scipy.__version__}; float64.",
        "",
        '"at best": fraction of random starts whose cost is within 1e-6 relative of the best cost found '
        "by any method on that model. Time per start excludes compilation.",
        "",
    ]
    for pname, p in out["problems"].items():
        lines += [
            f"## {pname}: {p['shape'][0]} x {p['shape'][1]}, {100 * p['missing']:.1f}% missing, rank "
            f"{p['rank']} ({p['unique_column_patterns']} distinct column patterns)",
            "",
            "| method | starts | time / start (s) | compile (s) | median iters | best RMS | at best "
            "| converged |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in p["rows"]:
            lines.append(
                f"| {r['method']} | {r['starts']} | {r['per_start_s']:.3f} | "
                f"{r.get('compile_s', float('nan')):.1f} | {r.get('median_iterations', float('nan')):.0f} | "
                f"{r.get('best_rms', float('nan')):.4f} | {r.get('frac_at_best', float('nan')):.2f} | "
                f"{r.get('successful', '-')} |"
            )
        lines.append("")
    (OUT / "lowrank.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
