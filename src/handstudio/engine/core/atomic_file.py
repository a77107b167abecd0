"""Atomic file writes: every file HandStudio writes (models, projects, results, recordings,
exports, reports) goes through atomic_write, so a crash or a full disk mid-write leaves the
previous file intact, never a truncated one.

Temp files are named ".NAME.PID.XXXX.tmp" beside the target. A process killed mid-write
(SIGKILL, power loss) leaves its temp file behind; the next atomic_write of the same target
removes every such file whose process is gone (stale_temps), so kills never pile up files.

check_outputs(outputs, inputs) is what a command calls before any work: each output is
writable (a temp file is made and removed in its folder) and is none of the command's
inputs (compared by resolved path and by inode, so links and other spellings count).

STOP_HOOK (tests only; None in use): (n_bytes, pause). While it is set, every atomic_write
passes write() a handle that, once n_bytes have gone to the temp file, flushes them to the
OS and calls pause(temp_path) before writing on; tests/engine/test_kill_during_save.py's
child process blocks in pause, so its SIGKILL lands half way through a write every time.
"""
from __future__ import annotations

import glob
import io
import os
import re
import stat
import tempfile
import threading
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
    remove_stale_temps(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=parent)
    except OSError as exc:
        raise HandStudioError(f"{path}: cannot write here ({exc.strerror or exc})") from None
    with _LOCK:
        _ACTIVE.add(os.path.abspath(tmp))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            hook = STOP_HOOK
            write(fh if hook is None else _StoppingFile(fh, hook[0], hook[1], tmp))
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
    finally:
        with _LOCK:
            _ACTIVE.discard(os.path.abspath(tmp))
    try:                                   # make the rename durable (POSIX)
        dfd = os.open(parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


_LOCK = threading.Lock()
_ACTIVE: set = set()          # this process's temp files being written (absolute paths)
STOP_HOOK = None              # tests only: (n_bytes, pause(temp_path)); module docstring


class _StoppingFile:
    """The temp file's handle under STOP_HOOK: writes go through; the one that crosses
    n_bytes writes up to it, flushes, calls pause(tmp), then writes the rest. No fileno(),
    so writers that would write to the descriptor directly (Pillow) go through write()."""

    def __init__(self, fh, n_bytes: int, pause, tmp: str):
        self._fh, self._left, self._pause, self._tmp = fh, int(n_bytes), pause, tmp

    def write(self, data) -> int:
        b = memoryview(data)
        if b.ndim != 1 or b.itemsize != 1:
            b = b.cast("B")
        n = b.nbytes
        if self._left is None or n < self._left:
            if self._left is not None:
                self._left -= n
            return self._fh.write(b)
        k, self._left = self._left, None
        self._fh.write(b[:k])
        self._fh.flush()
        self._pause(self._tmp)
        self._fh.write(b[k:])
        return n

    def fileno(self):
        raise io.UnsupportedOperation("fileno")

    def __getattr__(self, name):
        return getattr(self._fh, name)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True               # someone else's live process
    return True


def stale_temps(path) -> list:
    """Temp files of atomic_write(path) left by processes that no longer run (and by this
    process's earlier, failed writes that could not remove theirs)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    pattern = os.path.join(glob.escape(str(parent)), glob.escape("." + path.name) + ".*.tmp")
    rx = re.compile(re.escape("." + path.name) + r"\.(\d+)\.[^/]*\.tmp$")
    out = []
    for cand in glob.glob(pattern):
        m = rx.match(os.path.basename(cand))
        if not m:
            continue
        pid = int(m.group(1))
        with _LOCK:
            busy = os.path.abspath(cand) in _ACTIVE
        if busy or (pid != os.getpid() and _pid_alive(pid)):
            continue
        try:
            if not stat.S_ISREG(os.lstat(cand).st_mode):
                continue
        except OSError:
            continue
        out.append(Path(cand))
    return out


def remove_stale_temps(path) -> int:
    """Remove stale_temps(path); returns how many were removed (errors ignored)."""
    n = 0
    for cand in stale_temps(path):
        try:
            os.unlink(cand)
            n += 1
        except OSError:
            pass
    return n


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
    if existing.is_dir():
        _probe(existing, path)
    if not folder and path.exists() and not path.is_file():
        raise HandStudioError(f"{path}: is not a regular file; refusing to write over it")
    return path


def _probe(folder: Path, path: Path) -> None:
    """Make and remove a temp file in `folder` (the only honest writability test: it also
    catches read-only mounts and ACLs that os.access misses)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".handstudio-probe.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise HandStudioError(f"{path}: cannot write in {folder} ({exc.strerror or exc})") from None
    os.close(fd)
    try:
        os.unlink(tmp)
    except OSError:
        pass


def _identity(p: Path):
    """(resolved path, (st_dev, st_ino) or None)."""
    try:
        real = Path(os.path.realpath(p))
    except (OSError, ValueError):
        real = Path(os.path.abspath(p))
    try:
        st = os.stat(p)
        ino = (st.st_dev, st.st_ino)
    except OSError:
        ino = None
    return real, ino


def check_outputs(outputs, inputs=(), make_parents: bool = False) -> list:
    """Check, before any work, the files a command will write.

    outputs : iterable of paths, or of (path, {"make_parents": bool, "folder": bool,
              "label": str}) pairs
    inputs  : paths the command reads (files or folders); an output may not be one of
              them (same resolved path or same inode), may not be an existing file inside
              an input folder, and two outputs may not be the same file.
    Each output must be writable (check_writable). Returns the outputs as Paths.
    """
    ins = []
    for p in inputs:
        if p is None:
            continue
        p = Path(p)
        real, ino = _identity(p)
        ins.append((p, real, ino, p.is_dir()))
    done, out = [], []
    for item in outputs:
        opts = {}
        if isinstance(item, tuple):
            item, opts = item
        if item is None:
            continue
        path = Path(item)
        label = opts.get("label", "")
        folder = bool(opts.get("folder", False))
        check_writable(path, make_parents=opts.get("make_parents", make_parents), folder=folder)
        real, ino = _identity(path)
        what = f"{label} {path}".strip()
        for p, preal, pino, pdir in ins:
            same = real == preal or (ino is not None and ino == pino)
            if same:
                raise HandStudioError(f"{path}: is one of this command's inputs ({p}); "
                                      f"choose another {label or 'output'}")
            if pdir and not folder and ino is not None and _inside(real, preal):
                raise HandStudioError(f"{path}: is a file inside the input folder {p}; "
                                      f"choose another {label or 'output'}")
        for q, qreal, qino in done:
            if real == qreal or (ino is not None and ino == qino):
                raise HandStudioError(f"{what}: names the same file as {q}")
        done.append((path, real, ino))
        out.append(path)
    return out


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.relative_to(parent)
        return child != parent
    except ValueError:
        return False


def atomic_write_bytes(path, data: bytes, make_parents: bool = False) -> Path:
    """Write bytes to `path` atomically (see atomic_write)."""
    return atomic_write(path, lambda fh: fh.write(data), make_parents)
