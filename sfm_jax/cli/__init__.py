"""The ``sfm-jax`` command line (also ``python -m sfm_jax``).

Subcommands:

* ``sfm-jax demo [--out DIR] [--trials N]``: the section-6 comparison of Poelman & Kanade 1997 (table
  printed, PNG and CSV written under DIR).
* ``sfm-jax study fig5|fig6 [--trials N] [--out DIR]``: the paper's Fig. 5 / Fig. 6 studies (PNG + CSV).
* ``sfm-jax analyze TRACKS [--focal F --cx X --cy Y] [--noise-px S]``: the Hu & Ahuja uniqueness report.
* ``sfm-jax reconstruct TRACKS [--model M] [--refine] [--focal F --cx X --cy Y] [--out DIR]``: load ->
  uniqueness check -> factorize -> (refine) -> outlier rejection (section 7.1) -> save (NPZ, JSON, PLY)
  and plots (top and side views with the camera path; rotation angles per frame, like Fig. 9).

Tracks files: see :mod:`sfm_jax.io` (CSV ``frame,point,u,v[,weight]``, NPZ, measurement-matrix text), in
pixels; the intrinsics come from the options or a JSON sidecar next to the file.

Errors are one line on stderr (``sfm-jax <command>: error: ...``) and exit code 2. The command line runs
JAX in float64 (``jax_enable_x64``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["main", "build_parser"]

MODELS = ("orthographic", "scaled_orthographic", "paraperspective")


class _CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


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
        help="focal length in pixels (overrides the JSON sidecar <TRACKS stem>.json)",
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
        default=1.0,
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
    return parser


def main(argv=None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors (exit code 2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    import jax

    jax.config.update("jax_enable_x64", True)
    try:
        _compilation_cache(args)
        return int(args.func(args) or 0)
    except (_CLIError, ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as err:
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"sfm-jax {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sfm-jax {args.command}: interrupted", file=sys.stderr)
        return 130


def _compilation_cache(args):
    """Turn on the persistent compilation cache (sfm_jax.refine.enable_compilation_cache) unless disabled."""
    import os

    if args.no_cache or os.environ.get("SFM_JAX_NO_CACHE", "") not in ("", "0"):
        return None
    from ..refine import enable_compilation_cache

    try:
        return enable_compilation_cache(args.cache_dir)
    except OSError as err:  # an unwritable cache directory is not worth failing for
        print(f"sfm-jax {args.command}: warning: no compilation cache ({err})", file=sys.stderr)
        return None


# --------------------------------------------------------------------------------------------------
# demo, study
# --------------------------------------------------------------------------------------------------


def _cmd_demo(args) -> int:
    from .. import studies

    kwargs = {} if args.trials is None else {"trials": args.trials}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = studies.demo(out, **kwargs)
    print(text)
    return 0


def _cmd_study(args) -> int:
    from .. import plotting, studies

    kwargs = {} if args.trials is None else {"trials": args.trials}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = getattr(studies, args.figure)(**kwargs)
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
    tracks = load_tracks(
        args.tracks,
        focal=args.focal,
        principal_point=pp,
        aspect=args.aspect,
        format=args.format,
        missing=args.missing,
    )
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


def _uniqueness(tracks, noise_px):
    """Run sfm_jax.uniqueness.analyze on the complete block; returns (report or None, note)."""
    from .. import uniqueness

    sub, count = _complete_block(tracks)
    if count < 4:
        return None, f"not checked: only {count} points are seen in every frame (4 needed)"
    noise = noise_px / tracks.focal
    report = uniqueness.analyze(sub, noise=noise)
    note = "" if count == tracks.num_points else f" (on the {count} points seen in every frame)"
    return report, note


def _cmd_analyze(args) -> int:
    tracks = _load(args)
    report, note = _uniqueness(tracks, args.noise_px)
    print(
        f"{args.tracks}: {tracks.num_frames} frames x {tracks.num_points} points, "
        f"{100 * tracks.missing_fraction:.1f}% missing"
    )
    if report is None:
        print(f"uniqueness: {note}")
        return 0
    if note:
        print(f"uniqueness analysis{note}:")
    print(report.summary())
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
    from .._results import RESULTS

    return list(RESULTS._name_to_item)[int(result._value)]


def _solve(tracks, args, progress, suffix=""):
    """Factorize (and refine) ``tracks``; returns [(stage, Reconstruction), ...]."""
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
    stages = [("factorize", recon)]
    if args.refine:
        from .. import refine as refine_mod

        scale = None if args.loss_scale is None else args.loss_scale / tracks.focal
        with progress(f"refine ({args.method}, {args.loss} loss){suffix}", key=f"{again}refine"):
            refined = refine_mod.refine(
                tn, recon, mask=mask, method=args.method, loss=args.loss, loss_scale=scale, throw=False
            )
            refined = jax.block_until_ready(refined)
        stages.append(("refine", refined))
    return stages


def _cmd_reconstruct(args) -> int:
    import jax.numpy as jnp
    import numpy as np

    from .. import io as sio

    n_stages = (
        2
        + (0 if args.no_uniqueness else 1)
        + (2 if args.refine else 1) * (1 if args.no_reject else 2)
        + (0 if args.no_reject else 1)
    )
    progress = _Progress(n_stages, args.quiet)
    lines = []
    out = Path(args.out) if args.out else Path("out") / Path(args.tracks).stem

    with progress("load", announce=False):  # a load error is the only line on stderr
        tracks = _load(args, allow_unknown_focal=True)
    calibration = None
    if tracks.focal is None:  # issue 15: estimate one shared focal length (sfm_jax/cli/_calibrate.py)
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
            count = getattr(report, "num_solutions", "?")
            lines.append(f"uniqueness  case {report.case!r}, {count} solution(s){note}")
            if report.case != "general":
                print(
                    f"sfm-jax reconstruct: warning: the data do not determine shape and motion (case "
                    f"{report.case!r}); the reconstruction is one of several",
                    file=sys.stderr,
                )

    def describe(stages, used, label=""):
        for name, r in stages:
            lines.append(
                f"{name:<11} {r.model}{label}: RMS reprojection error {_rms_px(used, r):.3f} px per "
                f"coordinate (result: {_result_name(r.result)})"
            )

    stages = _solve(tracks, args, progress)
    describe(stages, tracks)
    final, used, keep = stages[-1][1], tracks, np.ones(tracks.num_points, dtype=bool)
    if not args.no_reject:
        from .. import refine as refine_mod

        with progress(f"reject outliers (factor {args.reject_factor:g})", key="reject"):
            mask = None if bool(tracks.mask.all()) else jnp.asarray(tracks.mask)
            rejection = refine_mod.reject_outliers(
                tracks.normalized(fill=0.0), final, factor=args.reject_factor, mask=mask
            )
            keep = np.asarray(rejection.keep, dtype=bool)
        dropped = np.nonzero(~keep)[0]
        ids = ", ".join(str(int(tracks.point_ids[i])) for i in dropped[:12])
        more = "" if dropped.size <= 12 else f", ... ({dropped.size} in all)"
        lines.append(
            f"rejection   {dropped.size} of {tracks.num_points} features over {args.reject_factor:g}x the "
            f"average error (section 7.1)" + (f": points {ids}{more}" if dropped.size else "")
        )
        if not dropped.size:  # nothing to re-solve
            progress.total -= 2 if args.refine else 1
        else:
            used = tracks.select(points=keep)
            if int(used.mask.sum(axis=0).min()) < 2 or used.num_points < 4:
                raise _CLIError("outlier rejection left too few features to re-solve; try --no-reject")
            stages = _solve(used, args, progress, " on the kept features")
            describe(stages, used, " on the kept features")
            final = stages[-1][1]
    if not np.all(np.isfinite(np.asarray(final.points))):
        raise _CLIError(f"the reconstruction is not finite (result: {_result_name(final.result)})")

    with progress("save"):
        out.mkdir(parents=True, exist_ok=True)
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
    times = ", ".join(f"{k} {v:.2f}" for k, v in progress.times.items())
    lines.append(f"time (s)    {times} (first calls include JIT compilation)")
    lines.append(f"wrote       {', '.join(str(p) for p in written)}")
    text = "\n".join(lines)
    (out / "report.txt").write_text(text + "\n")
    print(text)
    return 0
