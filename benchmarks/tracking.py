"""Benchmark the KLT tracker sfm_jax.tracking.track against OpenCV (goodFeaturesToTrack + PyrLK).

* **hotel** (the 51 CMU frames shipped in sfm_jax/data/hotel, the 555 course keypoints): agreement with the
  reference tracks that never jump more than 5 px (median difference, 95th percentile, fraction within 1 px)
  and speed (features x frames per second at steady state, compile time) at OpenCV's settings: window 7 with
  maxLevel 1 and 2, window 15 with maxLevel 3; criteria 30 iterations / 0.01 px for both. sfm_jax runs with
  its checks off (the same work as OpenCV's call) and, in a second row, with the forward-backward check on.
* **synthetic** (sfm_jax.tracking.homography_sequence: a textured plane under known homographies, blur 0.7
  px, noise 0.005, 20 frames of 320x240): accuracy against ground truth for both trackers from the same
  Shi-Tomasi corners, and OpenCV from its own goodFeaturesToTrack corners.

Times: ``compile`` = first call - steady; ``steady`` = best of ``--repeats`` calls. The machine is shared:
``os.getloadavg()`` is recorded before and after. Results: benchmarks/results/tracking.json and .md
(``--out`` changes the stem).

Usage::

    python benchmarks/tracking.py [--repeats 3] [--no-turntable] [--out tracking]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
SETTINGS = [(5, 2), (7, 1), (7, 2), (15, 3)]


def load_now():
    """The load averages (1, 5, 15 min), rounded: the ``load_before`` of :func:`run_meta`."""
    return [round(x, 2) for x in os.getloadavg()]


def run_meta(load_before, **extra):
    """A tracking benchmark's JSON ``meta``: machine, versions, OpenCV's threads, load before and after.

    Shared by ``tracking.py``, ``tracking_temple.py`` and ``experiments/tracking_two_threads.py``;
    ``extra`` adds a script's own settings.
    """
    import cv2
    import jax

    return {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_before": load_before,
        "load_after": load_now(),
        "jax": jax.__version__,
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "python": platform.python_version(),
        **extra,
    }


def _hotel():
    import sfm_jax as sj

    folder = Path(sj.data.__file__).parent / "hotel"
    frames = sj.io.load_images([folder / f"hotel.seq{i}.png" for i in range(51)])
    kp = np.loadtxt(folder / "initial_keypoints.csv", delimiter=",", skiprows=1) - 1.0
    ref = sj.data.load_hotel()
    r = ref.pixels - 1.0
    idx = np.argmin(np.linalg.norm(r[0][:, None] - kp[None], axis=-1), axis=1)
    good = np.max(np.linalg.norm(np.diff(r, axis=0), axis=-1), axis=0) <= 5.0
    return frames, kp, r, idx, good


def _agreement(pixels, mask, r, idx, good):
    ours = pixels[:, idx[good]]
    m = mask[:, idx[good]]
    e = np.linalg.norm(ours - r[:, good], axis=-1)[m]
    return {
        "median_px": float(np.median(e)),
        "p95_px": float(np.percentile(e, 95)),
        "within_1px": float(np.mean(e <= 1.0)),
        "observations_kept": float(m.mean()),
    }


def _opencv_track(cv2, frames, pts, win, level):
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    p = pts.astype(np.float32).reshape(-1, 1, 2)
    alive = np.ones(len(pts), bool)
    out = [pts.astype(np.float64)]
    for i in range(len(frames) - 1):
        q, st, _ = cv2.calcOpticalFlowPyrLK(
            frames[i], frames[i + 1], p, None, winSize=(win, win), maxLevel=level, criteria=crit
        )
        alive &= st[:, 0] == 1
        out.append(np.where(alive[:, None], q[:, 0].astype(np.float64), np.nan))
        p = q
    px = np.stack(out)
    return px, np.all(np.isfinite(px), axis=-1)


def _time(fn, repeats):
    """``(output, first call s, best steady wall s, best steady CPU s)``.

    CPU time (``time.process_time``, all threads of the process) is recorded beside wall time because the
    machine is shared: under load, wall time mostly measures waiting for a core.
    """
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    best, cpu = np.inf, np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return out, first, best, cpu


def bench_hotel(repeats, settings=None):
    import cv2

    from sfm_jax import tracking

    frames, kp, r, idx, good = _hotel()
    work = len(kp) * (len(frames) - 1)
    rows = []
    for win, level in settings or SETTINGS:
        (px, m), first, best, cpu = _time(
            lambda win=win, level=level: _opencv_track(cv2, frames, kp, win, level), repeats
        )
        rows.append(
            {
                "tracker": "opencv",
                "window": win,
                "levels": level,
                "checks": "none",
                "compile_s": None,
                "steady_s": best,
                "steady_cpu_s": cpu,
                "feature_frames_per_s": work / best,
                **_agreement(px, m, r, idx, good),
            }
        )
        variants: tuple[tuple[str, dict[str, Any]], ...] = (
            ("none", dict(fb_threshold=None, max_dissimilarity=None)),
            ("fb 1 px", dict(fb_threshold=1.0, max_dissimilarity=None)),
        )
        for checks, kw in variants:
            res, first, best, cpu = _time(
                lambda win=win, level=level, kw=kw: tracking.track(
                    frames, kp, window=win, levels=level, **kw
                ),
                repeats,
            )
            rows.append(
                {
                    "tracker": "sfm_jax",
                    "window": win,
                    "levels": level,
                    "checks": checks,
                    "compile_s": first - best,
                    "steady_s": best,
                    "steady_cpu_s": cpu,
                    "ratio_to_opencv": best / rows[-1 if checks == "none" else -2]["steady_s"],
                    "cpu_ratio_to_opencv": cpu / rows[-1 if checks == "none" else -2]["steady_cpu_s"],
                    "feature_frames_per_s": work / best,
                    **_agreement(res.pixels, res.mask, r, idx, good),
                }
            )
        print(rows[-3:], flush=True)
    return rows


def bench_synthetic():
    import cv2

    from sfm_jax import tracking

    seq = tracking.homography_sequence(20, (320, 240), noise=0.005, blur=0.7, seed=0)
    u8 = np.round(seq.images * 255).astype(np.uint8)
    f32 = u8.astype(np.float32) / 255.0
    c = tracking.detect(f32[0], max_features=300, quality=0.01, min_distance=8.0, border=10)
    pts = np.asarray(c.points)[: int(c.count)]
    cvpts = cv2.goodFeaturesToTrack(u8[0], 300, 0.01, 8.0, blockSize=3)[:, 0].astype(np.float64)
    w, h = 320, 240
    rows = []

    def score(name, px, mask, p0, win):
        truth = seq.truth(p0)
        half = win // 2 + 1
        inside = np.all(
            (truth[..., 0] >= half)
            & (truth[..., 0] <= w - 1 - half)
            & (truth[..., 1] >= half)
            & (truth[..., 1] <= h - 1 - half),
            axis=0,
        )
        e = np.linalg.norm(px - truth, axis=-1)[1:][:, inside]
        m = mask[1:][:, inside]
        rows.append(
            {
                "tracker": name,
                "window": win,
                "features": int(len(p0)),
                "median_error_px": float(np.median(e[m])),
                "p95_error_px": float(np.percentile(e[m], 95)),
                "kept_last_frame": float(m[-1].mean()),
            }
        )

    for win, level in ((7, 2), (11, 2), (15, 3)):
        px, m = _opencv_track(cv2, u8, pts, win, level)
        score(f"opencv (maxLevel {level}), sfm_jax corners", px, m, pts, win)
        res = tracking.track(f32, pts, window=win, levels=level, fb_threshold=None, max_dissimilarity=None)
        score(f"sfm_jax (levels {level}), no checks", res.pixels, res.mask, pts, win)
        res = tracking.track(f32, pts, window=win, levels=level)
        score(f"sfm_jax (levels {level}), default checks", res.pixels, res.mask, pts, win)
        px, m = _opencv_track(cv2, u8, cvpts, win, level)
        score(f"opencv (maxLevel {level}), opencv corners", px, m, cvpts, win)
    return rows


def bench_turntable():
    import jax
    import jax.numpy as jnp

    import sfm_jax as sj
    from sfm_jax import tracking

    jax.config.update("jax_enable_x64", True)  # the reconstruction in float64 (tracking stays float32)
    kw: dict[str, Any] = dict(window=11, levels=3, max_features=300)
    seq = tracking.turntable_sequence(30)
    t0 = time.perf_counter()
    res = tracking.track(seq.images.astype(np.float32), **kw)
    track_s = time.perf_counter() - t0
    tr = res.to_tracks(focal=seq.focal, principal_point=seq.principal_point, min_length=3)
    t0 = time.perf_counter()
    rob = sj.reconstruct_robust(tr.normalized(fill=0.0), mask=jnp.asarray(tr.mask))
    rec = rob.reconstruction
    e = tracking.camera_errors(rec.rotations, rec.positions, seq.rotations, seq.positions, seq.scene_size)
    return {
        "frames": int(seq.images.shape[0]),
        "step_deg": 5.0,
        **kw,
        "tracks": int(tr.pixels.shape[1]),
        "observations": int(tr.mask.sum()),
        "rejected": [int(x) for x in np.asarray(rob.rejected)],
        **e,
        "track_s": track_s,
        "reconstruct_s": time.perf_counter() - t0,
    }


def _markdown(meta, hotel, syn, turntable=None):
    lines = [
        "# Tracking benchmark (benchmarks/tracking.py)",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, load average {meta['load_before']} before and "
        f"{meta['load_after']} after (the machine is shared by several jobs: times are inflated and noisy, "
        "for both trackers alike). "
        f"jax {meta['jax']}, OpenCV {meta['opencv']} ({meta['opencv_threads']} threads).",
        "",
        "## Hotel: 555 keypoints through 51 frames (50 steps)",
        "",
        "Agreement with the reference tracks that never jump more than 5 px; speed at steady state.",
        "",
        "Ratios are sfm_jax over OpenCV at the same settings in this run (wall time; CPU time of all the "
        "process's threads in brackets). OpenCV's forward-backward check is not run: the `fb 1 px` rows do "
        "twice the LK work of OpenCV's row.",
        "",
        "| tracker | window | levels | checks | median (px) | 95% (px) | within 1 px | kept | steady (ms) | "
        "CPU (ms) | ratio: wall (CPU) | feature-frames/s | compile (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in hotel:
        comp = "" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        ratio = (
            ""
            if "ratio_to_opencv" not in r
            else (f"{r['ratio_to_opencv']:.1f}x ({r['cpu_ratio_to_opencv']:.1f}x)")
        )
        lines.append(
            f"| {r['tracker']} | {r['window']} | {r['levels']} | {r['checks']} | {r['median_px']:.3f} | "
            f"{r['p95_px']:.3f} | {r['within_1px']:.3f} | {r['observations_kept']:.3f} | "
            f"{1e3 * r['steady_s']:.0f} | {1e3 * r['steady_cpu_s']:.0f} | {ratio} | "
            f"{r['feature_frames_per_s']:.3g} | {comp} |"
        )
    if syn is not None:
        lines += [
            "",
            "## Synthetic: textured plane under known homographies (20 frames, 320x240, blur 0.7 px, "
            "noise 0.005)",
            "",
            "| tracker | window | features | median error (px) | 95% error (px) | kept in the last frame |",
            "|---|---|---|---|---|---|",
        ]
    for r in syn or ():
        lines.append(
            f"| {r['tracker']} | {r['window']} | {r['features']} | {r['median_error_px']:.3f} | "
            f"{r['p95_error_px']:.3f} | {r['kept_last_frame']:.3f} |"
        )
    if turntable is not None:
        t = turntable
        lines += [
            "",
            "## Turntable: cameras from rendered images (a synthetic substitute for a calibrated real one)",
            "",
            f"A textured box ray-cast from {t['frames']} cameras orbiting it ({t['step_deg']} degrees apart; "
            "sfm_jax.tracking.turntable_sequence), tracked by `track` with redetection "
            f"(window {t['window']}, levels {t['levels']}, max_features {t['max_features']}, "
            "default checks), "
            "then `reconstruct_robust` (factorize with the mask, section 7.1 rejection twice, refine). "
            "Camera errors after the best similarity alignment of the focal points, in units of the box "
            "diagonal.",
            "",
            "| tracks | observations | rejected | camera RMS (% of object) | camera max (%) | "
            "rotation RMS (deg) "
            "| track (s, with compile) | reconstruct (s, with compile) |",
            "|---|---|---|---|---|---|---|---|",
            f"| {t['tracks']} | {t['observations']} | {t['rejected']} | {100 * t['position']:.2f} | "
            f"{100 * t['position_max']:.2f} | {t['rotation_deg']:.2f} | {t['track_s']:.1f} | "
            f"{t['reconstruct_s']:.1f} |",
        ]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--no-turntable", action="store_true", help="skip the turntable part")
    parser.add_argument("--out", default="tracking", help="results file stem under benchmarks/results")
    parser.add_argument("--no-synthetic", action="store_true", help="skip the synthetic accuracy part")
    parser.add_argument(
        "--settings",
        nargs="*",
        default=None,
        help="hotel window/levels pairs, e.g. 15/3 21/3 (default: SETTINGS)",
    )
    args = parser.parse_args(argv)
    load_before = load_now()
    settings = None if args.settings is None else [tuple(int(v) for v in x.split("/")) for x in args.settings]
    hotel = bench_hotel(args.repeats, settings)
    syn = None if args.no_synthetic else bench_synthetic()
    turn = None if args.no_turntable else bench_turntable()
    meta = run_meta(load_before)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{args.out}.json").write_text(
        json.dumps({"meta": meta, "hotel": hotel, "synthetic": syn, "turntable": turn}, indent=2)
    )
    md = _markdown(meta, hotel, syn, turn)
    (RESULTS / f"{args.out}.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
