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
import time
from pathlib import Path

from .._checks import MODELS_AFFINE as MODELS

__all__ = ["main", "build_parser"]


class _CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


class _StepFailed(Exception):
    """A pipeline step failed hard: printed as one line, exit code 1."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr and exit code 2."""

    def error(self, message):  # noqa: D102
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer; got {text!r}")
    return value


def _positive_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number; got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number; got {text!r}")
    return value


def _nonneg_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number >= 0; got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number >= 0; got {text!r}")
    return value


def _finite_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number; got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be finite; got {text!r}")
    return value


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


def build_parser() -> argparse.ArgumentParser:
    """The ``sfm-jax`` argument parser (every option documented in ``--help``)."""
    from .. import __version__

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
        default="squared",
        help="refiner loss on the reprojection residuals (default: squared)",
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
        "(default 2; see sfm_jax.pipeline.reconstruct_robust)",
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

    from ._track import add_parser as _add_track  # sfm-jax track IMAGES... --out DIR (issue 13)

    _add_track(sub, _positive_int, _positive_float, _add_cache_options)
    return parser


def main(argv=None) -> int:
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
    except (
        _CLIError, OutDirError, ValueError, FileNotFoundError, IsADirectoryError, PermissionError
    ) as err:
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


# --------------------------------------------------------------------------------------------------
# demo, study
# --------------------------------------------------------------------------------------------------


def _add_distributed_option(p):
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first, for one process per host or GPU (SLURM and Open MPI "
        "are detected; elsewhere set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID): the "
        "trials spread over every process's devices and only process 0 prints and writes files",
    )


def _distributed(args) -> bool:
    """Initialise jax.distributed if asked; True on the process that prints and writes (process 0)."""
    import jax

    if getattr(args, "distributed", False):
        jax.distributed.initialize()
    return jax.process_index() == 0


def _cmd_demo(args) -> int:
    from .. import plotting, studies
    from ._outputs import check_out_dir

    writer = _distributed(args)
    kwargs = {} if args.trials is None else {"trials": args.trials}
    out = Path(args.out)
    if writer:
        check_out_dir(out)
    text = studies.demo(out, plot=plotting.fig5, **kwargs)
    if writer:
        print(text)
    return 0


def _cmd_study(args) -> int:
    from .. import plotting, studies
    from ._outputs import check_out_dir

    writer = _distributed(args)
    kwargs = {} if args.trials is None else {"trials": args.trials}
    out = Path(args.out)
    if writer:
        check_out_dir(out)  # before any compute
    table = getattr(studies, args.figure)(**kwargs)
    if not writer:
        return 0
    png = out / f"{args.figure}.png"
    csv = out / f"{args.figure}.csv"
    getattr(plotting, args.figure)(table, png)
    table.to_csv(csv)
    print(f"wrote {png}")
    print(f"wrote {csv}")
    return 0


# --------------------------------------------------------------------------------------------------
# analyze, reconstruct
# --------------------------------------------------------------------------------------------------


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


