"""XLA:CPU reductions for bundle adjustment on observation lists: scatter/segment-sum vs sorted vs padded.

Measures, at BAL Ladybug-49's sizes (49 cameras, 7,776 points, 31,843 observations; 91,243 same-point
observation pairs), the reductions one LM iteration of ``sj.bundle_adjust`` needs:

* camera sums: ``(N, 81)`` per-observation 9x9 blocks into 49 cameras;
* point sums: ``(N, 6)`` per-observation symmetric 3x3 blocks into 7,776 points;
* Schur pair blocks: ``(N + pairs, 81)`` 9x9 blocks into the 49 x 49 camera-pair blocks of the reduced
  camera system.

Each as ``jax.ops.segment_sum`` on unsorted indices, on sorted indices (``indices_are_sorted=True``, data
sorted on the host once), as a padded layout (segments padded to their longest, then a dense sum), and for
the pair blocks as a one-hot matrix product. Writes benchmarks/results/bundle_layouts.{json,md}.

    python benchmarks/bundle_layouts.py
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

BAL = Path(os.environ.get("SFM_JAX_BAL", "/work/shared/data/bal")) / "problem-49-7776-pre.txt"
OUT = Path(__file__).parent / "results"


def _time(fn, *args, repeat=20):
    """Median wall and process-CPU milliseconds (CPU time is the steadier figure on a loaded machine)."""
    jax.block_until_ready(fn(*args))
    ts, cs = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return float(np.median(ts)) * 1e3, float(np.median(cs)) * 1e3


def _padded(idx, n_seg):
    """(n_seg, m) gather indices into the sorted data (N = padding), m the longest segment."""
    order = np.argsort(idx, kind="stable")
    counts = np.bincount(idx, minlength=n_seg)
    m = int(counts.max())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(len(idx)) - np.repeat(starts, counts)
    table = np.full((n_seg, m), len(idx), dtype=np.int64)
    table[idx[order], pos] = np.arange(len(idx))
    return order, table, m


def main():
    with open(BAL) as f:
        C, P, N = map(int, f.readline().split())
        obs = np.loadtxt(f, max_rows=N)
    cam = obs[:, 0].astype(np.int64)
    pt = obs[:, 1].astype(np.int64)
    # pairs of observations of one point (i < j), oriented by camera, plus the diagonal
    order = np.argsort(pt, kind="stable")
    cam_s, pt_s = cam[order], pt[order]
    counts = np.bincount(pt_s, minlength=P)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pi, pj = [np.arange(N)], [np.arange(N)]
    for n in np.unique(counts):
        if n < 2:
            continue
        sel = starts[counts == n]
        a, b = np.triu_indices(n, 1)
        pi.append((sel[:, None] + a[None]).ravel())
        pj.append((sel[:, None] + b[None]).ravel())
    pi, pj = np.concatenate(pi), np.concatenate(pj)
    ci, cj = cam_s[pi], cam_s[pj]
    block = np.minimum(ci, cj) * C + np.maximum(ci, cj)
    n_pairs = len(block)
    rng = np.random.default_rng(0)
    results = {}

    def record(name, fn, *args):
        results[name] = _time(jax.jit(fn), *args)
        print(f"{name:60s} {results[name][0]:8.3f} ms wall {results[name][1]:8.3f} ms CPU", flush=True)

    # camera sums (N, 81) -> C
    x81 = jnp.asarray(rng.standard_normal((N, 81)))
    camj = jnp.asarray(cam)
    record("camera (N,81)->49: segment_sum unsorted", lambda x: jax.ops.segment_sum(x, camj, C), x81)
    oc = np.argsort(cam, kind="stable")
    camsj = jnp.asarray(cam[oc])
    x81s = x81[oc]
    record(
        "camera (N,81)->49: segment_sum sorted",
        lambda x: jax.ops.segment_sum(x, camsj, C, indices_are_sorted=True),
        x81s,
    )
    _, tab, m = _padded(cam, C)
    tabj = jnp.asarray(tab)
    record(
        f"camera (N,81)->49: padded ({C}x{m})",
        lambda x: jnp.sum(jnp.concatenate([x, jnp.zeros((1, 81))])[tabj], axis=1),
        x81s,
    )
    onehot = jnp.asarray(np.eye(C)[cam].T)
    record("camera (N,81)->49: one-hot matmul", lambda x: onehot @ x, x81)
    # point sums (N, 6) -> P
    x6 = jnp.asarray(rng.standard_normal((N, 6)))
    ptj = jnp.asarray(pt)
    record("point (N,6)->7776: segment_sum unsorted", lambda x: jax.ops.segment_sum(x, ptj, P), x6)
    ptsj = jnp.asarray(pt_s)
    x6s = x6[order]
    record(
        "point (N,6)->7776: segment_sum sorted",
        lambda x: jax.ops.segment_sum(x, ptsj, P, indices_are_sorted=True),
        x6s,
    )
    _, tabp, mp = _padded(pt, P)
    tabpj = jnp.asarray(tabp)
    record(
        f"point (N,6)->7776: padded ({P}x{mp})",
        lambda x: jnp.sum(jnp.concatenate([x, jnp.zeros((1, 6))])[tabpj], axis=1),
        x6s,
    )
    # Schur pair blocks (N + pairs, 81) -> C*C
    xp = jnp.asarray(rng.standard_normal((n_pairs, 81)))
    bj = jnp.asarray(block)
    record(
        f"pairs ({n_pairs},81)->{C}x{C}: segment_sum unsorted",
        lambda x: jax.ops.segment_sum(x, bj, C * C),
        xp,
    )
    ob = np.argsort(block, kind="stable")
    bsj = jnp.asarray(block[ob])
    xps = xp[ob]
    record(
        f"pairs ({n_pairs},81)->{C}x{C}: segment_sum sorted",
        lambda x: jax.ops.segment_sum(x, bsj, C * C, indices_are_sorted=True),
        xps,
    )
    used, inv = np.unique(block, return_inverse=True)
    _, tabb, mb = _padded(inv, len(used))
    tabbj = jnp.asarray(tabb)
    record(
        f"pairs: padded ({len(used)} blocks x {mb})",
        lambda x: jnp.sum(jnp.concatenate([x, jnp.zeros((1, 81))])[tabbj], axis=1),
        xps,
    )
    # forming the pair blocks themselves: gather Y_i, W_j (dc x 3) and multiply
    Y = jnp.asarray(rng.standard_normal((N, 9, 3)))
    pij, pjj = jnp.asarray(pi[ob]), jnp.asarray(pj[ob])
    record(
        "pair blocks: gather + (9x3)(3x9) products (einsum)",
        lambda Y: jnp.einsum("nak,nbk->nab", Y[pij], Y[pjj]).reshape(-1, 81),
        Y,
    )
    record(
        "pair blocks formed + segment_sum unsorted",
        lambda Y: jax.ops.segment_sum(jnp.einsum("nak,nbk->nab", Y[pij], Y[pjj]).reshape(-1, 81), bsj, C * C),
        Y,
    )
    # what the engine does: batched matrix products over the padded tables of sj.bundle.analyze
    import warnings

    import sfm_jax as sj
    from sfm_jax.bundle import _linear as ln
    from sfm_jax.bundle import analyze

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = sj.io.load_bal(BAL)
    lay = analyze(prob)
    Jc = jnp.asarray(rng.standard_normal((N, 2, 9)))
    record(
        "camera (N,2,9) Gram -> 49x9x9: batched product over cam_tab", lambda J: ln.camera_gram(J, J, lay), Jc
    )
    Yk = ln.pad_rows(jnp.swapaxes(Y, 1, 2))

    def pair_products(Yk):
        parts = []
        for ti, tj, _ in lay.pair_tabs:
            b, m = ti.shape
            parts.append(jnp.einsum("bja,bjc->bac", Yk[ti].reshape(b, 3 * m, 9), Yk[tj].reshape(b, 3 * m, 9)))
        return jnp.concatenate(parts)

    record("pair blocks: batched products over per-block pair tables (engine)", pair_products, Yk)
    S = jnp.asarray(rng.standard_normal((441, 441)))
    S = S @ S.T + 441 * jnp.eye(441)
    record(
        "dense Cholesky + solve 441",
        lambda S: jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(S), True), jnp.ones(441)),
        S,
    )
    out = {
        "sizes": {
            "cameras": C,
            "points": P,
            "observations": N,
            "pair_blocks": n_pairs,
            "used_camera_pair_blocks": int(len(used)),
            "longest_track": int(mp),
            "most_observations_per_camera": int(m),
            "longest_pair_list": int(mb),
        },
        "ms": results,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "jax": jax.__version__,
            "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else "",
            "loadavg": os.getloadavg(),
        },
    }
    OUT.mkdir(exist_ok=True)
    (OUT / "bundle_layouts.json").write_text(json.dumps(out, indent=2))
    lines = [
        "# XLA:CPU reductions at Ladybug-49's sizes (benchmarks/bundle_layouts.py)",
        "",
        f"load average {os.getloadavg()}, {os.cpu_count()} CPUs, jax {jax.__version__}; median of 20.",
        "",
        "| reduction | wall ms | CPU ms |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {v[0]:.3f} | {v[1]:.3f} |" for k, v in results.items()]
    lines += [
        "",
        "Conclusion used by sj.bundle: segment sums into cameras and points are cheap and sorting does not"
        " help; padded and one-hot layouts are slower. The explicit Schur complement's cost is forming"
        " the ~91k same-point pair products: as element-wise products plus a scatter it is bound by"
        " memory traffic; as batched matrix products over per-block pair tables (and per-camera Gram"
        " products for the camera sums) it is several times cheaper.",
    ]
    (OUT / "bundle_layouts.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
