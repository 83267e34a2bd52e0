"""Shared pieces of the command line.

One-line errors, the parser class, number validators, the common options, and loading a tracks file
from the options.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path


class _CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


class _StepFailed(Exception):
    """A pipeline step failed hard: printed as one line, exit code 1."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr and exit code 2."""

    def error(self, message):  # noqa: D102
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _number(text, convert, what, ok, bad=None):
    """``convert(text)`` if ``ok`` of it, else an argparse error "must be <what>; got '<text>'"."""
    try:
        value = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}; got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {bad or what}; got {text!r}")
    return value


def _positive_int(text):
    return _number(text, int, "a positive integer", lambda v: v >= 1)


def _positive_float(text):
    return _number(text, float, "a positive number", lambda v: v > 0 and v != math.inf)


def _nonneg_float(text):
    return _number(text, float, "a number >= 0", lambda v: v >= 0 and v != math.inf)


def _finite_float(text):
    return _number(text, float, "a number", math.isfinite, bad="finite")


def _add_cache_options(p):
    p.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="JAX persistent compilation cache, so that a second run does not recompile (default: "
        "$SFM_JAX_CACHE, else ~/.cache/sfm_jax/jax)",
    )
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (also: environment SFM_JAX_NO_CACHE=1)",
    )


def _add_tracks_options(p):
    p.add_argument(
        "tracks",
        metavar="TRACKS",
        help="tracks file in pixels: .csv (frame,point,u,v[,weight]), .npz (pixels (F,P,2), NaN = missing) "
        "or .txt/.dat (measurement matrix W, 2F rows x P columns); see sfm_jax.io",
    )
    p.add_argument(
        "--focal",
        type=_positive_float,
        metavar="F",
        help="focal length in pixels; required unless a JSON sidecar <TRACKS stem>.json (or the NPZ) gives "
        "it, which this overrides",
    )
    p.add_argument(
        "--cx", type=_finite_float, metavar="X", help="principal point x in pixels (default: sidecar, else 0)"
    )
    p.add_argument(
        "--cy", type=_finite_float, metavar="Y", help="principal point y in pixels (default: sidecar, else 0)"
    )
    p.add_argument(
        "--aspect", type=_positive_float, metavar="A", help="pixel aspect ratio (default: sidecar, else 1)"
    )
    p.add_argument(
        "--format",
        choices=("csv", "npz", "matrix"),
        help="layout of TRACKS when its suffix does not say (default: from the suffix)",
    )
    p.add_argument(
        "--missing",
        type=_finite_float,
        metavar="VALUE",
        help="matrix layout only: the sentinel value of a missing entry (NaN entries are always missing)",
    )
    p.add_argument(
        "--noise-px",
        type=_nonneg_float,
        default=None,
        metavar="S",
        help="image noise level in pixels, for the numerical-rank decisions of the uniqueness analysis "
        "(default 1.0)",
    )


def _load(args, allow_unknown_focal=False):
    from ..io import load_tracks

    pp = None
    if args.cx is not None or args.cy is not None:
        if args.cx is None or args.cy is None:
            raise _CLIError("give both --cx and --cy (the principal point), or neither")
        pp = (args.cx, args.cy)
    try:
        tracks = load_tracks(
            args.tracks,
            focal=args.focal,
            principal_point=pp,
            aspect=args.aspect,
            format=args.format,
            missing=args.missing,
        )
    except ValueError as err:  # the API's wording of the format option, in the CLI's
        raise _CLIError(str(err).replace("pass format= one of", "pass --format, one of")) from None
    if tracks.focal is None and not allow_unknown_focal:
        raise _CLIError(
            f"{args.tracks}: the focal length is not known: pass --focal F (pixels) and --cx/--cy, or write "
            'a sidecar {"focal": F, "principal_point": [cx, cy]} as '
            + f"{Path(args.tracks).with_suffix('.json')}"
        )
    return tracks


def _check_size(tracks, command: str):
    if tracks.num_frames < 3 or tracks.num_points < 4:
        raise _CLIError(
            f"{tracks.source}: {tracks.num_frames} frames x {tracks.num_points} points: {command} needs at "
            "least 3 frames and 4 points"
        )


def _result_name(result) -> str:
    from .._results import result_name

    return str(result_name(result))


def _import_in_background(*modules: str) -> None:
    """Start importing ``modules`` in a daemon thread, so that a later stage finds them imported.

    For the plotting stage: matplotlib takes about half a second to import, time that otherwise adds to
    the command's; meanwhile the solves run, and their compiled programs release the GIL. A failed import
    is left for the stage that needs the module to report.
    """
    import importlib
    import threading

    def run():
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # reported by the stage that imports it
                return

    threading.Thread(target=run, name="sfm-jax-import", daemon=True).start()
