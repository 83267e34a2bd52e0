"""Does a second Python thread buy ``track`` the second core? The hotel points in two halves, two threads.

XLA:CPU runs the loops of one compiled program one after another, but programs called from two Python
threads run at the same time. This measures the simplest use of that: ``sj.tracking.track`` on the two
halves of the 555 hotel keypoints, each half in its own thread (each call builds its own pyramids), against
one call on all of them, against the two halves one after the other, and against OpenCV
(``calcOpticalFlowPyrLK``, 2 threads) in the same run. No checks (as the hotel rows of ``tracking.py``).
Without redetection the halves are independent, so the tracks are the same as one call's.

Usage::

    python benchmarks/experiments/tracking_two_threads.py [--repeats 3]

Writes ``benchmarks/experiments/results/tracking_two_threads.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
SETTINGS = [(7, 2), (15, 3)]


def _best(fn, repeats):
    fn()
    wall, cpu = np.inf, np.inf
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
    return wall, cpu


def main(argv=None):
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE.parent))  # benchmarks/tracking.py
    import cv2
    import tracking as bench

    from sfm_jax import tracking

    load0 = bench.load_now()
    frames, kp, _, _, _ = bench._hotel()
    halves = [kp[: len(kp) // 2], kp[len(kp) // 2 :]]
    pool = ThreadPoolExecutor(2)
    rows = []
    for win, lev in SETTINGS:
        kw = dict(window=win, levels=lev, fb_threshold=None, max_dissimilarity=None)

        def one(kw=kw):
            return tracking.track(frames, kp, **kw)

        def two_threads(kw=kw):
            futures = [pool.submit(tracking.track, frames, p, **kw) for p in halves]
            return [f.result() for f in futures]

        def two_serial(kw=kw):
            return [tracking.track(frames, p, **kw) for p in halves]

        def opencv(win=win, lev=lev):
            return bench._opencv_track(cv2, frames, kp, win, lev)

        full = np.asarray(one().pixels)
        split = np.concatenate([np.asarray(r.pixels) for r in two_threads()], axis=1)
        same = bool(
            np.array_equal(np.isnan(full), np.isnan(split)) and np.allclose(full, split, equal_nan=True)
        )
        row: dict = {"window": win, "levels": lev, "halves_match_one_call": same}
        for name, fn in (
            ("opencv", opencv),
            ("one call", one),
            ("two threads", two_threads),
            ("two serial", two_serial),
        ):
            wall, cpu = _best(fn, args.repeats)
            row[name] = {"wall_ms": 1e3 * wall, "cpu_ms": 1e3 * cpu}
        rows.append(row)
        print(json.dumps(row), flush=True)
    meta = bench.run_meta(load0, repeats=args.repeats)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tracking_two_threads.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# `track` on two halves of the hotel points in two threads "
        "(benchmarks/experiments/tracking_two_threads.py)",
        "",
        f"{meta['cpus']} CPUs, load {load0[0]:.2f} before and {meta['load_after'][0]:.2f} after, jax "
        f"{meta['jax']}, OpenCV {meta['opencv']} (2 threads). 555 points, 51 frames, no checks; best of "
        f"{args.repeats}, wall ms (CPU ms).",
        "",
        "| window / levels | OpenCV | one call | two threads | two halves in turn | two threads / OpenCV | "
        "tracks equal |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:

        def cell(k, r=r):
            return f"{r[k]['wall_ms']:.0f} ({r[k]['cpu_ms']:.0f})"

        ratio = r["two threads"]["wall_ms"] / r["opencv"]["wall_ms"]
        lines.append(
            f"| {r['window']} / {r['levels']} | {cell('opencv')} | {cell('one call')} | "
            f"{cell('two threads')} | {cell('two serial')} | {ratio:.2f}x | {r['halves_match_one_call']} |"
        )
    (RESULTS / "tracking_two_threads.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
