"""Where the time of sfm_jax.tracking.track goes, per phase, beside OpenCV's calcOpticalFlowPyrLK (issue 13).

The hotel sequence (51 frames, the 555 course keypoints, no checks: the work of OpenCV's call) at window 7 /
2 levels and window 15 / 3 levels. For each setting, CPU time (``time.process_time``, all threads) and
wall time, best of ``--repeats`` interleaved runs:

* ``track``: the whole call, and OpenCV on the same frames in the same run;
* phases of ``track``: frame 0 (``_init_jit``), the compiled scans over chunks of frames
  (``_scan_jit``), the assembly of the columns on the host (``_assemble``), the rest (Python);
* inside a scan step: the pyramid and Scharr derivative atlas of one frame (in a compiled scan over 13
  frames), ``lk_batch`` for one frame pair (7 pairs), and ``lk_batch`` capped at 1 iteration per level
  (the per-level template, its gradient matrix and one Gauss-Newton step);
* the Gauss-Newton iterations: per level, the mean number each feature needs, the fraction of features
  needing more than 3, more than 5, or all 30; and the cost of one batched step for 576 / 144 / 32
  features (a ``fori_loop`` of vmapped ``_lk_step``).

Results: benchmarks/results/tracking_profile.json and .md, with ``os.getloadavg()`` before and after.

Usage::

    python benchmarks/tracking_profile.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
SETTINGS = [(7, 2), (15, 3)]
sys.path.insert(0, str(HERE))


def _best(fns, repeats):
    """Interleaved runs of each callable; best CPU and wall seconds for each."""
    import jax

    for f in fns.values():
        jax.block_until_ready(f())
    best = {k: [np.inf, np.inf] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(f())
            best[k][0] = min(best[k][0], time.process_time() - c0)
            best[k][1] = min(best[k][1], time.perf_counter() - t0)
    return {k: {"cpu_ms": 1e3 * v[0], "wall_ms": 1e3 * v[1]} for k, v in best.items()}


def _phases(frames, kp, kw, repeats):
    """CPU/wall of the pieces of one ``track`` call (best run), by wrapping the module's functions."""
    import jax

    from sfm_jax import tracking
    from sfm_jax.tracking import _track

    acc: dict[str, list[float]] = {}
    saved = {}

    def wrap(name):
        f = getattr(_track, name)
        saved[name] = f

        def g(*a, **k):
            t0, c0 = time.perf_counter(), time.process_time()
            out = jax.block_until_ready(f(*a, **k))
            e = acc.setdefault(name, [0.0, 0.0, 0])
            e[0] += time.process_time() - c0
            e[1] += time.perf_counter() - t0
            e[2] += 1
            return out

        setattr(_track, name, g)

    for name in ("_init_jit", "_scan_jit", "_assemble"):
        wrap(name)
    try:
        tracking.track(frames, kp, **kw)
        best = None
        for _ in range(repeats):
            acc.clear()
            c0 = time.process_time()
            tracking.track(frames, kp, **kw)
            total = time.process_time() - c0
            if best is None or total < best[0]:
                best = (total, {k: list(v) for k, v in acc.items()})
    finally:
        for name, f in saved.items():
            setattr(_track, name, f)
    assert best is not None
    total, parts = best
    out = {k: {"cpu_ms": 1e3 * v[0], "wall_ms": 1e3 * v[1], "calls": int(v[2])} for k, v in parts.items()}
    out["total"] = {"cpu_ms": 1e3 * total}
    out["python_rest"] = {"cpu_ms": 1e3 * (total - sum(v[0] for v in parts.values()))}
    return out


