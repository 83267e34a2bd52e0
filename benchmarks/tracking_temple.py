"""Cameras from real images: sfm_jax.tracking.track against OpenCV's tracker on the Middlebury templeRing.

46 calibrated real views on a ring around a 0.20 m object (tests/data/temple_ring, README there; 7.7 degrees
per frame, strong perspective, short tracks). Each tracker's tracks go through the same reconstruction,
``sj.reconstruct_robust`` (missing-data factorization, section 7.1 rejection twice, perspective refinement;
the per-view intrinsics applied first), and the recovered cameras are scored against the calibration by
``sj.tracking.camera_errors`` (focal points after the best similarity alignment, relative to the bounding-box
diagonal; rotation angles in degrees). The tracks are also scored directly, without any reconstruction, by
their Sampson distances to the epipolar geometry of the true cameras between consecutive frames.

* **sfm_jax**: ``track(images)`` with its defaults (window 15, 3 levels, forward-backward check 1 px,
  dissimilarity check, redetection up to 500 features at quality 0.01, minimum distance 7 px).
* **OpenCV** (the usual pipeline): ``goodFeaturesToTrack`` (500, quality 0.01, minDistance 7, blockSize 3)
  refilled every frame away from live features, ``calcOpticalFlowPyrLK`` (window 15, maxLevel 3, 30 iterations
  / 0.01 px) forward and backward with the same 1 px forward-backward threshold.

Tracks shorter than 3 frames are dropped for both. Times are wall seconds of one call (sfm_jax's first call
includes compilation; its second call is given too). Results: benchmarks/results/tracking_temple.json and .md.

Usage::

    python benchmarks/tracking_temple.py [--losses huber,squared]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE.parent / "tests"))


def _opencv_tracks(cv2, images, *, window=15, levels=3, max_features=500, fb=1.0, min_length=3):
    """OpenCV's detect / track / forward-backward / redetect loop; ``(F, P, 2)`` pixels with NaN, mask."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    tracks: list[dict[int, np.ndarray]] = []
    live: list[int] = []

    def detect(img, pts):
        mask = np.full(img.shape, 255, np.uint8)
        for u, v in pts:
            cv2.circle(mask, (int(round(u)), int(round(v))), 7, 0, -1)
        p = cv2.goodFeaturesToTrack(img, max_features - len(pts), 0.01, 7, mask=mask, blockSize=3)
        return [] if p is None else p.reshape(-1, 2)

    for q in detect(images[0], []):
        tracks.append({0: q})
        live.append(len(tracks) - 1)
    h, w = images.shape[1:]
    for f in range(1, len(images)):
        if live:
            p0 = np.array([tracks[i][f - 1] for i in live], np.float32).reshape(-1, 1, 2)
            lk = dict(winSize=(window, window), maxLevel=levels, criteria=crit)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(images[f - 1], images[f], p0, None, **lk)
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(images[f], images[f - 1], p1, None, **lk)
            p1 = p1.reshape(-1, 2)
            back = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
            ok = (st.ravel() == 1) & (stb.ravel() == 1) & (back < fb)
            ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
            kept = []
            for i, o, q in zip(live, ok, p1, strict=True):
                if o:
                    tracks[i][f] = q
                    kept.append(i)
            live = kept
        if len(live) < max_features:
            for q in detect(images[f], [tracks[i][f] for i in live]):
                tracks.append({f: q})
                live.append(len(tracks) - 1)
    pix = np.full((len(images), len(tracks), 2), np.nan)
    for j, tk in enumerate(tracks):
        for f, q in tk.items():
            pix[f, j] = q
    mask = np.isfinite(pix[..., 0])
    keep = mask.sum(0) >= min_length
    return pix[:, keep], mask[:, keep]


def _sampson_stats(pix, mask, cams):
    from helpers import sampson_distances

    med, p90, n = [], [], []
    for f in range(len(pix) - 1):
        s = mask[f] & mask[f + 1]
        d = sampson_distances(
            pix[f, s], pix[f + 1, s], cams["R"][f], cams["t"][f], cams["R"][f + 1], cams["t"][f + 1],
            cams["K"][f], cams["K"][f + 1],
        )
        med.append(np.median(d))
        p90.append(np.percentile(d, 90))
        n.append(int(s.sum()))
    return {"sampson_median_px": float(np.median(med)), "sampson_p90_px": float(np.median(p90)),
            "pairs_per_frame": float(np.median(n))}