class _Progress:
    """Per-stage progress lines on stderr: '[k/n] stage ... done in t s'."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.k, self.quiet = total, 0, quiet
        self.times: dict[str, float] = {}

    def __call__(self, name: str, announce: bool = True, key: str | None = None):
        return _Stage(self, name, announce, key or name)


class _Stage:
    """One stage: '[k/n] name ...' when it starts (if ``announce``), its time when it ends."""

    def __init__(self, progress, name, announce, key):
        self.progress, self.name, self.announce, self.key = progress, name, announce, key

    def __enter__(self):
        p = self.progress
        p.k += 1
        self.k = p.k
        if not p.quiet and self.announce:
            print(f"[{p.k}/{p.total}] {self.name} ...", file=sys.stderr, flush=True)
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        p = self.progress
        dt = time.perf_counter() - self.t0
        p.times[self.key] = p.times.get(self.key, 0.0) + dt
        if not p.quiet and exc[0] is None:
            head = "      " if self.announce else f"[{self.k}/{p.total}] "
            print(f"{head}{self.name}: {dt:.2f} s", file=sys.stderr, flush=True)
        return False


def _rms_px(tracks, recon) -> float:
    """RMS reprojection error per image coordinate, in pixels, over the observed entries of ``tracks``.

    The reconstruction is reprojected with its own model (:func:`sfm_jax.camera.project`).
    """
    import numpy as np

    from ..camera import project

    pred = np.asarray(project(recon.points, recon.rotations, recon.positions, recon.model))
    scale = np.array([tracks.focal, tracks.focal * tracks.aspect])[None, None, :]
    res = (pred - np.asarray(tracks.normalized(fill=0.0))) * scale
    res = np.where(tracks.mask[..., None], res, 0.0)
    return float(np.sqrt(np.sum(res**2) / (2 * tracks.mask.sum())))


def _result_name(result) -> str:
    from .._results import result_name

    return str(result_name(result))


_HINTS = {
    ("factorize", "degenerate"): "every point is at (nearly) the same image position in each frame",
    ("refine", "collapsed"): "the refined points project onto one image point, or the cameras do not move",
}


def _check_step(step: str, recon, suffix: str = "") -> None:
    """Stop on a hard failure (exit code 1); warn on a soft one."""
    from .._results import RESULTS, is_hard_failure

    name = _result_name(recon.result)
    if name == "successful":
        return
    message = " ".join(RESULTS._index_to_message[int(recon.result._value)].split())
    if (step, name) in _HINTS:
        message = f"{_HINTS[step, name]}. {message}"
    if bool(is_hard_failure(recon.result)):
        raise _StepFailed(f"{step}{suffix} failed ({name}): {message}")
    print(f"sfm-jax reconstruct: warning: {step}{suffix}: {name}: {message}", file=sys.stderr)


def _solve(tracks, args, progress, suffix=""):
    """Factorize (and refine) ``tracks``; returns [(stage, Reconstruction), ...].

    Raises:
        _StepFailed: when a step fails hard (checked after each step, so refine never starts from a hard
            failure).
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .. import factorization

    tn = tracks.normalized(fill=0.0)
    mask = None if bool(tracks.mask.all()) else jnp.asarray(tracks.mask)
    kw = {} if mask is None else {"mask": mask}
    if tracks.weights is not None:
        kw["weights"] = jnp.asarray(np.where(tracks.mask, tracks.weights, 0.0))
    again = "re-" if suffix else ""
    with progress(f"factorize ({args.model}){suffix}", key=f"{again}factorize"):
        recon = jax.block_until_ready(factorization.factorize(tn, args.model, throw=False, **kw))
    _check_step("factorize", recon, suffix)
    stages = [("factorize", recon)]
    if args.refine:
        from ..refinement import refine

        scale = None if args.loss_scale is None else args.loss_scale / tracks.focal
        with progress(f"refine ({args.method}, {args.loss} loss){suffix}", key=f"{again}refine"):
            refined = refine(
                tn, recon, mask=mask, method=args.method, loss=args.loss, loss_scale=scale, throw=False
            )
            refined = jax.block_until_ready(refined)
        _check_step("refine", refined, suffix)
        stages.append(("refine", refined))
    return stages


def _check_size(tracks, command: str):
    if tracks.num_frames < 3 or tracks.num_points < 4:
        raise _CLIError(
            f"{tracks.source}: {tracks.num_frames} frames x {tracks.num_points} points: {command} needs at "
            "least 3 frames and 4 points"
        )


def _cmd_reconstruct(args) -> int:
    from ._outputs import check_out_dir, remove_created

    out = Path(args.out) if args.out else Path("out") / Path(args.tracks).stem
    created = check_out_dir(out)  # before any compute
    try:
        return _reconstruct(args, out)
    except BaseException:
        remove_created(created)  # only the directories this run made, if still empty
        raise


