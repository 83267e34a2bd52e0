"""``sfm-jax reconstruct IMAGES... --out DIR``: images -> cameras by ``sj.reconstruct_images``.

Told apart from a tracks file by its suffix (:func:`is_images`): a folder, a glob pattern or image files.
Writes ``cameras.json`` (per frame: registered, R world to camera, centre, K), ``points.npz`` (points and the
tracks' pixels and mask), ``tracks.csv`` (every observation used, re-observed ones included) and
``summary.txt`` under ``--out``, and prints the summary.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".pbm", ".bmp", ".tif", ".tiff", ".webp")


def is_images(sources) -> bool:
    """Whether the positional arguments name images (a folder, a glob, image files), not a tracks file."""
    if len(sources) > 1:
        return True
    s = str(sources[0])
    return Path(s).is_dir() or any(c in s for c in "*?[") or Path(s).suffix.lower() in IMAGE_SUFFIXES


def run(args, sources) -> int:
    """Run ``sfm-jax reconstruct`` on images."""
    import numpy as np

    from .. import io as sio
    from ..images_to_cameras import reconstruct_images
    from ._outputs import check_out_dir, remove_created

    out = Path(args.out) if args.out else Path("out") / Path(str(sources[0]).rstrip("/*")).name
    created = check_out_dir(out)
    try:
        frames = sio.load_images(sources[0] if len(sources) == 1 else sources)
        K = None
        if args.focal is not None:
            h, w = frames.shape[1:]
            cx = (w - 1) / 2.0 if args.cx is None else args.cx
            cy = (h - 1) / 2.0 if args.cy is None else args.cy
            a = 1.0 if args.aspect is None else args.aspect
            K = np.array([[args.focal, 0.0, cx], [0.0, args.focal * a, cy], [0.0, 0.0, 1.0]])
        rec = reconstruct_images(
            frames,
            intrinsics=K,
            progress=not args.quiet,
            order=args.order,
            loss=args.loss or "huber",
        )
        out.mkdir(parents=True, exist_ok=True)
        cams = [
            {
                "frame": f,
                "registered": bool(rec.registered[f]),
                "R": np.asarray(rec.rotations[f]).tolist() if rec.registered[f] else None,
                "position": np.asarray(rec.positions[f]).tolist() if rec.registered[f] else None,
                "K": np.asarray(rec.intrinsics[f]).tolist(),
            }
            for f in range(len(rec.registered))
        ]
        meta = {"focal": rec.focal, "focal_std": rec.focal_std, "k1": rec.k1, "cameras": cams}
        (out / "cameras.json").write_text(json.dumps(meta, indent=1))
        np.savez(
            out / "points.npz",
            points=np.asarray(rec.points),
            pixels=rec.tracks.pixels,
            mask=rec.tracks.mask,
        )
        sio.save_tracks(out / "tracks.csv", rec.tracks, sidecar=False)
        text = rec.summary()
        (out / "summary.txt").write_text(text + "\n")
    except BaseException:
        remove_created(created)
        raise
    print(text)
    for m in rec.messages:
        print(f"sfm-jax reconstruct: warning: {m}", file=sys.stderr)
    return 0 if rec.registered.any() else 1
