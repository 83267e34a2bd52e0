"""``sfm-jax track IMAGES... --out DIR``: images -> feature tracks (sfm_jax.tracking), ready for reconstruct.

Writes under DIR:

* ``tracks.csv`` (``frame,point,u,v``; 0-based pixel centres) and its sidecar ``tracks.json``
  (principal point at the image centre, the focal length when ``--focal`` is given, and a note with the
  image size), so that ``sfm-jax reconstruct DIR/tracks.csv --focal F`` reads it;
* ``track_info.json``: the image size, the frames, the settings and the counts of lost features by reason;
* ``tracks.png``: the tracks over the first and the last frame (kept tracks green, lost ones red).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["add_parser"]


def add_parser(sub, positive_int, positive_float, add_cache_options):
    """Register the ``track`` subcommand on the argparse ``sub`` (called by :func:`build_parser`)."""
    p = sub.add_parser(
        "track",
        help="images -> feature tracks (pyramidal KLT, Shi-Tomasi corners)",
        description="Detect Shi-Tomasi corners in the first frame and track them frame to frame with "
        "pyramidal Lucas-Kanade (Bouguet), dropping features that fail the forward-backward check or the "
        "affine dissimilarity check, and detecting new ones where features were lost. Writes tracks.csv "
        "(+ tracks.json sidecar, track_info.json) and tracks.png under --out; then run "
        "'sfm-jax reconstruct DIR/tracks.csv --focal F'.",
    )
    p.add_argument(
        "images",
        nargs="+",
        metavar="IMAGES",
        help="image files (PNG, JPEG, PPM/PGM, ...), a folder, a glob pattern in quotes, or a video "
        "(needs imageio); colour is converted to grayscale",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--points",
        metavar="CSV",
        help="start points in frame 0 instead of detection: a CSV with columns u,v (0-based pixels; "
        "a header line is skipped); they keep their order and come first",
    )
    p.add_argument(
        "--max-features",
        type=positive_int,
        default=500,
        metavar="N",
        help="features to detect and keep alive (default 500)",
    )
    p.add_argument(
        "--quality",
        type=positive_float,
        default=0.01,
        metavar="Q",
        help="corner quality relative to the strongest corner (default 0.01)",
    )
    p.add_argument(
        "--min-distance",
        type=positive_float,
        default=7.0,
        metavar="PX",
        help="minimum distance between corners in pixels (default 7)",
    )
    p.add_argument(
        "--window",
        type=positive_int,
        default=15,
        metavar="W",
        help="Lucas-Kanade window side in pixels (default 15)",
    )
    p.add_argument(
        "--levels", type=int, default=3, metavar="L", help="pyramid levels above full resolution (default 3)"
    )
    p.add_argument(
        "--iterations",
        type=positive_int,
        default=30,
        metavar="K",
        help="Lucas-Kanade iterations per level at most (default 30)",
    )
    p.add_argument(
        "--fb-threshold",
        type=positive_float,
        default=1.0,
        metavar="PX",
        help="forward-backward check threshold in pixels (default 1)",
    )
    p.add_argument("--no-fb", action="store_true", help="no forward-backward check")
    p.add_argument(
        "--max-dissimilarity",
        type=positive_float,
        default=0.7,
        metavar="D",
        help="affine dissimilarity threshold, sqrt(1 - ncc^2) (default 0.7)",
    )
    p.add_argument("--no-dissimilarity", action="store_true", help="no affine dissimilarity check")
    p.add_argument("--no-redetect", action="store_true", help="do not detect new features after frame 0")
    p.add_argument(
        "--focal",
        type=positive_float,
        metavar="F",
        help="focal length in pixels, written to the sidecar for 'sfm-jax reconstruct'",
    )
    p.add_argument("--no-plot", action="store_true", help="do not write tracks.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_cache_options(p)
    p.set_defaults(func=run)
    return p


def _read_points(path):
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        cells = [c.strip() for c in line.replace(";", ",").split(",") if c.strip()]
        if not cells or line.lstrip().startswith("#"):
            continue
        try:
            rows.append([float(cells[0]), float(cells[1])])
        except (ValueError, IndexError):
            if rows or lineno > 1:
                raise ValueError(f"{path}: line {lineno}: expected two numbers u,v; got {line!r}") from None
    if not rows:
        raise ValueError(f"{path}: no points")
    return np.asarray(rows)


def run(args) -> int:
    """Run ``sfm-jax track``."""
    from .. import io as sio
    from .. import tracking

    if args.levels < 0 or args.levels > 8:
        raise ValueError(f"--levels must be in [0, 8]; got {args.levels}")
    source = args.images[0] if len(args.images) == 1 else args.images
    frames = sio.load_images(source)
    if frames.shape[0] < 2:
        raise ValueError(f"{args.images[0]}: need at least 2 frames to track; got {frames.shape[0]}")
    points = None if args.points is None else _read_points(args.points)
    # uint8 frames: the tracker runs in float32 even with x64 on
    options = tracking.TrackOptions(
        window=args.window,
        levels=args.levels,
        iterations=args.iterations,
        fb_threshold=None if args.no_fb else args.fb_threshold,
        max_dissimilarity=None if args.no_dissimilarity else args.max_dissimilarity,
        max_features=args.max_features,
        quality=args.quality,
        min_distance=args.min_distance,
        redetect=not args.no_redetect,
    )
    res = tracking.track(frames, points, options=options, progress=not args.quiet)
    w, h = res.image_size
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tracks = res.to_tracks(focal=args.focal)
    if tracks.num_points == 0:
        raise ValueError("no feature could be tracked over two frames (a constant or textureless sequence?)")
    csv = sio.save_tracks(out / "tracks.csv", tracks, sidecar=False)
    sio.save_intrinsics(
        out / "tracks.json",
        focal=args.focal,
        principal_point=tracks.principal_point,
        note=f"image size {w}x{h} px; principal point assumed at the image centre; written by sfm-jax track",
    )
    lost = {
        s.name.lower(): int((res.status == s).sum())
        for s in tracking.TrackStatus
        if s.name.startswith("LOST")
    }
    info = {
        "image_size": [w, h],
        "frames": int(res.num_frames),
        "sources": [str(a) for a in args.images],
        "tracks": int(tracks.num_points),
        "observations": int(tracks.mask.sum()),
        "lost": lost,
        "settings": {
            k: getattr(res.options, k)
            for k in (
                "window",
                "levels",
                "iterations",
                "epsilon",
                "min_eigenvalue",
                "fb_threshold",
                "max_dissimilarity",
                "affine_window",
                "max_features",
                "quality",
                "min_distance",
                "redetect",
            )
        },
    }
    (out / "track_info.json").write_text(json.dumps(info, indent=2) + "\n")
    written = [csv, out / "tracks.json", out / "track_info.json"]
    if not args.no_plot:
        plot_tracks(frames, res, out / "tracks.png")
        written.append(out / "tracks.png")
    print(res.summary())
    print(f"{tracks.num_points} tracks of 2+ frames, {int(tracks.mask.sum())} observations, image {w}x{h} px")
    print(f"wrote {', '.join(str(p) for p in written)}")
    print(
        f"next: sfm-jax reconstruct {csv} --focal F"
        + ("" if args.focal is None else f" (focal {args.focal:g})"),
        file=sys.stderr,
    )
    return 0


def plot_tracks(frames, res, path):
    """Tracks over the first and the last frame: alive to the end in green, lost in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2))
    alive = res.mask[-1]
    first = np.argmax(res.mask, axis=0)
    for ax, k, title in ((axes[0], 0, "first frame"), (axes[1], -1, "last frame")):
        ax.imshow(frames[k], cmap="gray", vmin=0, vmax=255 if frames.dtype == np.uint8 else 1)
        for j in range(res.num_points):
            m = res.mask[:, j]
            if m.sum() < 2:
                continue
            xy = res.pixels[m, j]
            color = "lime" if alive[j] else "red"
            ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=0.7, alpha=0.8)
            end = xy[-1] if k == -1 else xy[0]
            if k == -1 or first[j] == 0:
                ax.plot(end[0], end[1], ".", color=color, ms=2.5)
        ax.set_title(f"{title}: {int(alive.sum())} alive (green), {int((~alive).sum())} lost (red)")
        ax.set_axis_off()
    fig.suptitle(res.summary(), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