def _reconstruct(args, out: Path) -> int:
    import jax.numpy as jnp
    import numpy as np

    from .. import io as sio
    from ._outputs import remove_stale

    rounds = 0 if args.no_reject else max(args.reject_rounds, 0)
    n_stages = 2 + (0 if args.no_uniqueness else 1) + (2 if args.refine else 1) * (1 + rounds) + rounds
    progress = _Progress(n_stages, args.quiet)
    lines = []

    with progress("load", announce=False):  # a load error is the only line on stderr
        tracks = _load(args, allow_unknown_focal=True)
        _check_size(tracks, "reconstruct")
    calibration = None
    if tracks.focal is None:  # estimate one shared focal length (sfm_jax/cli/_calibrate.py)
        from ._calibrate import self_calibrate

        progress.total += 1
        with progress("self-calibration"):
            tracks, calibration = self_calibrate(tracks)
    lines.append(
        f"tracks      {args.tracks}: {tracks.num_frames} frames x {tracks.num_points} points, "
        f"{int(tracks.mask.sum())} observations, {100 * tracks.missing_fraction:.1f}% missing"
        + (", with confidence weights" if tracks.weights is not None else "")
    )
    pp = tracks.principal_point
    lines.append(
        f"intrinsics  focal {tracks.focal:g} px, principal point ({pp[0]:g}, {pp[1]:g}), "
        f"aspect {tracks.aspect:g}"
    )
    if calibration is not None:
        lines.append(f"calibration {calibration}")

    if not args.no_uniqueness:
        with progress("uniqueness"):
            try:
                report, note = _uniqueness(tracks, args.noise_px)
            except ValueError as err:
                report, note = None, f"not checked: {' '.join(str(err).split())}"
        if report is None:
            lines.append(f"uniqueness  {note}")
        else:
            lines.append(f"uniqueness  case {report.case!r}, {_solutions(report)}{note}")
            if report.case != "general":
                print(
                    f"sfm-jax reconstruct: warning: the data do not determine shape and motion (case "
                    f"{report.case!r}); the reconstruction is one of several",
                    file=sys.stderr,
                )

    def describe(stages, used, label=""):
        previous = None
        for name, r in stages:
            code = _result_name(r.result)
            status = code if code == "successful" else f"{code}, a warning"
            if name == "refine" and previous not in (None, "successful"):
                status += f"; {'recovered' if code == 'successful' else 'not recovered'} from {previous}"
            lines.append(
                f"{name:<11} {r.model}{label}: RMS reprojection error {_rms_px(used, r):.3f} px per "
                f"coordinate (result: {status})"
            )
            previous = code

    stages = _solve(tracks, args, progress)
    describe(stages, tracks)
    final, used, keep = stages[-1][1], tracks, np.ones(tracks.num_points, dtype=bool)
    from ..outliers import reject_outliers

    for k in range(rounds):  # reject, re-factorize, refine: the paper's loop (section 7.1)
        tag = f" {k + 1}" if k else ""  # round 1 reads as before

        with progress(f"reject outliers (factor {args.reject_factor:g})", key=f"reject{tag}"):
            mask = None if bool(used.mask.all()) else jnp.asarray(used.mask)
            tn = used.normalized(fill=0.0)
            rejection = reject_outliers(tn, final, factor=args.reject_factor, mask=mask)
            keep = np.asarray(rejection.keep, dtype=bool)
        dropped = np.nonzero(~keep)[0]
        ids = ", ".join(str(int(used.point_ids[i])) for i in dropped[:12])
        more = "" if dropped.size <= 12 else f", ... ({dropped.size} in all)"
        if not bool(np.asarray(rejection.applied)):
            lines.append(f"rejection{tag:<2} skipped: the mean reprojection error is zero or not finite")
        else:
            lines.append(
                f"rejection{tag:<2} {dropped.size} of {used.num_points} features over "
                f"{args.reject_factor:g}x the average error (section 7.1)"
                + (f": points {ids}{more}" if dropped.size else "")
            )
        if not dropped.size:  # nothing to re-solve
            progress.total -= (rounds - k) * (2 if args.refine else 1) + rounds - k - 1
            break
        else:
            used = used.select(points=keep)
            if int(used.mask.sum(axis=0).min()) < 2 or used.num_points < 4:
                raise _StepFailed(
                    "outlier rejection failed (insufficient_data): it left too few features to re-solve; "
                    "try --no-reject"
                )
            stages = _solve(used, args, progress, f" on the kept features{tag}")
            describe(stages, used, f" on the kept features{tag}")
            final = stages[-1][1]
    if not np.all(np.isfinite(np.asarray(final.points))):
        raise _StepFailed(f"{stages[-1][0]} failed (nonfinite): the reconstruction is not finite")

    with progress("save"):
        written = [
            sio.save_reconstruction(out / "reconstruction.npz", final),
            sio.save_reconstruction(out / "reconstruction.json", final),
            sio.save_ply(out / "points.ply", final),
        ]
        np.savetxt(
            out / "kept_points.txt",
            used.point_ids,
            fmt="%d",
            header="point ids of the reconstruction's points, in order (rejected features left out)",
        )
        written.append(out / "kept_points.txt")
        if not args.no_plots:
            from ..plotting import _reconstruction as plots

            title = f"{Path(args.tracks).name}: {final.model}"
            plots.plot_views(final, out / "views.png", title=title)
            plots.plot_rotation_angles({final.model: final}, out / "rotations.png", title=title)
            written += [out / "views.png", out / "rotations.png"]
        written.append(out / "report.txt")
        removed = remove_stale(out, written)
    times = ", ".join(f"{k} {v:.2f}" for k, v in progress.times.items())
    lines.append(f"time (s)    {times} (first calls include JIT compilation)")
    lines.append(f"wrote       {', '.join(str(p) for p in written)}")
    if removed:
        lines.append(f"removed     {', '.join(removed)}: stale, from an earlier run into {out}")
    text = "\n".join(lines)
    (out / "report.txt").write_text(text + "\n")
    print(text)
    return 0
