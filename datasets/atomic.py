"""Atomic output: write to a temporary file in the target folder, then rename.

A reader never sees a half-written file: either the old content (or nothing) or the
complete new content. ``os.replace`` is atomic on POSIX when source and target are on
the same file system, which holds because the temporary file sits beside the target.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def follow_umask(path: str | Path, directory: bool = False) -> None:
    """Give a temporary file (0600) or folder (0700) the mode a plain ``open`` or ``mkdir``
    would have given it: 0666 or 0777 less the umask, like every other tool."""
    os.chmod(path, (0o777 if directory else 0o666) & ~current_umask())


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", newline: str | None = "\n") -> Iterator[IO]:
    """Open ``path`` for writing through a temporary sibling; rename on success only."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        f = os.fdopen(fd, mode) if "b" in mode else os.fdopen(fd, mode, newline=newline, encoding="utf-8")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        follow_umask(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def check_output_folder(path: str | Path, overwrite: bool = False) -> None:
    """Fail early, with one line, if ``path`` cannot be created as a new output folder."""
    from mono_slam.datasets.errors import DatasetError

    path = Path(path)
    if path.exists() and not overwrite:
        raise DatasetError(path, "output folder already exists (use --force to replace it)")
    check_output_path(path)


def check_output_path(path: str | Path, folder: bool = True) -> None:
    """Fail early, with one line naming ``path``, if it cannot be written: a folder (new or
    existing) to write into, or a file (``folder=False``). Missing parents are fine: the
    writers make them."""
    from mono_slam.datasets.errors import DatasetError

    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        raise DatasetError(path, "exists and is not a folder" if folder else "is a folder, not a file")
    if path.is_dir() and not os.access(path, os.W_OK | os.X_OK):
        raise DatasetError(path, "is not writable")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise DatasetError(parent, "is a file, cannot create an output folder inside it")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DatasetError(parent, "is not writable")


@contextlib.contextmanager
def atomic_directory(path: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder under a temporary name beside ``path``; rename it into place at the end.

    If the body raises (or the process is killed), ``path`` is untouched and the
    temporary folder is removed (or, after a kill, left with a ``.partial`` name that
    says what it is).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    follow_umask(tmp, directory=True)
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