def _reconstruct(pix, mask, cams, loss):
    import jax.numpy as jnp
    from helpers import normalize_per_view

    import sfm_jax as sj
    from sfm_jax import tracking

    t0 = time.perf_counter()
    xy = normalize_per_view(pix, mask, cams["K"])
    rob = sj.reconstruct_robust(jnp.asarray(xy), mask=jnp.asarray(mask), loss=loss)
    rec = rob.reconstruction
    out = {}
    for name, r in (("factorization", rob.factorization), ("refined", rec)):
        e = tracking.camera_errors(r.rotations, r.positions, cams["R"], cams["positions"], cams["scene_size"])
        out.update({f"{name}_{k}": v for k, v in e.items()})
    fx = float(np.mean(cams["K"][:, :2]))
    out.update(
        loss=loss,
        result=sj.result_name(rec.result),
        rms_px=float(rec.stats.rms) * fx,
        rejected=[int(x) for x in np.asarray(rob.rejected)],
        reconstruct_s=time.perf_counter() - t0,
    )
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--losses", default="huber", help="comma-separated refinement losses (huber,squared)")
    parser.add_argument(
        "--extra",
        default="affine_every=2",
        help="comma-separated NAME=INT track options, one extra sfm_jax row each (the defaults' row is "
        "always run), e.g. affine_every=2,affine_iterations=1",
    )
    args = parser.parse_args(argv)
    import cv2
    import jax

    jax.config.update("jax_enable_x64", True)  # the reconstruction in float64 (tracking stays float32)
    from helpers import load_temple_ring
    from tracking import load_now, run_meta

    from sfm_jax import tracking

    load_before = load_now()
    images, cams = load_temple_ring()
    rows = []
    t0 = time.perf_counter()
    tracking.track(images)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    tr = tracking.track(images).to_tracks(min_length=3)
    ours = (np.asarray(tr.pixels), np.asarray(tr.mask), {"track_s": time.perf_counter() - t0,
                                                          "track_first_s": first})
    runs = [("sfm_jax", ours)]
    for item in [x for x in args.extra.split(",") if x]:
        name, value = item.split("=")
        t0 = time.perf_counter()
        tr = tracking.track(images, **{name: int(value)}).to_tracks(min_length=3)
        runs.append((f"sfm_jax, {item}",
                     (np.asarray(tr.pixels), np.asarray(tr.mask), {"track_s": time.perf_counter() - t0})))
    t0 = time.perf_counter()
    pix, mask = _opencv_tracks(cv2, images)
    runs.append(("OpenCV", (pix, mask, {"track_s": time.perf_counter() - t0})))
    for name, (pix, mask, times) in runs:
        base = {"tracker": name, **times, "tracks": int(mask.shape[1]), "observations": int(mask.sum()),
                "median_length": float(np.median(mask.sum(0))), **_sampson_stats(pix, mask, cams)}
        for loss in args.losses.split(","):
            rows.append({**base, **_reconstruct(pix, mask, cams, loss)})
            print(rows[-1], flush=True)
    meta = run_meta(load_before)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tracking_temple.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# Cameras from the real templeRing images: sfm_jax vs OpenCV tracks (benchmarks/tracking_temple.py)",
        "",
        f"{meta['machine']}, {meta['cpus']} CPUs, jax {meta['jax']}, OpenCV {meta['opencv']}; load "
        f"{meta['load_before']} before, {meta['load_after']} after. 46 views, cameras scored against the "
        "calibration after a similarity alignment, in % of the 0.20 m bounding-box diagonal.",
        "",
        "sfm_jax: `track(images)` with its defaults (extra rows: one option changed); track s: a steady call "
        "(with compilation for the extra rows).",
        "",
        "| tracker | tracks | observations | median length | Sampson median / p90 px | refine loss | "
        "factorization position % | refined position % (max) | rotation deg | refine RMS px | result | "
        "track s | reconstruct s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['tracker']} | {r['tracks']} | {r['observations']} | {r['median_length']:.0f} | "
            f"{r['sampson_median_px']:.3f} / {r['sampson_p90_px']:.2f} | {r['loss']} | "
            f"{100 * r['factorization_position']:.1f} | {100 * r['refined_position']:.2f} "
            f"({100 * r['refined_position_max']:.1f}) | {r['refined_rotation_deg']:.2f} | "
            f"{r['rms_px']:.2f} | {r['result']} | {r['track_s']:.2f} | {r['reconstruct_s']:.0f} |"
        )
    md = "\n".join(lines) + "\n"
    (RESULTS / "tracking_temple.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
