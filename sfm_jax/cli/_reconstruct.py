"""``sfm-jax reconstruct TRACKS``: load, uniqueness check, factorize, refine, reject outliers, save, plot."""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from pathlib import Path

from ._analyze import _solutions, _uniqueness
from ._common import _check_size, _import_in_background, _load, _result_name, _StepFailed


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

    pred = np.asarray(_project_program()(recon.points, recon.rotations, recon.positions, recon.model))
    scale = np.array([tracks.focal, tracks.focal * tracks.aspect])[None, None, :]
    res = (pred - np.asarray(tracks.normalized(fill=0.0))) * scale
    res = np.where(tracks.mask[..., None], res, 0.0)
    return float(np.sqrt(np.sum(res**2) / (2 * tracks.mask.sum())))


@functools.cache
def _project_program():
    """:func:`sfm_jax.camera.project` as one compiled program (eagerly: one program per operation)."""
    from ..camera import project
    from ..runtime import jit_stored

    return jit_stored(project, static_argnums=3)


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
    weights = None
    if tracks.weights is not None:
        weights = jnp.asarray(np.where(tracks.mask, tracks.weights, 0.0))
    again = "re-" if suffix else ""
    with progress(f"factorize ({args.model}){suffix}", key=f"{again}factorize"):
        recon = factorization.factorize(tn, args.model, mask=mask, weights=weights, throw=False)
        recon = jax.block_until_ready(recon)
    _check_step("factorize", recon, suffix)
    stages = [("factorize", recon)]
    if args.refine:
        from ..refinement import refine

        scale = None if args.loss_scale is None else args.loss_scale / tracks.focal
        with progress(f"refine ({args.method}, {args.loss} loss){suffix}", key=f"{again}refine"):
            refined = refine(
                tn,
                recon,
                mask=mask,
                weights=weights,
                method=args.method,
                loss=args.loss,
                loss_scale=scale,
                throw=False,
            )
            refined = jax.block_until_ready(refined)
        _check_step("refine", refined, suffix)
        stages.append(("refine", refined))
    return stages


def _select_points(recon, keep):
    """``recon`` with only the points where ``keep`` (``(P,)`` bool) is true (also in its mirror).

    Indexing is done in NumPy, so the number kept (which differs from run to run) compiles nothing.
    """
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    def points_of(r):
        return jnp.asarray(np.asarray(r.points)[keep])

    if recon.mirror is not None:
        recon = eqx.tree_at(lambda r: r.mirror, recon, _select_points(recon.mirror, keep))
    return eqx.tree_at(lambda r: r.points, recon, points_of(recon))


def _cmd_reconstruct(args) -> int:
    from ._images import is_images
    from ._images import run as run_images
    from ._outputs import check_out_dir, remove_created

    if is_images([args.tracks, *args.more_images]):  # IMAGES... (sfm_jax/cli/_images.py)
        return run_images(args, [args.tracks, *args.more_images])
    if args.more_images:
        raise ValueError(f"reconstruct takes one tracks file; got {1 + len(args.more_images)} arguments")
    args.loss = args.loss or "squared"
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

    if not args.no_plots:  # matplotlib, imported while the solves run (sfm_jax.cli._common)
        _import_in_background("matplotlib.figure", "matplotlib.backends.backend_agg")
    rounds = 0 if args.no_reject else max(args.reject_rounds, 0)
    n_stages = 2 + (0 if args.no_uniqueness else 1) + (2 if args.refine else 1) * (1 + rounds) + rounds
    progress = _Progress(n_stages, args.quiet)
    lines = []

    with progress("load", announce=False):  # a load error is the only line on stderr
        tracks = _load(args, allow_unknown_focal=True)
        _check_size(tracks, "reconstruct")
    calibration = None
    if tracks.focal is None:
        # One focal length for all frames (principal point fixed) by sj.calibration.estimate_focal: the
        # bundle-adjustment estimate when its first-order standard deviation is below 10 % of it, else the
        # documented fallback; its message says which.
        from ..calibration import estimate_focal

        progress.total += 1
        with progress("self-calibration"):
            est = estimate_focal(tracks)
            tracks = tracks.with_intrinsics(focal=est.focal, principal_point=est.principal_point)
            calibration = est.message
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
    from ..robust import reject_outliers

    # Reject, re-factorize, refine: the paper's loop (section 7.1). Rejected features are *masked* (their
    # observations set to missing), not dropped, so every round solves a problem of the same shape and
    # the loop compiles its solvers once (as sj.reconstruct_robust does); they are left out on saving.
    for k in range(rounds):
        tag = f" {k + 1}" if k else ""  # the first rejection pass is labelled without a number

        with progress(f"reject outliers (factor {args.reject_factor:g})", key=f"reject{tag}"):
            mask = None if bool(used.mask.all()) else jnp.asarray(used.mask)
            tn = used.normalized(fill=0.0)
            rejection = reject_outliers(tn, final, factor=args.reject_factor, mask=mask)
            kept_now = keep & np.asarray(rejection.keep, dtype=bool)
        dropped = np.nonzero(keep & ~kept_now)[0]
        ids = ", ".join(str(int(tracks.point_ids[i])) for i in dropped[:12])
        more = "" if dropped.size <= 12 else f", ... ({dropped.size} in all)"
        if not bool(np.asarray(rejection.applied)):
            lines.append(f"rejection{tag:<2} skipped: the mean reprojection error is zero or not finite")
        else:
            lines.append(
                f"rejection{tag:<2} {dropped.size} of {int(keep.sum())} features over "
                f"{args.reject_factor:g}x the average error (section 7.1)"
                + (f": points {ids}{more}" if dropped.size else "")
            )
        if not dropped.size:  # nothing to re-solve
            progress.total -= (rounds - k) * (2 if args.refine else 1) + rounds - k - 1
            break
        else:
            keep = kept_now
            used = dataclasses.replace(tracks, mask=tracks.mask & keep[None, :])
            if int(keep.sum()) < 4 or int(used.mask.sum(axis=0)[keep].min()) < 2:
                raise _StepFailed(
                    "outlier rejection failed (insufficient_data): it left too few features to re-solve; "
                    "try --no-reject"
                )
            stages = _solve(used, args, progress, f" on the kept features{tag}")
            describe(stages, used, f" on the kept features{tag}")
            final = stages[-1][1]
    if not keep.all():  # the masked-out (rejected) features' points are not determined: leave them out
        final = _select_points(final, keep)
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
            tracks.point_ids[keep],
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
