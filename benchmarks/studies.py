"""Benchmark: the paper's two Monte Carlo studies with sfm_jax against numpy/scipy in a loop.

* Fig. 5 (Poelman & Kanade 1997, section 6.3): 6 depths x 3 objects x 100 trials, 5 methods each
  (orthographic, scaled-orthographic and paraperspective factorization, paraperspective + perspective
  refinement, perspective refinement from the truth), 60 frames x 60 points, 2 px noise.
* Fig. 6 (section 6.4): paraperspective at 6 depths x 5 noise levels (0-4 px) x 100 trials (one object).

sfm_jax runs each study as one compiled, vmapped program (``sfm_jax.studies.fig5`` / ``fig6``); the compile
time and the steady-state time (the best of the runs after compilation, every chunk synchronised) are
reported apart. The baseline is the same study written as a user would with numpy and scipy: the three
factorizations (registration, SVD, metric constraints solved by least squares, motion recovery by eqs.
35-39 and the closest orthonormal pair; without the eq. 33 non-linear fit or the mirror, so it does less
work than sfm_jax) and ``scipy.optimize.least_squares`` on the 6F + 3P parameters of eq. (43) with the
Jacobian's sparsity pattern, in a Python loop over trials. The baseline runs on a subset of the trials and
its time is extrapolated per trial (the subset spans the depths).

Usage: ``python benchmarks/studies.py [--trials N] [--baseline-trials N] [--repeats N]``.
Writes ``benchmarks/results/studies.json`` and ``studies.md``.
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

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.sparse import lil_matrix  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import sfm_jax as sj  # noqa: E402

sj.runtime.limit_blas_threads()  # opt-in since refine stopped doing it (SFM_JAX_BLAS_THREADS)

RESULTS = Path(__file__).resolve().parent / "results"
DEPTHS = (3.0, 5.0, 10.0, 20.0, 30.0, 60.0)
NOISES = (0.0, 1.0, 2.0, 3.0, 4.0)


# ------------------------------------------------------------------------------------------------------
# The numpy / scipy baseline, written as a user would
# ------------------------------------------------------------------------------------------------------


def _coef(a, b):
    """Coefficients of a^T Q b in the six unique entries of a symmetric Q, for rows of a and b."""
    return np.stack(
        [
            a[:, 0] * b[:, 0],
            a[:, 0] * b[:, 1] + a[:, 1] * b[:, 0],
            a[:, 0] * b[:, 2] + a[:, 2] * b[:, 0],
            a[:, 1] * b[:, 1],
            a[:, 1] * b[:, 2] + a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 2],
        ],
        axis=1,
    )


def _orthonormal_pair(i, j):
    """Closest orthonormal pair (rows) to i, j via the SVD of [i; j]."""
    U, _, Vt = np.linalg.svd(np.stack([i, j]), full_matrices=False)
    return U @ Vt


def np_factorize(tracks, model, mirror=False):
    """Orthographic / scaled-orthographic / paraperspective factorization (Poelman & Kanade 1997).

    ``mirror=True`` gives the mirror-conjugate solution (A -> AJ, J = diag(1, 1, -1)).
    """
    F = tracks.shape[0]
    W = np.concatenate([tracks[..., 0], tracks[..., 1]], axis=0)
    T = W.mean(axis=1)
    U, s, Vt = np.linalg.svd(W - T[:, None], full_matrices=False)
    Mh = U[:, :3] * np.sqrt(s[:3])
    Sh = np.sqrt(s[:3])[:, None] * Vt[:3]
    m, n, x, y = Mh[:F], Mh[F:], T[:F], T[F:]
    mm, nn, mn = _coef(m, m), _coef(n, n), _coef(m, n)
    if model == "orthographic":
        A = np.concatenate([mm, nn, mn])
        b = np.concatenate([np.ones(F), np.ones(F), np.zeros(F)])
    elif model == "scaled_orthographic":
        A = np.concatenate([mm - nn, mn, mm[:1]])
        b = np.concatenate([np.zeros(2 * F), [1.0]])
    else:
        a1, b1 = mm / (1 + x[:, None] ** 2), nn / (1 + y[:, None] ** 2)
        A = np.concatenate([a1 - b1, mn - 0.5 * (x * y)[:, None] * (a1 + b1), mm[:1]])
        b = np.concatenate([np.zeros(2 * F), [1.0]])
    q = np.linalg.lstsq(A, b, rcond=None)[0]
    Q = np.array([[q[0], q[1], q[2]], [q[1], q[3], q[4]], [q[2], q[4], q[5]]])
    lam, L = np.linalg.eigh(Q)
    Amat = L * np.sqrt(np.clip(lam, 1e-12, None))
    if mirror:
        Amat = Amat * np.array([1.0, 1.0, -1.0])[None, :]
    M = Mh @ Amat
    S = np.linalg.solve(Amat, Sh).T  # (P, 3)
    m, n = M[:F], M[F:]
    R = np.empty((F, 3, 3))
    z = np.ones(F)
    for f in range(F):
        if model == "orthographic":
            i, j = _orthonormal_pair(m[f], n[f])
        elif model == "scaled_orthographic":
            z[f] = 2.0 / (np.linalg.norm(m[f]) + np.linalg.norm(n[f]))
            i, j = _orthonormal_pair(z[f] * m[f], z[f] * n[f])
        else:
            mt = np.sqrt(1 + x[f] ** 2) * m[f] / np.linalg.norm(m[f])
            nt = np.sqrt(1 + y[f] ** 2) * n[f] / np.linalg.norm(n[f])
            G = np.stack([np.cross(mt, nt), mt, nt])
            k = np.linalg.solve(G, np.array([1.0, -x[f], -y[f]]))
            i, j = _orthonormal_pair(np.cross(nt, k), np.cross(k, mt))
            z[f] = np.sqrt(0.5 * ((1 + x[f] ** 2) / (m[f] @ m[f]) + (1 + y[f] ** 2) / (n[f] @ n[f])))
        R[f] = np.stack([i, j, np.cross(i, j)])
    if model == "orthographic":
        t = -(x[:, None] * R[:, 0] + y[:, None] * R[:, 1] + R[:, 2])
    else:
        t = -z[:, None] * (x[:, None] * R[:, 0] + y[:, None] * R[:, 1] + R[:, 2])
    R1 = R[0]
    return R @ R1.T, t @ R1.T, S @ R1.T


def _sparsity(F, P):
    J = lil_matrix((2 * F * P, 6 * F + 3 * P), dtype=int)
    for f in range(F):
        rows = 2 * (f * P + np.arange(P))
        for r in (rows, rows + 1):
            J[r[:, None], np.arange(6 * f, 6 * f + 6)[None, :]] = 1
            J[r[:, None], (6 * F + 3 * np.arange(P))[:, None] + np.arange(3)[None, :]] = 1
    return J


_SPARSITY = {}


def np_refine(tracks, R0, t0, S0):
    """Perspective refinement of eq. (43) with scipy.optimize.least_squares (sparse finite differences)."""
    F, P, _ = tracks.shape
    if (F, P) not in _SPARSITY:
        _SPARSITY[(F, P)] = _sparsity(F, P)

    def unpack(p):
        w = p[: 6 * F].reshape(F, 6)
        R = Rotation.from_rotvec(w[:, :3]).as_matrix() @ R0
        return R, t0 + w[:, 3:], p[6 * F :].reshape(P, 3)

    def residuals(p):
        R, t, S = unpack(p)
        Xc = np.einsum("fij,fpj->fpi", R, S[None] - t[:, None])
        return (Xc[..., :2] / Xc[..., 2:3] - tracks).reshape(-1)

    p0 = np.concatenate([np.zeros(6 * F), S0.reshape(-1)])
    sol = least_squares(residuals, p0, jac_sparsity=_SPARSITY[(F, P)], method="trf", x_scale="jac", ftol=1e-6)
    cost = sol.cost
    R, t, S = unpack(sol.x)
    c = S.mean(axis=0)
    S, t = S - c, t - c
    R1 = R[0]
    R, t, S = R @ R1.T, t @ R1.T, S @ R1.T
    z1 = -t[0] @ R[0, 2]
    return (R, t / z1, S / z1), cost


def np_errors(R, t, S, scene):
    """The four errors of section 6.2 (no mirror handling)."""
    Rt, tt, St = (np.asarray(a) for a in (scene.rotations, scene.positions, scene.points))
    E = np.einsum("fji,fjk->fik", Rt, R)
    ang = np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1, 1))

    def best(a, b):
        return np.sqrt(np.mean((a - (np.sum(a * b) / np.sum(b * b)) * b) ** 2))

    off_t = np.einsum("fij,fj->fi", Rt, tt)
    off = np.einsum("fij,fj->fi", R, t)
    return (
        np.sqrt(np.mean(ang**2)),
        best(St, S),
        best(off_t[:, :2], off[:, :2]),
        best(off_t[:, 2], off[:, 2]),
    )


def _better(a, b):
    return a if a[0] <= b[0] else b


def np_trial(scene, methods):
    """Every method on one scene; the better of the mirror pair is scored (as sfm_jax.evaluation does)."""
    tracks = np.asarray(scene.tracks)
    out = {}
    for model in ("orthographic", "scaled_orthographic", "paraperspective"):
        if model in methods:
            pair = [np_factorize(tracks, model, mirror) for mirror in (False, True)]
            err = _better(*(np_errors(*sol, scene) for sol in pair))
            if model == "orthographic":
                err = (*err[:3], float("nan"))  # no depth under orthography
            out[model] = err
            if model == "paraperspective" and "paraperspective+refine" in methods:
                # Refine both members of the pair, keep the lower cost (as sfm_jax.refine(try_mirror=True)).
                (a, ca), (b, cb) = (np_refine(tracks, *sol) for sol in pair)
                out["paraperspective+refine"] = np_errors(*(a if ca <= cb else b), scene)
    if "truth+refine" in methods:
        R, t, S = (np.asarray(a) for a in (scene.rotations, scene.positions, scene.points))
        out["truth+refine"] = np_errors(*np_refine(tracks, R, t, S)[0], scene)
    return out


def baseline(study: str, trials_per_cell: int, seed: int = 0):
    """Time the numpy/scipy loop on a subset; return seconds per trial and the subset's mean errors."""
    gen = jax.jit(sj.synthetic.poelman_kanade_scene, static_argnames=("object",))
    if study == "fig5":
        methods = sj.studies.METHODS
        cells = [(o, d, 2.0) for o in ("cube", "cloud", "sphere") for d in DEPTHS]
    else:
        methods = ("paraperspective",)
        cells = [("cube", d, s) for d in DEPTHS for s in NOISES]
    rng = np.random.default_rng(seed)
    cells = [cells[i] for i in rng.permutation(len(cells))]
    scenes = []
    for i, (o, d, s) in enumerate(cells[: max(1, min(len(cells), trials_per_cell))]):
        scenes.append(jax.device_get(gen(jax.random.key(10_000 + i), d, s, object=o)))
    np_trial(scenes[0], methods)  # warm-up (imports, sparsity pattern)
    t0 = time.perf_counter()
    errs = [np_trial(sc, methods) for sc in scenes]
    elapsed = time.perf_counter() - t0
    mean = {m: [float(np.mean([e[m][k] for e in errs])) for k in range(4)] for m in methods}
    return elapsed / len(scenes), len(scenes), mean


