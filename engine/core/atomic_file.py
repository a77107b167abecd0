"""Atomic file writes: every file HandStudio writes (models, projects, results, recordings,
exports, reports) goes through atomic_write, so a crash or a full disk mid-write leaves the
previous file intact, never a truncated one."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from handstudio.engine.core.errors import HandStudioError


def atomic_write(path, write, make_parents: bool = False) -> Path:
    """Call write(fh) on a temp file beside `path`, fsync, then os.replace it over `path`.

    The file gets the usual mode (0666 & ~umask; mkstemp alone would make it 0600). A
    failure at any point removes the temp file and leaves `path` as it was. The parent
    folder must exist unless make_parents; `path` must not be a folder. OS errors become
    HandStudioError naming the file; other exceptions from write() propagate unchanged.
    """
    path = Path(path)
    if path.is_dir():
        raise HandStudioError(f"{path}: is a folder; give a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if make_parents:
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HandStudioError(f"{path}: cannot create the folder {parent} "
                                  f"({exc.strerror or exc})") from None
    if not parent.is_dir():
        raise HandStudioError(f"{path}: the folder {parent} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=parent)
    except OSError as exc:
        raise HandStudioError(f"{path}: cannot write here ({exc.strerror or exc})") from None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise HandStudioError(f"{path}: cannot write ({exc.strerror or exc})") from None
        raise
    try:                                   # make the rename durable (POSIX)
        dfd = os.open(parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def check_writable(path, make_parents: bool = False, folder: bool = False) -> Path:
    """Refuse, before any work, an output path atomic_write(path, ..., make_parents) would
    fail on: `path` is a folder, its folder is missing (unless make_parents), or a file
    stands where a folder should be. folder=True: `path` is an output folder (made with its
    parents), refused where a file stands at it or above it. Creates nothing; returns `path`
    as a Path."""
    path = Path(path)
    if folder:
        if path.exists() and not path.is_dir():
            raise HandStudioError(f"{path}: exists and is not a folder (the output is a folder)")
        parent, make_parents = path, True
    elif path.is_dir():
        raise HandStudioError(f"{path}: is a folder; give a file name")
    else:
        parent = path.parent if str(path.parent) else Path(".")
    existing = parent
    while not existing.exists():
        if not make_parents:
            raise HandStudioError(f"{path}: the folder {parent} does not exist")
        if existing.parent == existing:
            break
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise HandStudioError(f"{path}: {existing} is not a folder")
    return path


def atomic_write_bytes(path, data: bytes, make_parents: bool = False) -> Path:
    """Write bytes to `path` atomically (see atomic_write)."""
    return atomic_write(path, lambda fh: fh.write(data), make_parents)
