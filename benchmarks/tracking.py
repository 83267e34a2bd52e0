"""Benchmark the KLT tracker sfm_jax.tracking.track against OpenCV (goodFeaturesToTrack + PyrLK).

* **the default call** (headline): ``track(images)`` with every default (detection of 500 corners, window 15,
  3 levels, forward-backward check 1 px, affine dissimilarity check, redetection every frame) against
  OpenCV's equivalent pipeline (``goodFeaturesToTrack`` 500 / 0.01 / 7 refilled every frame away from live
  features, ``calcOpticalFlowPyrLK`` window 15, maxLevel 3, forward and backward with a 1 px threshold;
  ``tracking_temple._opencv_tracks``), on the hotel (51 frames, 480x512) and on templeRing (46 frames,
  536x432), in interleaved rounds; also the defaults with one option changed (the affine check every
  second frame, the check off on the hotel), in the same rounds.
* **the first call** of ``track(frames)`` (10 and 51 hotel frames) in a new process, with the library's
  persistent compilation cache empty and then warm.
* **the affine check's kernel** (``affine_dissimilarity`` on 512 hotel corners, frame 0 -> 3) at 1, 2 and 4
  Gauss-Newton steps against the previous forward-additive kernel (kept here as the reference): CPU per
  call, and how many features the two put on different sides of the 0.7 threshold.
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

    python benchmarks/tracking.py [--repeats 3] [--rounds 3] [--no-turntable] [--out tracking]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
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
    machine may be busy: under load, wall time mostly measures waiting for a core.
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


DEFAULT_VARIANTS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("defaults", {}),
    ("affine_every=2", dict(affine_every=2)),
    ("max_dissimilarity=None (forward-backward only)", dict(max_dissimilarity=None)),
)

_FIRST_CALL = r"""
import json, sys, time
from pathlib import Path
import sfm_jax as sj
folder = Path(sj.data.__file__).parent / "hotel"
frames = sj.io.load_images([folder / f"hotel.seq{i}.png" for i in range(int(sys.argv[1]))])
t0 = time.perf_counter()
sj.tracking.track(frames)
first = time.perf_counter() - t0
t0 = time.perf_counter()
sj.tracking.track(frames)
print(json.dumps({"first_s": first, "steady_s": time.perf_counter() - t0}))
"""


def bench_first_call(frame_counts=(10, 51)):
    """``track(frames)``'s first call in a new process: with an empty persistent cache, then with it warm.

    Each case runs in a fresh subprocess whose ``SFM_JAX_CACHE`` names a new temporary directory (the
    library's default cache, :func:`sfm_jax.runtime.use_default_compilation_cache`); the second process
    finds the first one's programs there. 10 frames is the size of benchmarks/compile.py's ``track`` case.
    """
    import subprocess
    import tempfile

    rows = []
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")])
    for n in frame_counts:
        with tempfile.TemporaryDirectory() as cache:
            env["SFM_JAX_CACHE"] = cache
            for state in ("empty cache", "warm cache"):
                out = subprocess.run([sys.executable, "-c", _FIRST_CALL, str(n)], env=env, check=True,
                                     capture_output=True, text=True).stdout
                rows.append({"frames": n, "cache": state, **json.loads(out.strip().splitlines()[-1])})
                print(rows[-1], flush=True)
    return rows


def bench_default(rounds):
    """``track(images)`` (defaults) vs OpenCV's equivalent pipeline: interleaved, best of ``rounds``."""
    import cv2
    from helpers import load_temple_ring
    from tracking_temple import _opencv_tracks

    from sfm_jax import tracking

    hotel = _hotel()[0]
    temple = load_temple_ring()[0]
    cases = [("hotel", hotel, v) for v in DEFAULT_VARIANTS]
    cases += [("templeRing", temple, v) for v in DEFAULT_VARIANTS[:2]]
    rows = {}
    for data, images, (name, kw) in cases:
        t0 = time.perf_counter()
        res = tracking.track(images, **kw)
        rows[data, name] = {"data": data, "tracker": "sfm_jax", "options": name,
                            "first_s": time.perf_counter() - t0, "wall": [], "cpu": [],
                            "tracks": int(res.pixels.shape[1]), "observations": int(res.mask.sum())}
    for data, images in (("hotel", hotel), ("templeRing", temple)):
        pix, mask = _opencv_tracks(cv2, images, min_length=1)
        rows[data, "opencv"] = {"data": data, "tracker": "opencv", "options": "equivalent pipeline",
                                "first_s": None, "wall": [], "cpu": [],
                                "tracks": int(mask.shape[1]), "observations": int(mask.sum())}
    for _ in range(rounds):
        for data, images, (name, kw) in [(d, im, ("opencv", None)) for d, im in (("hotel", hotel),
                                         ("templeRing", temple))] + cases:
            t0, c0 = time.perf_counter(), time.process_time()
            if kw is None:
                _opencv_tracks(cv2, images, min_length=1)
            else:
                tracking.track(images, **kw)
            rows[data, name]["wall"].append(time.perf_counter() - t0)
            rows[data, name]["cpu"].append(time.process_time() - c0)
    out = []
    for r in rows.values():
        r["steady_s"], r["steady_cpu_s"] = min(r["wall"]), min(r["cpu"])
        r["compile_s"] = None if r["first_s"] is None else r["first_s"] - r["steady_s"]
        out.append(r)
    for r in out:
        cv = rows[r["data"], "opencv"]
        r["ratio_to_opencv"] = r["steady_s"] / cv["steady_s"]
        r["cpu_ratio_to_opencv"] = r["steady_cpu_s"] / cv["steady_cpu_s"]
    print(out, flush=True)
    return out


def _previous_affine(template, stack0, q, D, *, margin, iterations):
    """The previous kernel (forward additive, the Jacobian resampled each step), the A/B reference."""
    import jax
    import jax.numpy as jnp

    from sfm_jax.lucas_kanade import sample_points

    n, w, _ = template.shape
    dtype = q.dtype
    half = (w - 1) / 2.0
    off = jnp.arange(w, dtype=dtype) - half
    wv, wu = jnp.meshgrid(off, off, indexing="ij")
    wu, wv = wu.reshape(1, -1), wv.reshape(1, -1)
    T = template.reshape(n, -1)
    Tc = T - jnp.mean(T, axis=1, keepdims=True)

    def warp(D, e):
        xu = q[:, 0:1] + e[:, 0:1] + (1 + D[:, 0:1]) * wu + D[:, 1:2] * wv
        xv = q[:, 1:2] + e[:, 1:2] + D[:, 2:3] * wu + (1 + D[:, 3:4]) * wv
        return jnp.stack([xu, xv], axis=-1)

    def step(state, _):
        D, e = state
        s = sample_points(stack0, margin, warp(D, e))
        Ju, Jv = s[1], s[2]
        A = jnp.stack([Ju * wu, Ju * wv, Jv * wu, Jv * wv, Ju, Jv, -T, -jnp.ones_like(T)], axis=-1)
        N = jnp.einsum("npi,npj->nij", A, A)
        b = jnp.einsum("npi,np->ni", A, -s[0])
        tr = jnp.trace(N, axis1=1, axis2=2)[:, None, None]
        N = N + (1e-6 * tr + 1e-12) * jnp.eye(8, dtype=dtype)[None]
        x = jnp.linalg.solve(N, b[..., None])[..., 0]
        return (jnp.clip(D + x[:, :4], -0.5, 0.5), jnp.clip(e + x[:, 4:6], -half, half)), None

    (D, e), _ = jax.lax.scan(step, (D, jnp.zeros((n, 2), dtype)), None, length=iterations)
    Jx = sample_points(stack0, margin, warp(D, e), channels=1)[0]
    Jc = Jx - jnp.mean(Jx, axis=1, keepdims=True)
    ncc = jnp.sum(Jc * Tc, axis=1) / jnp.sqrt(jnp.sum(Jc * Jc, axis=1) * jnp.sum(Tc * Tc, axis=1) + 1e-30)
    return jnp.where(ncc < 0, 1.0, jnp.sqrt(jnp.clip(1.0 - ncc * ncc, 0.0, 1.0))), D


def bench_affine_kernel(calls=20):
    """CPU per call of the affine check's kernel, current (1, 2, 4 steps) vs the previous one (4 steps)."""
    import jax
    import jax.numpy as jnp

    import sfm_jax.lucas_kanade as _lk
    from sfm_jax import tracking
    from sfm_jax.lucas_kanade import window_patch

    frames = _hotel()[0].astype(np.float32) / 255.0
    c = tracking.detect(frames[0], max_features=512)
    pts = jnp.asarray(np.nan_to_num(np.asarray(c.points)))
    m = _lk.margin_for(15, 15)
    l0 = _lk.level_images(jnp.asarray(frames[0]), 3, m)
    l1 = _lk.level_images(jnp.asarray(frames[3]), 3, m)
    q = _lk.lk_batch(l0, l1, pts, window=15, iterations=30, epsilon=0.01, margin=m)[0]
    tmpl = jax.vmap(lambda p: window_patch(l0.atlas, m, p, 15, channels=3))(pts)
    D = jnp.zeros((512, 4), jnp.float32)
    hinv = _lk.affine_template(tmpl)

    def cpu(f, *args):
        f = jax.jit(f)
        out = jax.block_until_ready(f(*args))
        best = np.inf
        for _ in range(3):
            c0 = time.process_time()
            for _ in range(calls):
                out = jax.block_until_ready(f(*args))
            best = min(best, (time.process_time() - c0) / calls)
        return out, best

    (ref, _), ref_s = cpu(lambda t, a, q, D: _previous_affine(t, a, q, D, margin=m, iterations=4),
                          tmpl[:, 0], l1.atlas, q, D)
    rows = [{"kernel": "previous (forward additive), 4 steps", "cpu_ms": 1e3 * ref_s, "flips_vs_previous": 0}]
    for k in (1, 2, 4):
        (dis, _), s = cpu(lambda t, h, a, q, D, k=k: _lk.affine_dissimilarity(t, h, a, q, D, margin=m,
                                                                               iterations=k),
                          tmpl, hinv, l1.atlas, q, D)
        flips = int(np.sum((np.asarray(dis) <= 0.7) != (np.asarray(ref) <= 0.7)))
        rows.append({"kernel": f"inverse compositional, {k} steps", "cpu_ms": 1e3 * s,
                     "flips_vs_previous": flips})
    _, s = cpu(lambda t: _lk.affine_template(t), tmpl[:64])
    rows.append({"kernel": "affine_template for 64 new tracks (once per track)", "cpu_ms": 1e3 * s,
                 "flips_vs_previous": None})
    _, s = cpu(lambda a, b, p: _lk.lk_batch(a, b, p, window=15, iterations=30, epsilon=0.01, margin=m)[0],
               l0, l1, pts)
    rows.append({"kernel": "for scale: lk_batch, one direction, window 15 / 3 levels", "cpu_ms": 1e3 * s,
                 "flips_vs_previous": None})
    print(rows, flush=True)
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


def _markdown(meta, hotel, syn, turntable=None, default=None, kernel=None, first=None):
    lines = [
        "# Tracking benchmark (benchmarks/tracking.py)",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, load average {meta['load_before']} before and "
        f"{meta['load_after']} after (both trackers ran interleaved in the same rounds, so a ratio compares "
        "them under the same load). "
        f"jax {meta['jax']}, OpenCV {meta['opencv']} ({meta['opencv_threads']} threads).",
        "",
    ]
    if default:
        lines += [
            "## The default call: `track(images)` against OpenCV's equivalent pipeline",
            "",
            "OpenCV: goodFeaturesToTrack 500 / 0.01 / 7 refilled every frame, calcOpticalFlowPyrLK window "
            "15, maxLevel 3, forward-backward 1 px. sfm_jax: every default, or one option changed. Best of "
            f"{meta.get('rounds')} interleaved rounds; ratio: wall (CPU of all the process's threads) over "
            "OpenCV's on the same data in the same rounds; compile = first call - steady.",
            "",
            "| data | tracker | options | tracks | observations | steady wall (ms) | CPU (ms) | "
            "ratio: wall (CPU) | compile (s) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in default:
            comp = "" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
            lines.append(
                f"| {r['data']} | {r['tracker']} | {r['options']} | {r['tracks']} | {r['observations']} | "
                f"{1e3 * r['steady_s']:.0f} | {1e3 * r['steady_cpu_s']:.0f} | "
                f"{r['ratio_to_opencv']:.2f}x ({r['cpu_ratio_to_opencv']:.2f}x) | {comp} |"
            )
        lines.append("")
    if first:
        lines += [
            "## The first call of `track(frames)` in a new process (hotel frames, every default)",
            "",
            "Wall seconds of the first and second call in a fresh process, whose persistent compilation "
            "cache (the library's default, `SFM_JAX_CACHE`) is a new empty directory, then in a second "
            "process that finds it filled by the first.",
            "",
            "| frames | cache | first call (s) | second call (s) |",
            "|---|---|---|---|",
        ]
        for r in first:
            lines.append(f"| {r['frames']} | {r['cache']} | {r['first_s']:.1f} | {r['steady_s']:.2f} |")
        lines.append("")
    if kernel:
        lines += [
            "## The affine check's kernel (512 hotel corners, frame 0 -> 3, window 15)",
            "",
            "CPU per call, best of 3 x 20 calls; flips: features on the other side of the 0.7 threshold than "
            "with the previous kernel.",
            "",
            "| kernel | CPU (ms) | flips |",
            "|---|---|---|",
        ]
        for r in kernel:
            fl = "" if r["flips_vs_previous"] is None else str(r["flips_vs_previous"])
            lines.append(f"| {r['kernel']} | {r['cpu_ms']:.2f} | {fl} |")
        lines.append("")
    lines += [] if not hotel else [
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
    for r in hotel or ():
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
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the default-call part")
    parser.add_argument("--no-settings", action="store_true", help="skip the hotel settings part")
    parser.add_argument("--no-kernel", action="store_true", help="skip the affine kernel part")
    parser.add_argument("--no-turntable", action="store_true", help="skip the turntable part")
    parser.add_argument("--no-first-call", action="store_true", help="skip the first-call part")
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
    first = None if args.no_first_call else bench_first_call()
    default = bench_default(args.rounds)
    kernel = None if args.no_kernel else bench_affine_kernel()
    hotel = None if args.no_settings else bench_hotel(args.repeats, settings)
    syn = None if args.no_synthetic else bench_synthetic()
    turn = None if args.no_turntable else bench_turntable()
    meta = run_meta(load_before, rounds=args.rounds)
    RESULTS.mkdir(exist_ok=True)
    out = {"meta": meta, "first_call": first, "default": default, "affine_kernel": kernel, "hotel": hotel,
           "synthetic": syn, "turntable": turn}
    (RESULTS / f"{args.out}.json").write_text(json.dumps(out, indent=2))
    md = _markdown(meta, hotel, syn, turn, default, kernel, first)
    (RESULTS / f"{args.out}.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
