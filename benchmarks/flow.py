"""Benchmark sfm_jax.flow (Kanatani 1987): recovery, fitting, covariance and segmentation.

Baselines in the same run: a NumPy reference of Theorem 2 (``np.roots`` of the cubic, one patch at a time) for
``recover``, ``np.linalg.lstsq`` for ``fit``, and a 10,000-trial vmapped Monte Carlo run for ``covariance``.
Compile and steady-state times are measured apart (block_until_ready, warm-up, best of repeats).
Writes ``benchmarks/results/flow.json`` and ``flow.md``.
"""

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

fl = sj.flow
OUT = Path(__file__).resolve().parent / "results"
REPEATS = 5


def _block(x):
    return jax.block_until_ready(x)


def time_jax(fn, *args):
    t0 = time.perf_counter()
    _block(fn(*args))
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        _block(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def time_py(fn, *args, repeats=3):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best


def numpy_recover(x, f):
    """Reference Theorem 2 in NumPy (np.roots), one patch."""
    u0, v0, A, B, C, D, E, F = x
    U0, T, R, S, K = u0 + 1j * v0, A + D, C - B, (A - D) + 1j * (B + C), E + 1j * F
    L = f * K - U0 / f
    co = [1, T, (T**2 - abs(S) ** 2 - abs(L) ** 2) / 4, (np.real(L**2 * np.conj(S)) - T * abs(L) ** 2) / 8]
    c = np.sort(np.roots(co).real)[1]
    sq = np.sqrt(L**2 - 4 * c * S)
    sq = -sq if np.real(sq * np.conj(L)) < 0 else sq
    out = []
    for P, Wp in ((2 * S / (L + sq), 0.5j * (L + sq)), ((L + sq) / (2 * c), 2j * c * S / (L + sq))):
        W = Wp + 1j * U0 / f
        out.append([P.real, P.imag, W.real, W.imag, (R + np.real(P * np.conj(Wp))) / 2])
    return np.array(out), c


def random_scenes(n, rng):
    p, q = rng.uniform(-1, 1, (2, n))
    r, f = rng.uniform(0, 3, n), 2.0
    a, b, c = rng.uniform(-1, 1, (3, n))
    w = rng.uniform(-1, 1, (n, 3))
    truth = np.column_stack([p, q, w, a / (f + r), b / (f + r), c / (f + r)])
    fps = jax.vmap(lambda *s: fl.flow_parameters(*s, f))(p, q, r, a, b, c, w)
    return fps, truth, f


def main():
    rng = np.random.default_rng(0)
    rows = []

    # recover: batched Theorem 2
    B = 10_000
    fps, truth, f = random_scenes(B, rng)
    rec = jax.jit(jax.vmap(lambda fp: fl.recover(fp, f, throw=False).as_array()))
    comp, steady = time_jax(rec, fps)
    vals = np.asarray(rec(fps))
    err = np.max(np.min(np.max(np.abs(vals - truth[:, None]), axis=2), axis=1))
    x = np.asarray(fps.as_array())
    n_ref = 1000
    ref = time_py(lambda: [numpy_recover(x[i], f) for i in range(n_ref)], repeats=1) * B / n_ref
    rows.append(
        dict(
            task=f"recover, {B} patches (vmap)",
            compile_s=comp,
            steady_s=steady,
            baseline="NumPy np.roots loop (scaled from 1000)",
            baseline_s=ref,
            accuracy=f"max error vs truth {err:.1e}",
        )
    )

    # fit: least squares, N points
    N = 200
    fp = jax.tree.map(lambda v: v[0], fps)
    xy = rng.uniform(-1, 1, (N, 2))
    uv = np.asarray(fl.flow_field(fp, xy)) + 1e-3 * rng.normal(size=(N, 2))
    fit = jax.jit(lambda a, b: fl.fit(a, b, throw=False).params.as_array())
    comp, steady = time_jax(fit, xy, uv)
    Ju, Jv = (np.asarray(m) for m in fl._fit.design_rows(jnp.asarray(xy)))
    J = np.concatenate([Ju, Jv])
    rhs = np.concatenate([uv[:, 0], uv[:, 1]])
    ref = time_py(lambda: np.linalg.lstsq(J, rhs, rcond=None), repeats=20)
    diff = np.max(np.abs(np.asarray(fit(xy, uv)) - np.linalg.lstsq(J, rhs, rcond=None)[0]))
    rows.append(
        dict(
            task=f"fit, {N} points",
            compile_s=comp,
            steady_s=steady,
            baseline="np.linalg.lstsq",
            baseline_s=ref,
            accuracy=f"max diff vs lstsq {diff:.1e}",
        )
    )

    # covariance vs Monte Carlo
    N = 50
    xy = jnp.asarray(rng.uniform(-1, 1, (N, 2)))
    uv = fl.flow_field(fp, xy)
    sigma = 1e-4
    cov = jax.jit(lambda a, b: fl.covariance(a, b, sigma, f).covariance)
    comp, steady = time_jax(cov, xy, uv)

    def mc(keys):
        def trial(k):
            noisy = uv + sigma * jax.random.normal(k, uv.shape)
            return fl.recover(fl.fit(xy, noisy, throw=False).params, f, throw=False).as_array()

        return jax.vmap(trial)(keys)

    mcj = jax.jit(mc)
    keys = jax.random.split(jax.random.PRNGKey(0), 10_000)
    mc_comp, mc_steady = time_jax(mcj, keys)
    C = np.asarray(cov(xy, uv))
    vals = np.asarray(mcj(keys))
    ratio = [np.sqrt(np.diag(np.cov(vals[:, s].T))) / np.sqrt(np.diag(C[s])) for s in range(2)]
    rows.append(
        dict(
            task=f"covariance (autodiff), {N} points",
            compile_s=comp,
            steady_s=steady,
            baseline="Monte Carlo, 10,000 vmapped trials",
            baseline_s=mc_steady,
            accuracy=f"MC/autodiff std ratio in [{np.min(ratio):.3f}, {np.max(ratio):.3f}]",
        )
    )

    # segmentation of a dense field with two planes
    g = np.linspace(-1, 1, 32)
    grid = np.stack(np.meshgrid(g, g), -1)
    fp2 = jax.tree.map(lambda v: v[1], fps)
    left = grid[..., 0] + 0.3 * grid[..., 1] < 0.1
    duv = np.where(left[..., None], fl.flow_field(fp, grid), fl.flow_field(fp2, grid))
    seg = jax.jit(lambda a, b: fl.segment(a, b, 1e-6, max_regions=3).labels)
    comp, steady = time_jax(seg, grid, duv)
    labels = np.asarray(seg(grid, duv))
    purity = max(np.mean((labels == 0) == left), np.mean((labels == 0) == ~left))
    rows.append(
        dict(
            task="segment, 32x32 grid, 2 planes",
            compile_s=comp,
            steady_s=steady,
            baseline="-",
            baseline_s=None,
            accuracy=f"label agreement {purity:.3f}",
        )
    )

    meta = dict(
        cpu_count=os.cpu_count(),
        uptime=subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
        loadavg=os.getloadavg(),
        jax=jax.__version__,
        numpy=np.__version__,
        python=platform.python_version(),
        backend=jax.default_backend(),
        repeats=REPEATS,
    )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "flow.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2, default=float))
    lines = [
        "# sfm_jax.flow benchmark",
        "",
        f"{meta['cpu_count']} CPUs, load average {meta['loadavg']}, jax {meta['jax']}, "
        f"numpy {meta['numpy']}, "
        f"backend {meta['backend']}. Steady state is the best of {REPEATS} after one warm-up (compile) call.",
        "",
        "| task | compile (s) | steady (ms) | baseline | baseline (ms) | accuracy |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        b = "-" if r["baseline_s"] is None else f"{1e3 * r['baseline_s']:.2f}"
        lines.append(
            f"| {r['task']} | {r['compile_s']:.2f} | {1e3 * r['steady_s']:.2f} | {r['baseline']} | {b} | "
            f"{r['accuracy']} |"
        )
    (OUT / "flow.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
