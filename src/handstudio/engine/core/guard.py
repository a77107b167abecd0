"""The one guarded way in for every file HandStudio reads.

Every reader (point clouds, depth images, recordings, models, fit results, projects, pose
files, dataset formats) opens its file through this module, so an untrusted or mistaken
file gives a one-line HandStudioError naming it instead of a hang, a traceback or an
exhausted machine:

    open_regular(path, what, max_bytes)   regular files only: a FIFO, device, socket or
                                          folder is refused before it is read (opened with
                                          O_NONBLOCK, then fstat); a symlink is followed
                                          and its target checked the same way
    read_bytes / read_text                the whole file, refused above max_bytes
    read_json / parse_json                JSON with bounded size and nesting depth, no
                                          NaN/Infinity constants
    read_npy / npy_header                 a .npy whose header (dtype, shape) is checked
                                          against the file's size before the data is read;
                                          never unpickles
    NpzArchive                            a zip/.npz opened lazily: member names, count,
                                          compression methods and declared sizes checked
                                          up front (total and inflation ratio bounded by
                                          Limits), each member's npy header checked before
                                          its data is read, members nobody asks for never
                                          read
    check_count                           a count declared in a header, checked against
                                          the bytes left in the file before allocating
    memory_guard(where)                   MemoryError -> HandStudioError naming the file

How a new reader adopts it (e.g. a dataset format):

    from handstudio.engine.core import guard
    with guard.memory_guard(path):
        data = guard.read_bytes(path, guard.MAX_CLOUD_BYTES, "point cloud")
        n = guard.check_count(declared, item_bytes=12, available=len(data) - pos,
                              where=path, what="points")

Limits are sized to real files (the shipped model is 0.13 MB and unpacks to 0.43 MB;
a project of 50 subjects x 15 frames x 2000 points unpacks to ~40 MB) with generous
headroom; docs/file-formats.md lists them.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import stat
import zipfile
import zlib
from dataclasses import dataclass

import numpy as np

from handstudio.engine.core.errors import HandStudioError

KiB, MiB, GiB = 1 << 10, 1 << 20, 1 << 30

# Whole-file limits of the formats (bytes on disk).
MAX_CLOUD_BYTES = 512 * MiB        # a point-cloud file (PLY, PCD, XYZ, OBJ, NPY, NPZ)
MAX_DEPTH_BYTES = 256 * MiB        # a depth image (PNG, NPY)
MAX_JSON_BYTES = 16 * MiB          # camera.json, subject.json, a pose file
MAX_JSON_DEPTH = 64                # nesting of JSON objects / arrays
MAX_POINTS = 20_000_000            # points in one cloud file

_OPEN_FLAGS = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) \
    | getattr(os, "O_BINARY", 0)


@dataclass(frozen=True)
class Limits:
    """Bounds on a zip/.npz archive (bytes after decompression unless said otherwise).

    max_file      : the archive on disk
    max_members   : number of members
    max_member    : one member, unpacked
    max_total     : all members, unpacked (only what is declared; checked before reading)
    inflate_ratio, inflate_slack : all members together may unpack to at most
                    inflate_ratio * file size + inflate_slack bytes (deflate can inflate
                    ~1000x; real HandStudio files inflate 1.5-5x)
    """

    max_file: int
    max_members: int
    max_member: int
    max_total: int
    inflate_ratio: float = 16.0
    inflate_slack: int = 4 * MiB


MODEL_LIMITS = Limits(max_file=256 * MiB, max_members=64, max_member=256 * MiB,
                      max_total=512 * MiB)
RESULT_LIMITS = Limits(max_file=1 * GiB, max_members=128, max_member=1 * GiB, max_total=2 * GiB)
PROJECT_LIMITS = Limits(max_file=2 * GiB, max_members=100_000, max_member=1 * GiB,
                        max_total=4 * GiB)
CLOUD_LIMITS = Limits(max_file=MAX_CLOUD_BYTES, max_members=64, max_member=MAX_CLOUD_BYTES,
                      max_total=MAX_CLOUD_BYTES)
CHECKPOINT_LIMITS = Limits(max_file=2 * GiB, max_members=4096, max_member=1 * GiB,
                           max_total=4 * GiB)

_SAFE_MEMBER = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")


def _size_words(n: int) -> str:
    for unit, size in (("GiB", GiB), ("MiB", MiB), ("KiB", KiB)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} bytes"


def _kind_of(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


# ---------------------------------------------------------------------------------------
# opening
# ---------------------------------------------------------------------------------------
def regular_file(path, what: str = "file") -> os.stat_result:
    """stat() of `path` if it is a regular file (symlinks followed); HandStudioError if it is
    missing, a folder, a FIFO, a device or a socket. Opens nothing (a FIFO never blocks)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise HandStudioError(f"{path}: no such file" + (f" ({what})" if what != "file" else "")) from None
    except OSError as exc:
        raise HandStudioError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise HandStudioError(f"{path}: is {_kind_of(st.st_mode)}, not a {what}")
    return st


