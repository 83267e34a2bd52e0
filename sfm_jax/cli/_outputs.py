"""The ``--out`` directory of the command line: checked before any compute, stale outputs cleared."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

#: Every file ``sfm-jax reconstruct`` may write under ``--out``.
RECONSTRUCT_OUTPUTS = (
    "reconstruction.npz",
    "reconstruction.json",
    "points.ply",
    "kept_points.txt",
    "views.png",
    "rotations.png",
    "report.txt",
)


class OutDirError(Exception):
    """``--out`` cannot hold the outputs: a one-line message naming ``--out``."""


def check_out_dir(out: Path, option: str = "--out") -> list[Path]:
    """Make sure ``out`` is (or can be made) a writable directory, before any compute.

    Creates the missing directories and writes and deletes a probe file, so that every reason the save
    would fail (a path through a file, a name over the file system's limit, no permission, a read-only
    file system) is found now.

    Returns:
        The directories created (deepest last), for :func:`remove_created` when the run fails.

    Raises:
        OutDirError: naming ``option`` and the reason.
    """
    out = Path(out)
    limit = _name_max(out)
    for part in out.parts:
        if len(os.fsencode(part)) > limit:
            raise OutDirError(
                f"{option} {_short(out)}: the name {_short(Path(part))} is longer than {limit} bytes"
            )
    probe = out
    while not _exists(probe) and probe != probe.parent:
        probe = probe.parent
    if _exists(probe) and not probe.is_dir():
        what = "is" if probe == out else f"goes through {probe}, which is"
        raise OutDirError(f"{option} {_short(out)}: {what} a file, not a directory")
    missing = []
    p = out
    while not _exists(p) and p != p.parent:
        missing.append(p)
        p = p.parent
    created = []
    try:
        for d in reversed(missing):
            d.mkdir()
            created.append(d)
        fd, tmp = tempfile.mkstemp(dir=out, prefix=".sfm_jax_write_test.")
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        remove_created(created)
        reason = err.strerror or type(err).__name__
        raise OutDirError(f"{option} {_short(out)}: cannot write there ({reason})") from None
    return created


def remove_created(created: list[Path]) -> None:
    """Remove the directories :func:`check_out_dir` created, if they are still empty."""
    for d in reversed(created):
        try:
            d.rmdir()
        except OSError:
            break


def remove_stale(out: Path, written: list[Path], candidates=RECONSTRUCT_OUTPUTS) -> list[str]:
    """Delete the outputs of an earlier run that this run did not write; returns their names."""
    keep = {Path(p).name for p in written}
    removed = []
    for name in candidates:
        path = Path(out) / name
        if name not in keep and path.is_file():
            path.unlink()
            removed.append(name)
    return removed


def _exists(path: Path) -> bool:
    try:
        os.stat(path)
    except OSError:  # missing, through a file, a name too long, ...
        return False
    return True


def _name_max(path: Path) -> int:
    probe = Path(path)
    while not _exists(probe) and probe != probe.parent:
        probe = probe.parent
    try:
        return int(os.pathconf(probe if probe.is_dir() else probe.parent, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _short(path: Path) -> str:
    text = str(path)
    return text if len(text) <= 80 else text[:40] + "..." + text[-20:]
