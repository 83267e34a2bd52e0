"""``sfm-jax analyze TRACKS``: the Hu & Ahuja 1994 uniqueness report of a tracks file."""

from __future__ import annotations

from ._common import _CLIError, _load


def _complete_block(tracks):
    """The normalized tracks of the points seen in every frame (for the uniqueness analysis)."""
    import numpy as np

    full = np.all(tracks.mask, axis=0)
    return tracks.select(points=full).normalized(), int(full.sum())


DEFAULT_NOISE_PX = 1.0


def _uniqueness(tracks, noise_px):
    """Run sfm_jax.uniqueness.analyze on the complete block; returns (report or None, note)."""
    from .. import uniqueness

    sub, count = _complete_block(tracks)
    if count < 4 or tracks.num_frames < 2:
        return None, (
            f"not checked: only {count} points are seen in every one of the {tracks.num_frames} frames "
            "(at least 4 points in at least 2 frames are needed)"
        )
    noise = (DEFAULT_NOISE_PX if noise_px is None else noise_px) / tracks.focal
    report = uniqueness.analyze(sub, noise=noise)
    note = "" if count == tracks.num_points else f" (on the {count} points seen in every frame)"
    return report, note


def _solutions(report) -> str:
    n = getattr(report, "num_solutions", None)
    if n is None:
        return "? solutions"
    if n == float("inf"):
        return "infinitely many solutions"
    return f"{int(n)} solution" + ("" if int(n) == 1 else "s")


def _cmd_analyze(args) -> int:
    tracks = _load(args)
    report, note = _uniqueness(tracks, args.noise_px)
    print(
        f"{args.tracks}: {tracks.num_frames} frames x {tracks.num_points} points, "
        f"{100 * tracks.missing_fraction:.1f}% missing"
    )
    if report is None:
        raise _CLIError(f"{args.tracks}: cannot analyze: {note.removeprefix('not checked: ')}")
    if note:
        print(f"uniqueness analysis{note}:")
    text = report.summary()
    if args.noise_px is None:  # the report says "given": it was the command line's default
        text = text.replace(
            "(normalized units, given)", f"(normalized units: the default --noise-px {DEFAULT_NOISE_PX:g})"
        )
    print(text)
    return 0