def _inside(frames, kp, win, lev, repeats):
    """Pyramid per frame, lk_batch per pair (full and 1 iteration), iteration statistics, step costs."""
    import jax
    import jax.numpy as jnp

    from sfm_jax.lucas_kanade import _kernels as _lk
    from sfm_jax.tracking import _result, _scan

    m = _lk.margin_for(win, _result.TrackOptions(window=win, levels=lev).awin)  # the margin track uses
    fj = jnp.asarray(frames)
    cap = -(-len(kp) // 32) * 32  # the slot count track uses
    pts = jnp.asarray(np.concatenate([kp, np.full((cap - len(kp), 2), 5.0)]), jnp.float32)
    act = jnp.arange(cap) < len(kp)

    @jax.jit
    def pyr_scan(fr):
        # as in the tracker's scan: each frame written into the free half of a carried two-frame atlas
        a = _lk.level_images(_scan._float_image(fr[0]), lev, m, frames=2)
        a = _lk.Levels(atlas=a.atlas, geometry=a.geometry, base=jnp.int32(0))
        half = a.atlas.shape[-1] // 2

        def body(c, im):
            n = _lk.write_levels(c, _scan._float_image(im), m, half - c.base)
            return n, jnp.sum(jax.lax.dynamic_slice(n.atlas, (0, 0, n.base), (3, 8, 8)))

        return jax.lax.scan(body, a, fr)[1]

    li = jax.jit(lambda im: _lk.level_images(_scan._float_image(im), lev, m))
    pairs = [(li(fj[i]), li(fj[i + 1])) for i in range(0, 49, 7)]
    kw = dict(window=win, epsilon=0.01, margin=m)
    lk = jax.jit(lambda a, b, p: _lk.lk_batch(a, b, p, active=act, iterations=30, **kw))
    lk1 = jax.jit(lambda a, b, p: _lk.lk_batch(a, b, p, active=act, iterations=1, **kw))

    def all_pairs(f):
        return [f(a, b, pts) for a, b in pairs]

    t = _best(
        {
            "pyramid_13_frames": lambda: pyr_scan(fj[1:14]),
            "lk_batch_7_pairs": lambda: all_pairs(lk),
            "lk_batch_1_iteration_7_pairs": lambda: all_pairs(lk1),
        },
        repeats,
    )
    inside: dict[str, Any] = {
        "pyramid_per_frame": {k: v / 13 for k, v in t["pyramid_13_frames"].items()},
        "lk_batch_per_pair": {k: v / 7 for k, v in t["lk_batch_7_pairs"].items()},
        "lk_batch_1_iteration_per_pair": {k: v / 7 for k, v in t["lk_batch_1_iteration_7_pairs"].items()},
    }
    # iteration statistics over all 50 steps, per level (coarsest first)
    lkl = jax.jit(lambda a, b, p: _lk.lk_iterations_per_level(a, b, p, active=act, iterations=30, **kw))
    frames_l = [li(fj[i]) for i in range(len(frames))]
    p = pts
    counts = []
    for i in range(len(frames) - 1):
        q, _, used = lkl(frames_l[i], frames_l[i + 1], p)
        counts.append(np.asarray(used)[:, : len(kp)])
        p = jnp.where(act[:, None], q, pts)
    u = np.stack(counts)  # (steps, levels, P)
    inside["iterations"] = {
        "per_level_mean": [float(x) for x in u.mean(axis=(0, 2))],
        "per_level_more_than_3": [float(x) for x in (u > 3).mean(axis=(0, 2))],
        "per_level_more_than_5": [float(x) for x in (u > 5).mean(axis=(0, 2))],
        "per_level_all_30": [float(x) for x in (u >= 30).mean(axis=(0, 2))],
        "point_steps_per_frame": float(u.sum(axis=(1, 2)).mean()),
        "point_steps_per_frame_if_one_batch_ran_to_the_slowest": float(u.max(axis=2).sum(axis=1).mean())
        * len(kp),
    }
    # one batched Gauss-Newton step, by batch size
    a0, b0 = pairs[0]
    h, w = frames.shape[1:]
    step_cost = {}
    for n in (cap, cap // 4, 32):
        pn = pts[:n]

        @functools.partial(jax.jit, static_argnums=1)
        def run(pn, count):
            tpl = jax.vmap(lambda c: _lk.window_patch(a0.atlas, m, c, win))(pn)
            A, B, C, det, _ = jax.vmap(_lk._structure)(tpl)
            inputs = (pn, tpl[:, 0], tpl[:, 1], tpl[:, 2], A, B, C, 1.0 / det)
            k = pn.shape[0]
            st = (jnp.zeros((k,), jnp.int32), jnp.zeros((k, 2)), jnp.zeros((k, 2)), jnp.zeros((k,), bool))
            step = jax.vmap(
                functools.partial(
                    _lk._lk_step,
                    img_j=b0.atlas,
                    size=(float(h), float(w)),
                    offset=jnp.zeros(2),
                    window=win,
                    epsilon=0.0,
                    margin=m,
                )
            )
            return jax.lax.fori_loop(0, count, lambda i, s: step(s, inputs), st)[1]

        tt = _best(
            {"1": lambda pn=pn, run=run: run(pn, 1), "41": lambda pn=pn, run=run: run(pn, 41)}, repeats
        )
        step_cost[str(n)] = {
            "cpu_us_per_step": 1e3 * (tt["41"]["cpu_ms"] - tt["1"]["cpu_ms"]) / 40,
            "cpu_us_per_feature_step": 1e3 * (tt["41"]["cpu_ms"] - tt["1"]["cpu_ms"]) / 40 / n,
        }
    inside["one_step_by_batch"] = step_cost
    return inside


def main(argv=None):
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    import cv2
    from tracking import _hotel, _opencv_track, load_now, run_meta

    from sfm_jax import tracking

    load_before = load_now()
    frames, kp, *_ = _hotel()
    rows = []
    for win, lev in SETTINGS:
        kw = dict(window=win, levels=lev, fb_threshold=None, max_dissimilarity=None)
        whole = _best(
            {
                "opencv": lambda win=win, lev=lev: _opencv_track(cv2, frames, kp, win, lev)[0],
                "sfm_jax": lambda kw=kw: tracking.track(frames, kp, **kw).pixels,
            },
            args.repeats,
        )
        row = {
            "window": win,
            "levels": lev,
            "whole": whole,
            "ratio_wall": whole["sfm_jax"]["wall_ms"] / whole["opencv"]["wall_ms"],
            "ratio_cpu": whole["sfm_jax"]["cpu_ms"] / whole["opencv"]["cpu_ms"],
            "phases": _phases(frames, kp, kw, args.repeats),
            "inside_a_step": _inside(frames, kp, win, lev, args.repeats),
        }
        rows.append(row)
        print(json.dumps(row, indent=1), flush=True)
    meta = run_meta(load_before)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tracking_profile.json").write_text(json.dumps({"meta": meta, "settings": rows}, indent=2))
    (RESULTS / "tracking_profile.md").write_text(_markdown(meta, rows))
    print(_markdown(meta, rows))
    return 0


def _markdown(meta, rows):
    lines = [
        "# Tracking profile (benchmarks/tracking_profile.py)",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, load average {meta['load_before']} before and "
        f"{meta['load_after']} after (shared machine: absolute times are inflated; compare within a row). "
        f"jax {meta['jax']}, OpenCV {meta['opencv']} ({meta['opencv_threads']} threads). Hotel, 555 points, "
        "50 steps, no checks. CPU ms (wall ms).",
        "",
        "| window / levels | OpenCV | sfm_jax | ratio wall (CPU) | init | scans | assemble | Python rest | "
        "pyramid / frame | lk_batch / pair | lk_batch 1 it. / pair |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        w, ph, ins = r["whole"], r["phases"], r["inside_a_step"]

        def c(d):
            return f"{d['cpu_ms']:.1f}" + (f" ({d['wall_ms']:.1f})" if "wall_ms" in d else "")

        lines.append(
            f"| {r['window']} / {r['levels']} | {c(w['opencv'])} | {c(w['sfm_jax'])} | "
            f"{r['ratio_wall']:.2f}x ({r['ratio_cpu']:.2f}x) | {c(ph['_init_jit'])} | {c(ph['_scan_jit'])} | "
            f"{c(ph['_assemble'])} | {ph['python_rest']['cpu_ms']:.1f} | "
            f"{ins['pyramid_per_frame']['cpu_ms']:.2f} | {ins['lk_batch_per_pair']['cpu_ms']:.2f} | "
            f"{ins['lk_batch_1_iteration_per_pair']['cpu_ms']:.2f} |"
        )
    lines += [
        "",
        "Gauss-Newton iterations per level (coarsest first): mean per feature; fraction needing > 3, > 5, "
        "all 30; feature-steps per frame needed, and what one batch running to its slowest feature would "
        "execute. One batched step: CPU microseconds (per feature).",
        "",
        "| window / levels | mean | > 3 | > 5 | 30 | needed | one batch | step 576 | step 144 | step 32 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        it = r["inside_a_step"]["iterations"]
        sc = r["inside_a_step"]["one_step_by_batch"]

        def fmt(xs, p=2):
            return " / ".join(f"{x:.{p}f}" for x in xs)

        steps = [f"{v['cpu_us_per_step']:.0f} ({v['cpu_us_per_feature_step']:.2f})" for v in sc.values()]
        lines.append(
            f"| {r['window']} / {r['levels']} | {fmt(it['per_level_mean'], 1)} | "
            f"{fmt(it['per_level_more_than_3'])} | {fmt(it['per_level_more_than_5'])} | "
            f"{fmt(it['per_level_all_30'], 3)} | {it['point_steps_per_frame']:.0f} | "
            f"{it['point_steps_per_frame_if_one_batch_ran_to_the_slowest']:.0f} | " + " | ".join(steps) + " |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
