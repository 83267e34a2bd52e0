"""File-level helpers of :mod:`sfm_jax.io`: one ``ValueError`` naming the file, text decoding, modes.

* :func:`file_errors` makes every reader's contract hold: an input gives a valid object or one
  ``ValueError`` whose message starts with the file name (missing files and directories keep their
  ``FileNotFoundError`` / ``IsADirectoryError``), never another exception.
* :func:`read_text` decodes UTF-8 and says "not a text file" (naming PNG images) instead of ``'utf-8'
  codec can't decode byte 0x89``.
* :func:`umask_mode` gives written files the mode ``open()`` would (``mkstemp`` makes them 0600).
* :func:`atomic_write_text` / :func:`atomic_write_npz`: a failed save leaves no half-written file.
"""

from __future__ import annotations

import functools
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Concatenate, ParamSpec, TypeVar

import numpy as np

_SIGNATURES = {
    b"\x89PNG": "a PNG image",
    b"\xff\xd8\xff": "a JPEG image",
    b"PK\x03\x04": "a ZIP archive (an .npz? pass --format npz / format='npz')",
    b"GIF8": "a GIF image",
    b"%PDF": "a PDF document",
}


def require_file(path: Path) -> None:
    """Raise ``IsADirectoryError`` / ``FileNotFoundError`` naming ``path`` unless it is a regular file."""
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, not a file")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file")


def read_text(path: Path) -> str:
    """The file's text (UTF-8, a BOM dropped); ``ValueError`` naming the file when it is not text."""
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        kind = next((name for sig, name in _SIGNATURES.items() if data.startswith(sig)), None)
        what = (
            f"it looks like {kind}"
            if kind
            else f"byte 0x{data[err.start]:02x} at offset {err.start} is not UTF-8"
        )
        raise ValueError(f"{path}: not a text file ({what})") from None


_A = TypeVar("_A")
_P = ParamSpec("_P")
_R = TypeVar("_R")


def file_errors(fn: Callable[Concatenate[_A, _P], _R]) -> Callable[Concatenate[_A, _P], _R]:
    """Decorate a reader ``fn(path, ...)``: any error becomes one ``ValueError`` starting with the path.

    Missing files, directories and permission errors keep their own exception types.
    """

    @functools.wraps(fn)
    def wrapper(path: _A, *args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            return fn(path, *args, **kwargs)
        except (FileNotFoundError, IsADirectoryError, PermissionError, KeyboardInterrupt, MemoryError):
            raise
        except ValueError as err:
            text = str(err)
            if text.startswith(str(path)) or text.startswith("`"):  # named, or an argument error
                raise
            raise ValueError(f"{path}: {text}") from None
        except Exception as err:  # noqa: BLE001 - the reader's contract: ValueError naming the file
            detail = str(err) or type(err).__name__
            raise ValueError(f"{path}: not a readable file ({type(err).__name__}: {detail})") from None

    return wrapper


def umask_mode() -> int:
    """The mode a new file gets from ``open()``: ``0o666`` less the process umask."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


# --------------------------------------------------------------------------------------------------
# Atomic writes: a failed save leaves no half-written file
# --------------------------------------------------------------------------------------------------


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, umask_mode())  # mkstemp makes 0600; other outputs follow the umask
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_npz(path: Path, arrays: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_files(files: dict[Path, bytes]) -> None:
    """Write several files together: all are written to temporary files first, then renamed.

    A failure while writing leaves every target untouched and no temporary file behind; the renames come
    last, one after the other (each atomic).
    """
    tmps: list[tuple[str, Path]] = []
    try:
        for path, data in files.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            tmps.append((tmp, path))
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.chmod(tmp, umask_mode())
        for tmp, path in tmps:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in tmps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise
