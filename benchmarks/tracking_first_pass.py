"""Same-run A/B of two changes to track (issue 13): the LK cascade's first pass, and the donated scan carry.

``sfm_jax.lucas_kanade`` gives every feature of a batch ``FIRST_PASS_SMALL`` steps (windows of at most
``SMALL_WINDOW`` px) or ``FIRST_PASS`` steps together before the features still iterating are compacted. This
script times ``track`` on the hotel sequence (555 points, 50 steps, no checks and with the forward-backward
check) with the small-window first pass at 3 (the previous default) and at 5, and with the chunk scans'
carry copied (the previous ``_scan_jit``, without ``donate_argnums``) or donated, interleaved, by CPU time
(``time.process_time``, all threads) and wall time, and records the agreement with the reference tracks.

The module constant is read when a program is traced, so each variant runs with its own ``chunk`` option
(16, 15, 14: all give the same four chunks of 13 frames here) to get its own compilation.

Results: benchmarks/results/tracking_first_pass.json and .md, with ``os.getloadavg()`` before and after.

Usage::

    python benchmarks/tracking_first_pass.py [--rounds 4]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE))
VARIANTS = {
    "first pass 3, carry copied (before)": (3, 16, False),
    "first pass 5, carry copied": (5, 15, False),
    "first pass 5, carry donated (now)": (5, 14, True),
}
SETTINGS = [(5, 2, None), (7, 2, None), (7, 2, 1.0), (15, 3, None)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    args = parser.parse_args(argv)
    import jax
    from tracking import _agreement, _hotel

    from sfm_jax import tracking
    from sfm_jax.lucas_kanade import _kernels as _lk
    from sfm_jax.tracking import _scan, _track

    frames, kp, r, idx, good = _hotel()
    default = _lk.FIRST_PASS_SMALL
    donated = _track._scan_jit

    @functools.partial(jax.jit, static_argnums=(0, 1, 2))
    def copied(opts, target, redetect, carry, frames):
        return jax.lax.scan(functools.partial(_scan._step, opts, target, redetect), carry, frames)

    load_before = [round(x, 2) for x in os.getloadavg()]
    rows = []
    for win, lev, fb in SETTINGS:
        checks = "none" if fb is None else f"fb {fb:g} px"

        def run(fp, chunk, donate, win=win, lev=lev, fb=fb):
            _lk.FIRST_PASS_SMALL = fp
            _track._scan_jit = donated if donate else copied
            return tracking.track(
                frames, kp, window=win, levels=lev, fb_threshold=fb, max_dissimilarity=None, chunk=chunk
            )

        try:
            outs = {k: run(*v) for k, v in VARIANTS.items()}  # compile
            times = {k: ([], []) for k in VARIANTS}
            for _ in range(args.rounds):
                for k, v in VARIANTS.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    run(*v)
                    times[k][0].append(time.perf_counter() - t0)
                    times[k][1].append(time.process_time() - c0)
        finally:
            _lk.FIRST_PASS_SMALL = default
            _track._scan_jit = donated
        for k in VARIANTS:
            rows.append(
                {
                    "window": win,
                    "levels": lev,
                    "checks": checks,
                    "variant": k,
                    "cpu_ms": 1e3 * min(times[k][1]),
                    "cpu_median_ms": 1e3 * float(np.median(times[k][1])),
                    "wall_ms": 1e3 * min(times[k][0]),
                    **_agreement(outs[k].pixels, outs[k].mask, r, idx, good),
                }
            )
        print(rows[-len(VARIANTS) :], flush=True)
    meta = {
        "load_before": load_before,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "rounds": args.rounds,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tracking_first_pass.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# LK first pass and donated scan carry A/B (benchmarks/tracking_first_pass.py)",
        "",
        f"Hotel, 555 points, 50 steps; {args.rounds} interleaved rounds, best and median CPU time; load "
        f"{meta['load_before']} before, {meta['load_after']} after (shared 2-core machine).",
        "",
        "| window | levels | checks | variant | CPU best (ms) | CPU median (ms) | wall best (ms) | "
        "median (px) | 95% (px) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for x in rows:
        lines.append(
            f"| {x['window']} | {x['levels']} | {x['checks']} | {x['variant']} | {x['cpu_ms']:.0f} | "
            f"{x['cpu_median_ms']:.0f} | {x['wall_ms']:.0f} | {x['median_px']:.4f} | {x['p95_px']:.4f} |"
        )
    (RESULTS / "tracking_first_pass.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
