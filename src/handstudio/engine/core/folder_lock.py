"""One run at a time in a results folder: a lock file naming who holds it.

    with folder_lock("results", "the dataset fit") as lock:
        ...                        # lock.note: None, or the line saying a stale lock was taken

FOLDER/.handstudio.lock is created with O_CREAT | O_EXCL (atomic: of two runs starting at
once, exactly one creates it) and holds JSON {"pid", "host", "started", "what", "token"}.
A second run finds it and raises HandStudioError saying who holds it (process, host, start
time, what it runs), so two runs never fit, evaluate and write the same results twice. The
lock is removed when the holder leaves the `with` block (also on errors and Ctrl-C). A
process killed outright (SIGKILL, a crash, power loss) leaves its lock behind: a lock
whose process ran on this host and is gone is stale, and the next run takes it over and
says so (lock.note). A lock of another host is never taken over (its process cannot be
checked from here); the message says to remove the file if that run is over.

Nested locks of one folder in one process (a command holding it around the engine call
that takes it too) are one lock, released by the outermost.
"""
from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path

from handstudio.engine.core.errors import HandStudioError

LOCK_NAME = ".handstudio.lock"
MAX_LOCK_BYTES = 64 << 10

_HELD: dict = {}               # resolved folder -> [depth, token] held by this process
_GUARD = threading.Lock()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True                    # another user's live process
    return True


def _read(path: Path):
    """(raw bytes, dict or None) of a lock file; (None, None) if it is gone."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        return None, None
    except OSError:
        return b"", None
    try:
        raw = os.read(fd, MAX_LOCK_BYTES)
    finally:
        os.close(fd)
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return raw, None
    return raw, doc if isinstance(doc, dict) else None


def _who(doc) -> str:
    pid, host = doc.get("pid"), doc.get("host")
    started, what = doc.get("started"), doc.get("what")
    out = f"process {pid} on {host}"
    if isinstance(started, str):
        out += f", started {started}"
    if isinstance(what, str) and what:
        out += f", running {what}"
    return out


def _stale(doc) -> bool:
    """A lock of a process of this host that no longer runs (or of this process's pid,
    which holds no lock of the folder: an earlier process's, its pid since reused)."""
    pid = doc.get("pid")
    return (doc.get("host") == socket.gethostname() and isinstance(pid, int)
            and not isinstance(pid, bool) and pid > 0
            and (pid == os.getpid() or not _pid_alive(pid)))


class folder_lock:
    """Context manager holding FOLDER/.handstudio.lock (module docstring). `what` names the
    work in the lock and in the other run's message. The folder is made if missing (and
    removed again on release if nothing was written in it)."""

    def __init__(self, folder, what: str = "a HandStudio run"):
        self.folder, self.what = Path(folder), what
        self.path = self.folder / LOCK_NAME
        self.note = None
        self._key = None
        self._made = False

    def __enter__(self):
        self._made = not self.folder.exists()
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HandStudioError(f"{self.folder}: cannot create the folder "
                                  f"({exc.strerror or exc})") from None
        key = str(self.folder.resolve())
        with _GUARD:
            if key in _HELD:               # this process holds it already: nested
                _HELD[key][0] += 1
                self._key = key
                return self
        token = uuid.uuid4().hex
        self._acquire(token)
        with _GUARD:
            _HELD[key] = [1, token]
        self._key = key
        return self

    def _acquire(self, token: str) -> None:
        doc = {"pid": os.getpid(), "host": socket.gethostname(),
               "started": time.strftime("%Y-%m-%d %H:%M:%S %z"), "what": self.what,
               "token": token}
        data = json.dumps(doc).encode()
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                self._held_elsewhere()         # raises, or removed a stale lock: try again
                continue
            except OSError as exc:
                raise HandStudioError(f"{self.path}: cannot create the lock file "
                                      f"({exc.strerror or exc})") from None
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            return
        raise HandStudioError(f"{self.folder}: another run keeps taking the lock "
                              f"{self.path.name}; try again")

    def _held_elsewhere(self) -> None:
        """The lock exists: raise saying who holds it, or take a stale one over."""
        raw, doc = _read(self.path)
        if raw is None:
            return                                     # released meanwhile
        if doc is None:
            raise HandStudioError(f"{self.folder}: is locked by {self.path.name}, which does not "
                                  f"say who holds it; if no run uses this folder, remove "
                                  f"{self.path}")
        if not _stale(doc):
            extra = ("" if doc.get("host") == socket.gethostname() else
                     f"; if that run is over, remove {self.path}")
            raise HandStudioError(f"{self.folder}: in use by another run ({_who(doc)}); wait "
                                  f"for it to finish or give another folder{extra}")
        # stale: moved aside atomically (of two runs doing this at once one moves it), then
        # checked to be the lock that was read (not a new one a third run just made)
        aside = self.path.with_name(f"{LOCK_NAME}.stale.{os.getpid()}.{uuid.uuid4().hex[:8]}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise HandStudioError(f"{self.path}: cannot take over the stale lock "
                                  f"({exc.strerror or exc})") from None
        try:
            moved = aside.read_bytes()
            if moved != raw:                           # a live lock: put it back
                try:
                    os.link(aside, self.path)
                except OSError:
                    pass
                _, live = _read(self.path)
                raise HandStudioError(f"{self.folder}: in use by another run "
                                      f"({_who(live or {})}); wait for it to finish or give "
                                      f"another folder")
        finally:
            try:
                os.unlink(aside)
            except OSError:
                pass
        self.note = (f"{self.folder}: took over the lock of {_who(doc)}, which no longer "
                     f"runs (it was stopped without releasing it)")

    def __exit__(self, *exc):
        with _GUARD:
            entry = _HELD.get(self._key)
            if entry is None:
                return
            entry[0] -= 1
            if entry[0] > 0:
                return
            del _HELD[self._key]
            token = entry[1]
        _, doc = _read(self.path)
        if doc is not None and doc.get("token") == token:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        if self._made:                 # a folder made for a run that wrote nothing goes
            try:
                self.folder.rmdir()    # (fails, as it should, if anything is in it)
            except OSError:
                pass


def lock_holder(folder) -> dict | None:
    """The lock of `folder` as its JSON dict (pid, host, started, what), or None."""
    _, doc = _read(Path(folder) / LOCK_NAME)
    return doc
