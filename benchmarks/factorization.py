"""Benchmark: jitted + vmapped ``sj.factorize`` on 1,000 scenes of 60 x 60 vs a plain numpy loop.

The numpy baseline implements the same method the way a user would write it with numpy: registration,
``np.linalg.svd``, the metric constraints stacked with numpy and solved with ``np.linalg.lstsq``, Q's
eigendecomposition with ``np.linalg.eigh``, the motion recovery vectorized over frames with numpy
(batched solves and SVDs, a hand-written Gauss-Newton with the analytic Jacobian), the mirror solution
and the perspective tie-break, one scene at a time in a Python loop (the natural way to process a list
of sequences). Both run in the same process on the same scenes; compile time and steady state are timed
apart (``block_until_ready``, warm-up, best of repeats). The numpy loop is timed on a subset of the
scenes and reported per scene.

Run: ``python benchmarks/factorization.py [--batch 1000] [--numpy-scenes 100] [--repeats 3]``.
Writes ``benchmarks/results/factorization.json`` and ``factorization.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import sfm_jax as sj  # noqa: E402
from sfm_jax import synthetic as syn  # noqa: E402

RESULTS_DIR = Path(__file__).resolve().parent / "results"


# ----------------------------------------------------------------------------------------------------
# Plain numpy implementation of the same method.
# ----------------------------------------------------------------------------------------------------


def _rows(a, b):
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


def _orthonormal_pair(a, b):
    X = np.stack([a, b], axis=2)  # (F, 3, 2)
    U, _, Vt = np.linalg.svd(X, full_matrices=False)
    P = U @ Vt
    return P[:, :, 0], P[:, :, 1]


def _exp(w):
    th = np.linalg.norm(w, axis=1)
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K = K - np.transpose(K, (0, 2, 1))
    safe = np.where(th > 1e-8, th, 1.0)
    a = np.where(th > 1e-8, np.sin(safe) / safe, 1.0)
    b = np.where(th > 1e-8, (1 - np.cos(safe)) / safe**2, 0.5)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def numpy_factorize(tracks, model="paraperspective", gn_steps=8):
    F, P, _ = tracks.shape
    W = np.concatenate([tracks[..., 0], tracks[..., 1]], axis=0)
    T = W.mean(axis=1)
    Ws = W - T[:, None]
    U, s, Vt = np.linalg.svd(Ws, full_matrices=False)
    Mh = U[:, :3] * np.sqrt(s[:3])
    Sh = np.sqrt(s[:3])[:, None] * Vt[:3]
    m, n = Mh[:F], Mh[F:]
    x, y = T[:F], T[F:]
    if model == "orthographic":
        C = np.concatenate([_rows(m, m), _rows(n, n), _rows(m, n)])
        b = np.concatenate([np.ones(2 * F), np.zeros(F)])
    else:
        if model == "paraperspective":
            rmm, rnn = _rows(m, m) / (1 + x * x)[:, None], _rows(n, n) / (1 + y * y)[:, None]
            second = _rows(m, n) - 0.5 * (x * y)[:, None] * (rmm + rnn)
        else:
            rmm, rnn = _rows(m, m), _rows(n, n)
            second = _rows(m, n)
        C = np.concatenate([rmm - rnn, second, _rows(m[:1], m[:1])])
        b = np.concatenate([np.zeros(2 * F), np.ones(1)])
    q = np.linalg.lstsq(C, b, rcond=None)[0]
    Q = np.array([[q[0], q[1], q[2]], [q[1], q[3], q[4]], [q[2], q[4], q[5]]])
    lam, L = np.linalg.eigh(Q)
    lam = np.maximum(lam, 1e-10 * np.abs(lam).max())
    A = L * np.sqrt(lam)
    sols = []
    for AA in (A, A @ np.diag([1.0, 1.0, -1.0])):
        M = Mh @ AA
        S = np.linalg.solve(AA, Sh)
        mm, nn = M[:F], M[F:]
        if model == "orthographic":
            i, j = _orthonormal_pair(mm, nn)
            z = np.ones(F)
        elif model == "scaled_orthographic":
            i, j = _orthonormal_pair(
                mm / np.linalg.norm(mm, axis=1, keepdims=True), nn / np.linalg.norm(nn, axis=1, keepdims=True)
            )
            z = 1 / np.sqrt(0.5 * (np.sum(mm**2, 1) + np.sum(nn**2, 1)))
        else:
            z = 1 / np.sqrt(0.5 * (np.sum(mm**2, 1) / (1 + x * x) + np.sum(nn**2, 1) / (1 + y * y)))
            mt = np.sqrt(1 + x * x)[:, None] * mm / np.linalg.norm(mm, axis=1, keepdims=True)
            nt = np.sqrt(1 + y * y)[:, None] * nn / np.linalg.norm(nn, axis=1, keepdims=True)
            G = np.stack([np.cross(mt, nt), mt, nt], axis=1)
            H = np.stack([np.ones(F), -x, -y], axis=1)
            k = np.linalg.solve(G, H[:, :, None])[:, :, 0]
            i, j = _orthonormal_pair(np.cross(nt, k), np.cross(k, mt))
            R = np.stack([i, j, np.cross(i, j)], axis=1)
            zz = z.copy()
            for _ in range(gn_steps):  # Gauss-Newton fit of i, j, z to eq. (33), all frames at once
                i, j, k = R[:, 0], R[:, 1], R[:, 2]
                r = np.concatenate(
                    [i - zz[:, None] * mm - x[:, None] * k, j - zz[:, None] * nn - y[:, None] * k], 1
                )
                J1 = np.stack([-x[:, None] * j, k + x[:, None] * i, -j, -mm], axis=2)
                J2 = np.stack([-k - y[:, None] * j, y[:, None] * i, i, -nn], axis=2)
                Jm = np.concatenate([J1, J2], axis=1)  # (F, 6, 4)
                JtJ = np.einsum("fki,fkj->fij", Jm, Jm) + 1e-12 * np.eye(4)
                d = np.linalg.solve(JtJ, -np.einsum("fki,fk->fi", Jm, r)[:, :, None])[:, :, 0]
                R = _exp(d[:, :3]) @ R
                zz = zz + d[:, 3]
            i, j = R[:, 0], R[:, 1]
        R = np.stack([i, j, np.cross(i, j)], axis=1)
        R1 = R[0]
        R = R @ R1.T
        S = R1 @ S
        if model != "orthographic":
            S, z = S / z[0], z / z[0]
        t = -np.einsum("fij,fi->fj", R, np.stack([x * z, y * z, z], 1))
        pts = S.T
        Xc = np.einsum("fij,fpj->fpi", R, pts[None] - t[:, None])
        pred = Xc[..., :2] / Xc[..., 2:]
        rms = np.sqrt(np.mean(np.sum((pred - tracks) ** 2, -1)))
        sols.append((R, t, pts, z, rms))
    a, bb = sols
    return (a, bb) if not bb[-1] < a[-1] else (bb, a)


# ----------------------------------------------------------------------------------------------------


def _best_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--numpy-scenes", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--models", default="paraperspective,orthographic")
    args = ap.parse_args()

    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    depths = jnp.tile(jnp.array([3.0, 5.0, 10.0, 20.0, 30.0, 60.0]), args.batch // 6 + 1)[: args.batch]
    scenes = jax.jit(jax.vmap(lambda k, d: syn.poelman_kanade_scene(k, d)))(keys, depths)
    tracks = scenes.tracks.block_until_ready()
    tracks_np = np.asarray(tracks)

    load_before = os.getloadavg()
    rows = []
    for model in args.models.split(","):
        f = jax.jit(jax.vmap(lambda t, model=model: sj.factorize(t, model, throw=False)))
        t0 = time.perf_counter()
        compiled = f.lower(tracks).compile()
        compile_s = time.perf_counter() - t0
        out = compiled(tracks)
        jax.block_until_ready(out)  # warm-up
        jax_s = _best_time(lambda compiled=compiled: jax.block_until_ready(compiled(tracks)), args.repeats)

        nsub = min(args.numpy_scenes, args.batch)
        numpy_factorize(tracks_np[0], model)  # warm-up
        np_s = _best_time(
            lambda model=model, nsub=nsub: [numpy_factorize(tracks_np[b], model) for b in range(nsub)],
            max(1, args.repeats - 1),
        )
        np_per_scene = np_s / nsub
        # agreement of the two implementations (points, best member of the pair, first 20 scenes)
        diffs = []
        for b in range(min(20, nsub)):
            best, other = numpy_factorize(tracks_np[b], model)
            pj = np.asarray(out.points[b])
            pm = np.asarray(out.mirror.points[b])
            diffs.append(min(np.max(np.abs(best[2] - pj)), np.max(np.abs(best[2] - pm))))
        jax_per_scene = jax_s / args.batch
        rows.append(
            {
                "model": model,
                "batch": args.batch,
                "frames": int(tracks.shape[1]),
                "points": int(tracks.shape[2]),
                "jax_compile_s": compile_s,
                "jax_batch_s": jax_s,
                "jax_scenes_per_s": args.batch / jax_s,
                "numpy_scenes_timed": nsub,
                "numpy_loop_s": np_s,
                "numpy_scenes_per_s": 1.0 / np_per_scene,
                "speedup": np_per_scene / jax_per_scene,
                "max_abs_points_diff_vs_numpy": float(np.max(diffs)),
            }
        )
        print(json.dumps(rows[-1]))
    info = {
        "benchmark": "factorization",
        "cpu_count": os.cpu_count(),
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "device": str(jax.devices()[0]),
        "dtype": "float64",
        "results": rows,
    }
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / "factorization.json").write_text(json.dumps(info, indent=2) + "\n")
    lines = [
        "# factorize: jit + vmap over a batch vs a numpy loop",
        "",
        f"{args.batch} Poelman-Kanade scenes (section 6.1, 60 frames x 60 points, 2 px noise), float64, "
        f"{os.cpu_count()} CPUs, load average {load_before[0]:.1f} before / "
        f"{info['loadavg_after'][0]:.1f} after; "
        f"jax {jax.__version__}, numpy {np.__version__}.",
        "",
        "| model | JAX compile (s) | JAX batch (s) | JAX scenes/s | numpy scenes/s | speed-up "
        "| max abs diff of points |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['jax_compile_s']:.1f} | {r['jax_batch_s']:.3f} "
            f"| {r['jax_scenes_per_s']:.0f} | "
            f"{r['numpy_scenes_per_s']:.0f} | {r['speedup']:.1f}x | {r['max_abs_points_diff_vs_numpy']:.1e} |"
        )
    lines.append("")
    lines.append(
        f"numpy timed on {rows[0]['numpy_scenes_timed']} scenes (per-scene rate); best of repeats; the "
        "machine was shared with other jobs, so absolute numbers are noisy."
    )
    (RESULTS_DIR / "factorization.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