def open_regular(path, what: str = "file", max_bytes: int | None = None):
    """Open `path` for reading in binary mode if it is a regular file no larger than
    max_bytes; returns (file object, size in bytes). The check is made on the opened file
    descriptor (fstat), so the file cannot be swapped for a FIFO or device in between; the
    open itself never blocks (O_NONBLOCK)."""
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except FileNotFoundError:
        raise HandStudioError(f"{path}: no such file" + (f" ({what})" if what != "file" else "")) from None
    except IsADirectoryError:
        raise HandStudioError(f"{path}: is a folder, not a {what}") from None
    except OSError as exc:
        raise HandStudioError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise HandStudioError(f"{path}: is {_kind_of(st.st_mode)}, not a {what}")
        if max_bytes is not None and st.st_size > max_bytes:
            raise HandStudioError(f"{path}: is {_size_words(st.st_size)}; a {what} larger than "
                                  f"{_size_words(max_bytes)} is not read")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        fh = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    return fh, int(st.st_size)


def read_bytes(path, max_bytes: int, what: str = "file") -> bytes:
    """The whole of a regular file of at most max_bytes bytes."""
    fh, size = open_regular(path, what, max_bytes)
    with fh, memory_guard(path):
        try:
            data = fh.read(min(size, max_bytes) + 1)     # read(n) allocates n bytes first
        except OSError as exc:
            raise HandStudioError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(data) > min(size, max_bytes):           # it grew while being read
        raise HandStudioError(f"{path}: changed while being read")
    return data


def read_text(path, max_bytes: int, what: str = "file", encoding: str = "utf-8-sig") -> str:
    """A regular text file of at most max_bytes bytes, decoded (HandStudioError if not)."""
    data = read_bytes(path, max_bytes, what)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError:
        raise HandStudioError(f"{path}: not a text file (not {encoding.split('-')[0].upper()})") from None


# ---------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------
def _reject_constant(name):
    raise ValueError(f"{name} is not allowed")