# ------------------------------------------------------------------------------------------------------


def _load():
    try:
        return os.getloadavg()
    except OSError:  # pragma: no cover
        return (float("nan"),) * 3


def time_study(fn, repeats, **kw):
    first = fn(progress=False, **kw)
    runs = [first.meta["run_s"]]
    for _ in range(repeats - 1):
        runs.append(fn(progress=False, **kw).meta["run_s"])
    return first, {
        "compile_s": first.meta["compile_s"],
        "compile_cpu_s": first.meta["compile_cpu_s"],
        "steady_s": min(runs),
        "runs_s": runs,
        "chunk_size": first.meta["chunk_size"],
        "num_chunks": first.meta["num_chunks"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--baseline-trials", type=int, default=6, help="numpy/scipy trials per study")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each sfm_jax study (>= 1)")
    ap.add_argument("--out", default=str(RESULTS / "studies"), help="output path without suffix")
    args = ap.parse_args(argv)
    load_before = _load()
    report = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "jax": jax.__version__,
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "devices": [str(d) for d in jax.devices()],
            "uptime_before": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
        },
        "studies": {},
    }
    n5 = 3 * len(DEPTHS) * args.trials
    n6 = len(DEPTHS) * len(NOISES) * args.trials
    for name, fn, kw, n in (
        ("fig5", sj.studies.fig5, {"trials": args.trials}, n5),
        ("fig6", sj.studies.fig6, {"trials": args.trials, "objects": ("cube",)}, n6),
    ):
        print(f"== {name}: sfm_jax, {n} trials", flush=True)
        table, t = time_study(fn, max(1, args.repeats), **kw)
        summary = sj.studies.summarize(
            table, ("method", "depth") if name == "fig5" else ("noise_px", "depth")
        )
        failed = int(np.sum(table["result"] != "successful"))
        print(f"   compile {t['compile_s']:.1f} s, steady {t['steady_s']:.1f} s, failed {failed}", flush=True)
        print(f"== {name}: numpy/scipy on {args.baseline_trials} trials", flush=True)
        per_trial, count, np_mean = baseline(name, args.baseline_trials)
        est = per_trial * n
        report["studies"][name] = {
            "trials": n,
            "sfm_jax": {**t, "throughput_trials_per_s": n / t["steady_s"], "failed": failed},
            "numpy_scipy": {
                "measured_trials": count,
                "per_trial_s": per_trial,
                "estimated_total_s": est,
                "throughput_trials_per_s": 1.0 / per_trial,
                "mean_errors_subset": np_mean,
            },
            "speedup": est / t["steady_s"],
            "summary": summary.rows(),
        }
        print(
            f"   numpy/scipy {per_trial:.3f} s per trial -> {est:.0f} s; speedup {est / t['steady_s']:.1f}x",
            flush=True,
        )
    report["machine"]["load_before"] = load_before
    report["machine"]["load_after"] = _load()
    report["machine"]["uptime_after"] = subprocess.run(
        ["uptime"], capture_output=True, text=True
    ).stdout.strip()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=1, default=float))
    lines = [
        "# Monte Carlo studies: sfm_jax against numpy/scipy in a loop",
        "",
        f"{report['machine']['cpu_count']} CPU cores, jax {jax.__version__}, numpy {np.__version__}, scipy "
        f"{scipy.__version__}; load average before {load_before[0]:.1f}, "
        f"after {report['machine']['load_after'][0]:.1f} (the machine was shared: timings are noisy).",
        "",
        "| study | trials | sfm_jax compile (s) | sfm_jax steady (s) | sfm_jax trials/s "
        "| numpy/scipy s/trial | numpy/scipy total (est., s) | speedup |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in report["studies"].items():
        j, b = r["sfm_jax"], r["numpy_scipy"]
        lines.append(
            f"| {name} | {r['trials']} | {j['compile_s']:.1f} (CPU {j['compile_cpu_s']:.1f}) | "
            f"{j['steady_s']:.1f} | {j['throughput_trials_per_s']:.1f} | "
            f"{b['per_trial_s']:.3f} (n={b['measured_trials']}) | "
            f"{b['estimated_total_s']:.0f} | {r['speedup']:.1f}x |"
        )
    lines += [
        "",
        "Fig. 5 has five methods per trial (two of them perspective refinements of 6F + 3P = 540 "
        "parameters); Fig. 6 one (paraperspective). Steady state: best of the runs after compilation.",
    ]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
