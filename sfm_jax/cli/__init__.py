"""The ``sfm-jax`` command line (also ``python -m sfm_jax``).

Subcommands:

* ``sfm-jax demo [--out DIR] [--trials N]``: the section-6 comparison of Poelman & Kanade 1997 (table
  printed, PNG and CSV written under DIR).
* ``sfm-jax study fig5|fig6 [--trials N] [--out DIR]``: the paper's Fig. 5 / Fig. 6 studies (PNG + CSV).
* ``sfm-jax analyze TRACKS [--focal F --cx X --cy Y] [--noise-px S]``: the Hu & Ahuja uniqueness report.
* ``sfm-jax reconstruct TRACKS [--model M] [--refine] [--focal F --cx X --cy Y] [--out DIR]``: load ->
  uniqueness check -> factorize -> (refine) -> [outlier rejection (section 7.1) -> re-factorize -> (refine)]
  x --reject-rounds (default 2, the paper's loop) -> save (NPZ, JSON, PLY)
  and plots (top and side views with the camera path; rotation angles per frame, like Fig. 9).
* ``sfm-jax track IMAGES... --out DIR``: images -> tracks.csv (+ sidecar) and tracks.png (sfm_jax.cli._track).
* ``sfm-jax adjust MODEL_DIR --out DIR``: bundle-adjust a COLMAP model -> the refined model, report.json /
  report.txt (costs, camera centre and orientation sigmas) and cameras.png (sfm_jax.cli._adjust).

Tracks files: see :mod:`sfm_jax.io` (CSV ``frame,point,u,v[,weight]``, NPZ, measurement-matrix text), in
pixels; the intrinsics come from the options or a JSON sidecar next to the file.

Errors are one line on stderr (``sfm-jax <command>: error: ...``): exit code 2 for bad input (arguments,
files, an unusable ``--out``, checked before any compute), exit code 1 when a step fails hard (a
``RESULTS`` code that is not one of ``sfm_jax._results.SOFT_FAILURES``: rank deficient, degenerate,
non-finite, ...); then no reconstruction file is written. Soft codes (a corrected Q, ...) are warnings.
The command line runs JAX in float64 (``jax_enable_x64``) and limits OpenBLAS to one thread
(``sfm_jax.runtime.limit_blas_threads``; ``SFM_JAX_BLAS_THREADS`` to change).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .._checks import MODELS_AFFINE as MODELS
from ._analyze import _cmd_analyze as _cmd_analyze
from ._analyze import _solutions as _solutions
from ._common import (
    _add_cache_options,
    _add_tracks_options,
    _CLIError,
    _Parser,
    _positive_float,
    _positive_int,
    _StepFailed,
)
from ._reconstruct import _cmd_reconstruct as _cmd_reconstruct
from ._study import _add_distributed_option, _cmd_demo, _cmd_study

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The ``sfm-jax`` argument parser (every option documented in ``--help``)."""
    from .._version import __version__

    parser = _Parser(
        prog="sfm-jax",
        description="Differentiable structure from motion in JAX (Poelman & Kanade 1997 factorization, "
        "Hu & Ahuja 1994 uniqueness, perspective refinement).",
        epilog="Run 'sfm-jax COMMAND --help' for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"sfm-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser(
        "demo",
        help="run the section-6 comparison of the three factorization methods",
        description="Poelman & Kanade 1997 section 6: orthographic, scaled orthographic and "
        "paraperspective factorization on synthetic scenes at depths 3-60 with 2 px noise; prints the "
        "table of errors and writes PNG/CSV files under --out.",
    )
    p.add_argument("--out", default="out", metavar="DIR", help="output directory (default: out)")
    p.add_argument(
        "--trials", type=_positive_int, metavar="N", help="trials per depth and object (default: the study's)"
    )
    _add_cache_options(p)
    _add_distributed_option(p)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser(
        "study",
        help="run the paper's Fig. 5 or Fig. 6 Monte Carlo study",
        description="Poelman & Kanade 1997 Fig. 5 (errors of the methods against depth) or Fig. 6 "
        "(paraperspective errors against depth for noise 0-4 px); writes <out>/<fig>.png and <fig>.csv.",
    )
    p.add_argument("figure", choices=("fig5", "fig6"), help="which study")
    p.add_argument(
        "--trials", type=_positive_int, metavar="N", help="trials per setting (default: the study's)"
    )
    p.add_argument("--out", default="out", metavar="DIR", help="output directory (default: out)")
    _add_cache_options(p)
    _add_distributed_option(p)
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser(
        "analyze",
        help="uniqueness analysis (Hu & Ahuja 1994) of a tracks file",
        description="Decide from the image data alone whether shape and motion are determined (Hu & "
        "Ahuja 1994): prints the case, the decisive ranks and the number of solutions. With missing "
        "entries the analysis uses the points seen in every frame.",
    )
    _add_tracks_options(p)
    _add_cache_options(p)
    p.set_defaults(func=_cmd_analyze)

    p = sub.add_parser(
        "reconstruct",
        help="tracks file -> shape and motion (factorize, refine, reject outliers, save, plot)",
        description="Load tracks, check uniqueness, factorize (Poelman & Kanade 1997; missing entries by "
        "weighted low-rank factorization, section 7.2), optionally refine under perspective (section 5), "
        "reject features whose mean reprojection error exceeds --reject-factor times the average and "
        "re-solve (section 7.1), then write reconstruction.npz/.json, points.ply (points and camera "
        "centres), views.png (top and side views with the camera path) and rotations.png (the three "
        "rotation angles per frame, like Fig. 9) under --out, and print a report.",
    )
    _add_tracks_options(p)
    p.add_argument(
        "more_images",
        nargs="*",
        metavar="IMAGES",
        help="more image files: with images "
        "(a folder, a glob, image files) instead of TRACKS, run sj.reconstruct_images",
    )
    p.add_argument(
        "--order",
        choices=("given", "auto"),
        default="given",
        help="images: check that the "
        "frames form a sequence (given) or put them in order by similarity (auto)",
    )
    p.add_argument(
        "--model",
        choices=MODELS,
        default="paraperspective",
        help="factorization method / camera model (default: paraperspective)",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="refine the factorization under full perspective (Levenberg-Marquardt, section 5)",
    )
    p.add_argument(
        "--method",
        choices=("joint", "alternating"),
        default="joint",
        help="refiner: joint LM over all parameters, or the paper's alternating method (default: joint)",
    )
    p.add_argument(
        "--loss",
        choices=("squared", "huber", "cauchy"),
        default=None,
        help="refiner loss on the reprojection residuals (default: squared; huber for images)",
    )
    p.add_argument(
        "--loss-scale",
        type=_positive_float,
        metavar="PX",
        help="scale of the robust loss in pixels (default: 2.5 robust sigmas of the initial residuals)",
    )
    p.add_argument(
        "--reject-factor",
        type=_positive_float,
        default=2.0,
        metavar="K",
        help="section 7.1: drop features whose mean reprojection error exceeds K times the average "
        "(default 2)",
    )
    p.add_argument(
        "--reject-rounds",
        type=int,
        default=2,
        metavar="N",
        help="rounds of reject, re-factorize (and refine) on the kept features, as in the paper's loop "
        "(default 2; see sfm_jax.robust.reconstruct_robust)",
    )
    p.add_argument("--no-reject", action="store_true", help="skip the outlier rejection and re-solve")
    p.add_argument("--no-uniqueness", action="store_true", help="skip the uniqueness analysis")
    p.add_argument("--no-plots", action="store_true", help="do not write the PNG plots")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="output directory (default: out/<TRACKS stem>)",
    )
    p.add_argument("--quiet", action="store_true", help="no per-stage progress lines on stderr")
    _add_cache_options(p)
    p.set_defaults(func=_cmd_reconstruct)

    from ._track import add_parser as _add_track  # sfm-jax track IMAGES... --out DIR

    _add_track(sub, _positive_int, _positive_float, _add_cache_options)
    from ._adjust import add_parser as _add_adjust  # sfm-jax adjust MODEL_DIR --out DIR

    _add_adjust(sub, _positive_int, _positive_float, _add_cache_options)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors (exit code 2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    import jax

    from ..runtime import limit_blas_threads
    from ._outputs import OutDirError

    jax.config.update("jax_enable_x64", True)
    limit_blas_threads()
    try:
        _compilation_cache(args)
        return int(args.func(args) or 0)
    except _StepFailed as err:
        print(f"sfm-jax {args.command}: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 1
    except (_CLIError, OutDirError, ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as err:
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"sfm-jax {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sfm-jax {args.command}: interrupted", file=sys.stderr)
        return 130


def _compilation_cache(args):
    """Turn on the persistent compilation cache (sfm_jax.runtime.enable_compilation_cache) unless disabled."""
    import os

    if args.no_cache or os.environ.get("SFM_JAX_NO_CACHE", "") not in ("", "0"):
        return None
    from ..runtime import enable_compilation_cache

    try:
        return enable_compilation_cache(args.cache_dir)
    except OSError as err:  # an unwritable cache directory is not worth failing for
        print(f"sfm-jax {args.command}: warning: no compilation cache ({err})", file=sys.stderr)
        return None