def json_depth(obj) -> int:
    """Nesting depth of a parsed JSON value (scalars 0), without recursion."""
    depth, stack = 0, [(obj, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, dict):
            depth = max(depth, d)
            stack.extend((v, d + 1) for v in x.values())
        elif isinstance(x, list):
            depth = max(depth, d)
            stack.extend((v, d + 1) for v in x)
    return depth


def parse_json(text, where, what: str = "JSON", max_depth: int = MAX_JSON_DEPTH,
               constants: bool = False):
    """json.loads with nesting bounded and NaN/Infinity refused (unless constants, for
    documents HandStudio itself writes with NaN in reports); HandStudioError naming `where`
    otherwise."""
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8-sig")
        except UnicodeDecodeError:
            raise HandStudioError(f"{where}: {what} is not UTF-8 text") from None
    # each JSON array/object costs ~60 bytes of memory: "[[],[],...]" would inflate 20x
    containers = text.count("[") + text.count("{")
    if containers > len(text) // 16 + 1000:
        raise HandStudioError(f"{where}: {what} holds {containers} arrays/objects in "
                              f"{len(text)} characters; refusing it (memory)")
    try:
        doc = json.loads(text, parse_constant=None if constants else _reject_constant)
    except RecursionError:
        raise HandStudioError(f"{where}: {what} is nested too deeply") from None
    except ValueError as exc:              # JSONDecodeError is a ValueError
        raise HandStudioError(f"{where}: {what} is not valid JSON ({exc})") from None
    if json_depth(doc) > max_depth:
        raise HandStudioError(f"{where}: {what} is nested more than {max_depth} levels deep")
    return doc


def read_json(path, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES,
              max_depth: int = MAX_JSON_DEPTH):
    """A JSON file through read_text and parse_json."""
    text = read_text(path, max_bytes, what)
    if not text.strip():
        raise HandStudioError(f"{path}: file is empty")
    return parse_json(text, path, what, max_depth)


# ---------------------------------------------------------------------------------------
# counts, memory
# ---------------------------------------------------------------------------------------
def check_count(count, item_bytes: int, available: int, where, what: str = "items",
                limit: int | None = None) -> int:
    """A count declared in a header, as an int, if `count` items of at least item_bytes
    each fit in the `available` bytes of the file (and count <= limit)."""
    try:
        n = int(count)
    except (TypeError, ValueError, OverflowError):
        raise HandStudioError(f"{where}: the declared number of {what} ({count!r}) is not a number") from None
    if n < 0:
        raise HandStudioError(f"{where}: the declared number of {what} is negative ({n})")
    if limit is not None and n > limit:
        raise HandStudioError(f"{where}: declares {n} {what}; at most {limit} are read")
    if n * max(int(item_bytes), 0) > available:
        raise HandStudioError(f"{where}: declares {n} {what} of {item_bytes} bytes, but only "
                              f"{available} bytes follow")
    return n


@contextlib.contextmanager
def memory_guard(where):
    """Turn a MemoryError inside the block into HandStudioError naming `where`."""
    try:
        yield
    except MemoryError:
        raise HandStudioError(f"{where}: not enough memory to read it (the file is too large "
                              "for this machine, or it declares more data than it holds)") from None


# ---------------------------------------------------------------------------------------
# .npy
# ---------------------------------------------------------------------------------------
def npy_header(fh, where, max_bytes: int | None = None):
    """Read and check a .npy header from the binary stream fh: (shape, dtype, fortran).

    Refuses object dtypes (pickles) and structured dtypes, negative or huge shapes, and an
    array of more than max_bytes bytes. The stream is left at the first data byte.
    """
    fmt = np.lib.format
    try:
        magic = fh.read(6)
        if magic != b"\x93NUMPY":
            raise HandStudioError(f"{where}: not a readable NumPy .npy array (bad magic "
                                  f"{magic[:6]!r})")
        version = fh.read(2)
        if len(version) != 2:
            raise HandStudioError(f"{where}: not a readable NumPy .npy array (the header is truncated)")
        major = version[0]
        if major == 1:
            shape, fortran, dtype = fmt.read_array_header_1_0(fh, max_header_size=10_000)
        elif major in (2, 3):
            shape, fortran, dtype = fmt.read_array_header_2_0(fh, max_header_size=10_000)
        else:
            raise HandStudioError(f"{where}: unsupported .npy version {major}")
    except HandStudioError:
        raise
    except Exception as exc:  # noqa: BLE001 - numpy raises ValueError/SyntaxError/... on junk
        raise HandStudioError(f"{where}: not a readable NumPy .npy array (the header is "
                              f"malformed: {exc})") from None
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None \
            or dtype.kind not in "biufcUS" or dtype.itemsize == 0:
        raise HandStudioError(f"{where}: unsupported .npy data type {dtype} (plain numbers "
                              "or strings only; HandStudio never loads pickled objects)")
    if not all(isinstance(s, int) and s >= 0 for s in shape) or len(shape) > 8:
        raise HandStudioError(f"{where}: invalid .npy shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize
    if max_bytes is not None and nbytes > max_bytes:
        raise HandStudioError(f"{where}: declares a {shape} {dtype} array of "
                              f"{_size_words(nbytes)} (limit {_size_words(max_bytes)})")
    return tuple(shape), dtype, bool(fortran)


def _read_array(fh, shape, dtype, fortran, where, available: int | None):
    nbytes = math.prod(shape) * dtype.itemsize
    if available is not None and nbytes != available:
        raise HandStudioError(f"{where}: the .npy header declares {nbytes} bytes of data, "
                              f"the file holds {available}")
    with memory_guard(where):
        out = np.empty(shape, dtype=dtype, order="F" if fortran else "C")
        view = memoryview(out.reshape(-1, order="A").view(np.uint8)) if nbytes else None
        got = 0
        while got < nbytes:                  # into the array: no second copy of the data
            n = fh.readinto(view[got:got + min(nbytes - got, MiB)])
            if not n:
                break
            got += n
    if got != nbytes:
        raise HandStudioError(f"{where}: the .npy data is truncated ({got} of {nbytes} bytes)")
    return out


def read_npy(path, max_bytes: int, what: str = "NumPy file"):
    """A .npy file as an array, its header checked against the file's size first."""
    fh, size = open_regular(path, what, max_bytes + 4096)
    with fh:
        try:
            shape, dtype, fortran = npy_header(fh, path, max_bytes)
            return _read_array(fh, shape, dtype, fortran, path, size - fh.tell())
        except (OSError, EOFError) as exc:
            raise HandStudioError(f"{path}: cannot read ({exc})") from None


def npy_info(path, max_bytes: int | None = None):
    """(shape, dtype) of a .npy file from its header alone; HandStudioError if it is not
    one or is not a regular file. Reads no array data."""
    fh, size = open_regular(path, "NumPy file")
    with fh:
        shape, dtype, _ = npy_header(fh, path, max_bytes)
    return shape, dtype


# ---------------------------------------------------------------------------------------
# .npz / zip
# ---------------------------------------------------------------------------------------
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError,
               NotImplementedError, RuntimeError, KeyError, IndexError, OverflowError,
               UnicodeDecodeError, zlib.error)


class NpzArchive:
    """A zip archive (.npz, .hsproj) opened under Limits; use as a context manager.

        with NpzArchive(path, MODEL_LIMITS, "model file") as z:
            names = z.files                      # member names without ".npy"
            a = z.array("V", max_bytes=...)      # header checked, then read

    The central directory is checked on open: member count, safe names (no absolute or
    ".." names, no duplicates), no encryption, stored/deflate only, each declared size
    within max_member, and the declared total within max_total and the inflation bound.
    `raw(name)` reads a member's bytes (bounded); `array(name)` reads a .npy member.
    """

    def __init__(self, path, limits: Limits, what: str = "archive", strict_names: bool = True):
        self.path, self.limits, self.what = path, limits, what
        self.total = 0
        fh, size = open_regular(path, what, limits.max_file)
        self._fh = fh
        try:
            with memory_guard(path):
                try:
                    self.zf = zipfile.ZipFile(fh, "r")
                except _ZIP_ERRORS as exc:
                    raise HandStudioError(f"{path}: not a readable {what} (not a zip archive: "
                                          f"{exc})") from None
                self.infos = self._check(self.zf.infolist(), size, strict_names)
        except BaseException:
            fh.close()
            raise

    def _check(self, infos, size, strict_names) -> dict:
        lim, where = self.limits, self.path
        if len(infos) > lim.max_members:
            raise HandStudioError(f"{where}: the archive has {len(infos)} members "
                                  f"(limit {lim.max_members})")
        out = {}
        for info in infos:
            n = info.filename
            if strict_names and (n.startswith("/") or "\\" in n or ":" in n
                                 or not _SAFE_MEMBER.fullmatch(n)
                                 or any(p in (".", "..") for p in n.split("/"))):
                raise HandStudioError(f"{where}: unsafe member name {n!r} in the archive "
                                      "(absolute or leaving the archive); refusing the file")
            if n in out:
                raise HandStudioError(f"{where}: duplicate member {n!r} in the archive")
            if info.flag_bits & 0x1:
                raise HandStudioError(f"{where}: member {n!r} is encrypted")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise HandStudioError(f"{where}: member {n!r} uses an unsupported compression "
                                      f"method ({info.compress_type})")
            if info.file_size > lim.max_member:
                raise HandStudioError(f"{where}: member {n!r} unpacks to "
                                      f"{_size_words(info.file_size)} (limit "
                                      f"{_size_words(lim.max_member)})")
            out[n] = info
        claimed = sum(i.file_size for i in infos)
        bound = min(lim.max_total, int(lim.inflate_ratio * size) + lim.inflate_slack)
        if claimed > bound:
            raise HandStudioError(f"{where}: the archive declares {_size_words(claimed)} of "
                                  f"data in {_size_words(size)} (limit {_size_words(bound)} "
                                  "for a file of this size); refusing it")
        self.bound = bound
        return out

    # -- members ---------------------------------------------------------------------
    @property
    def names(self) -> list:
        return list(self.infos)

    @property
    def files(self) -> list:
        """Names of the .npy members without the suffix (as numpy's NpzFile.files)."""
        return [n[:-4] if n.endswith(".npy") else n for n in self.infos]

    def _info(self, name):
        info = self.infos.get(name)
        if info is None and not name.endswith(".npy"):
            info = self.infos.get(name + ".npy")
        if info is None:
            raise HandStudioError(f"{self.path}: member {name!r} is missing from the archive")
        return info

    def __contains__(self, name) -> bool:
        return name in self.infos or (name + ".npy") in self.infos

    def _account(self, n: int, name: str) -> None:
        if self.total + n > self.bound:
            raise HandStudioError(f"{self.path}: member {name!r} unpacks beyond the size limit")
        self.total += n

    def _open(self, info):
        try:
            return self.zf.open(info)
        except _ZIP_ERRORS as exc:
            raise HandStudioError(f"{self.path}: member {info.filename!r} cannot be read "
                                  f"({type(exc).__name__}: {exc})") from None

    def raw(self, name: str, max_bytes: int | None = None) -> bytes:
        """A member's bytes (at most max_bytes, default the member limit)."""
        info = self._info(name)
        limit = self.limits.max_member if max_bytes is None else max_bytes
        if info.file_size > limit:
            raise HandStudioError(f"{self.path}: member {info.filename!r} is "
                                  f"{_size_words(info.file_size)} (limit {_size_words(limit)})")
        self._account(info.file_size, info.filename)
        with memory_guard(self.path):
            try:
                with self._open(info) as fh:
                    data = fh.read(info.file_size + 1)
            except HandStudioError:
                raise
            except _ZIP_ERRORS as exc:
                raise HandStudioError(f"{self.path}: member {info.filename!r} is damaged "
                                      f"({type(exc).__name__}: {exc})") from None
        if len(data) != info.file_size:
            raise HandStudioError(f"{self.path}: member {info.filename!r} holds {len(data)} "
                                  f"bytes, its entry says {info.file_size}")
        return data

    def header(self, name: str):
        """(shape, dtype) of a .npy member from its header alone."""
        info = self._info(name)
        with self._open(info) as fh:
            shape, dtype, _ = npy_header(fh, f"{self.path} [{info.filename}]")
        return shape, dtype

    def array(self, name: str, max_bytes: int | None = None, shape=None, kinds: str | None = None,
              what: str | None = None) -> np.ndarray:
        """A .npy member: its header is read and checked (dtype, shape against `shape` with
        None for any size, kinds e.g. "iuf", data size against the member's declared
        size and max_bytes) before its data is read."""
        info = self._info(name)
        where = f"{self.path}"
        label = what or info.filename
        limit = self.limits.max_member if max_bytes is None else max_bytes
        try:
            with self._open(info) as fh:
                shp, dtype, fortran = npy_header(fh, f"{where}: {label}", limit)
                if kinds is not None and dtype.kind not in kinds:
                    raise HandStudioError(f"{where}: {label} has an unsupported type {dtype}")
                if shape is not None and (len(shape) != len(shp) or any(
                        s is not None and s != t for s, t in zip(shape, shp))):
                    want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
                    raise HandStudioError(f"{where}: {label} has shape {shp}, expected {want}")
                nbytes = math.prod(shp) * dtype.itemsize
                self._account(nbytes, info.filename)
                return _read_array(fh, shp, dtype, fortran, f"{where}: {label}",
                                   info.file_size - fh.tell())
        except HandStudioError:
            raise
        except _ZIP_ERRORS as exc:
            raise HandStudioError(f"{where}: member {info.filename!r} is damaged "
                                  f"({type(exc).__name__}: {exc})") from None

    def scalar(self, name: str, what: str | None = None):
        """A 0-d (or one-element) numeric or string member as a Python value."""
        a = self.array(name, max_bytes=64 * KiB, what=what)
        if a.size != 1:
            raise HandStudioError(f"{self.path}: {what or name} must be a single value, "
                                  f"got shape {a.shape}")
        return a.reshape(()).item()

    def string(self, name: str, max_bytes: int = 64 * MiB, what: str | None = None) -> str:
        """A 0-d unicode/bytes member as str (e.g. a JSON text)."""
        a = self.array(name, max_bytes=max_bytes, kinds="US", what=what)
        if a.size != 1:
            raise HandStudioError(f"{self.path}: {what or name} must be a single string, "
                                  f"got shape {a.shape}")
        v = a.reshape(()).item()
        if isinstance(v, bytes):
            try:
                v = v.decode("utf-8")
            except UnicodeDecodeError:
                raise HandStudioError(f"{self.path}: {what or name} is not UTF-8 text") from None
        return v

    def pickled_members(self) -> list:
        """Names of .npy members whose header declares Python objects (headers only)."""
        out = []
        for name, info in self.infos.items():
            if not name.endswith(".npy"):
                continue
            try:
                with self._open(info) as fh:
                    npy_header(fh, self.path)
            except HandStudioError as exc:
                if "pickled" in str(exc):
                    out.append(name)
            except _ZIP_ERRORS:
                pass
        return out

    # -- life cycle ------------------------------------------------------------------
    def close(self) -> None:
        try:
            self.zf.close()
        finally:
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def load_npz(path, limits: Limits, what: str = "archive", names=None) -> dict:
    """{name: array} of an .npz's .npy members (all, or only `names` that are present),
    through NpzArchive(limits): each header checked before its data."""
    with memory_guard(path), NpzArchive(path, limits, what) as z:
        want = z.files if names is None else [n for n in names if n in z]
        return {n: z.array(n) for n in want if n + ".npy" in z.infos or n in z.infos}


TRUTH_LIMITS = Limits(max_file=256 * MiB, max_members=64, max_member=256 * MiB,
                      max_total=512 * MiB)


def is_zip(path) -> bool:
    """True if `path` is a regular file starting with a zip signature (never blocks)."""
    try:
        fh, _ = open_regular(path)
    except HandStudioError:
        return False
    with fh:
        return fh.read(4) in (b"PK\x03\x04", b"PK\x05\x06")


def npz_bytes_problem(head: bytes) -> str | None:
    """Why bytes starting with `head` are not a zip/.npz archive, or None if they may be."""
    if not head:
        return "the file is empty"
    if head[:6] == b"\x93NUMPY":
        return "a single NumPy array (.npy), not an .npz archive"
    if head[:2] != b"PK":
        return "not a NumPy .npz archive"
    return None


__all__ = [
    "KiB", "MiB", "GiB", "MAX_CLOUD_BYTES", "MAX_DEPTH_BYTES", "MAX_JSON_BYTES",
    "MAX_JSON_DEPTH", "MAX_POINTS", "Limits", "MODEL_LIMITS", "RESULT_LIMITS",
    "PROJECT_LIMITS", "CLOUD_LIMITS", "CHECKPOINT_LIMITS", "TRUTH_LIMITS", "load_npz", "regular_file", "open_regular",
    "read_bytes", "read_text", "json_depth", "parse_json", "read_json", "check_count",
    "memory_guard", "npy_header", "read_npy", "npy_info", "NpzArchive", "is_zip",
    "npz_bytes_problem",
]
