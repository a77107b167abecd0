"""Point-cloud files: PLY (ascii / binary, with or without normals), XYZ/TXT/CSV, NPY/NPZ,
OBJ (vertices and per-vertex normals) and PCD (ascii, binary, binary_compressed).

All readers are small, bounded and written for untrusted input. Files come in through
engine.core.guard (regular files only, at most guard.MAX_CLOUD_BYTES, MemoryError turned
into HandStudioError); counts in headers are checked against the file's length before
anything is allocated (at most guard.MAX_POINTS points); NPY/NPZ headers are checked before
their data is read and never unpickled; the loops that cannot be vectorised (PLY list
elements, LZF) are compiled (engine.data.cloud_kernels); text is parsed by NumPy's C
parsers. Every failure surfaces as HandStudioError naming the file and what is wrong. Coordinates are metres; `units="mm"` converts, and coordinates beyond
MAX_PLAUSIBLE_M are rejected as "probably millimetres".

    load_points(path, units="m") -> Frame (camera None, source = the file name)
    save_points(path, frame_or_points, normals=None)   .ply (binary), .npy, .xyz
"""
from __future__ import annotations

import io
import re
import struct
import warnings
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data import cloud_kernels as ck
from handstudio.engine.data.frame import Frame

MAX_PLAUSIBLE_M = 50.0
MAX_HEADER = 1 << 16
UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
SUFFIXES = (".ply", ".xyz", ".txt", ".csv", ".pts", ".npy", ".npz", ".obj", ".pcd")


def load_points(path, units: str = "m") -> Frame:
    """Read a point cloud file into a Frame (points (N, 3) metres, normals (N, 3) or None).

    units : "m" (default), "mm", "cm" or "auto" (mm if coordinates exceed MAX_PLAUSIBLE_M).
    Raises HandStudioError for unreadable, empty, malformed, NaN-containing or
    implausibly scaled files. PCD points that are NaN (organised clouds' holes) are dropped.
    """
    path = Path(path)
    if units not in UNITS and units != "auto":
        raise HandStudioError(f"unknown units {units!r} (m, mm, cm, auto)")
    suffix = path.suffix.lower()
    readers = {".ply": _read_ply, ".xyz": _read_xyz, ".txt": _read_xyz, ".csv": _read_xyz,
               ".pts": _read_xyz, ".obj": _read_obj, ".pcd": _read_pcd}
    if suffix not in readers and suffix not in (".npy", ".npz"):
        raise HandStudioError(f"{path}: unsupported point-cloud type {suffix!r} "
                              f"(supported: {', '.join(SUFFIXES)})")
    with guard.memory_guard(path), np.errstate(invalid="ignore", over="ignore"):
        if suffix in (".npy", ".npz"):
            st = guard.regular_file(path, "point-cloud file")
            if st.st_size == 0:
                raise HandStudioError(f"{path}: file is empty")
            pts, nrm = _read_npy(path)
        else:
            data = guard.read_bytes(path, guard.MAX_CLOUD_BYTES, "point-cloud file")
            if not data:
                raise HandStudioError(f"{path}: file is empty")
            try:
                pts, nrm = readers[suffix](data, path)
            except (HandStudioError, MemoryError):
                raise
            except Exception as e:  # noqa: BLE001 - malformed input of any kind is the file's fault
                raise HandStudioError(f"{path}: malformed {suffix[1:].upper()} file "
                                      f"({type(e).__name__}: {e})") from None
            del data
        return _finish(pts, nrm, path, units, drop_nan=(suffix == ".pcd"))


def _finish(pts, nrm, path, units, drop_nan=False):
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if nrm is not None:
        nrm = np.asarray(nrm, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    if drop_nan and not ok.all():
        pts = pts[ok]
        nrm = None if nrm is None else nrm[ok]
        ok = None
    if pts.shape[0] == 0:
        raise HandStudioError(f"{path}: no points")
    if ok is not None and not ok.all():
        bad = int((~ok).sum())
        raise HandStudioError(f"{path}: {bad} of {pts.shape[0]} points have NaN or infinite coordinates")
    del ok
    if pts.shape[0] > guard.MAX_POINTS:
        raise HandStudioError(f"{path}: holds {pts.shape[0]} points; at most {guard.MAX_POINTS} are read")
    big = float(np.abs(pts).max())
    scale = 1e-3 if (units == "auto" and big > MAX_PLAUSIBLE_M) else UNITS.get(units, 1.0)
    if scale != 1.0:
        pts = pts * scale
    if big * scale > MAX_PLAUSIBLE_M:
        raise HandStudioError(
            f"{path}: coordinates reach {big:.4g} {units if units != 'auto' else 'units'}, implausible for "
            "metres; the file is probably in millimetres (give --cloud-units mm; in Python, "
            "load_points(path, units='mm'))")
    if nrm is not None:
        length = np.linalg.norm(nrm, axis=1)
        if not (np.isfinite(length).all() and (length > 1e-6).all()):
            nrm = None  # zero or NaN normals (some exporters write zeros): treat as absent
        else:
            nrm = nrm / length[:, None]
    return Frame(points=pts, normals=nrm, source=path.name)


# ---------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def _read_ply(data: bytes, path):
    # header ends with "end_header" followed by \n or \r\n
    text_end = data.find(b"end_header", 0, MAX_HEADER)
    if not data.startswith(b"ply") or text_end < 0:
        raise HandStudioError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    body = data.find(b"\n", text_end)
    if body < 0:
        raise HandStudioError(f"{path}: PLY header is not terminated")
    header = data[:text_end].decode("ascii").splitlines()
    body += 1
    fmt = None
    elements = []  # (name, count, [(name, dtype, list_count_dtype or None)])
    for line in header[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise HandStudioError(f"{path}: unsupported PLY format {line!r}")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise HandStudioError(f"{path}: bad PLY element line {line!r}")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elements:
                raise HandStudioError(f"{path}: PLY property before any element")
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise HandStudioError(f"{path}: unknown PLY type in {line!r}")
                elements[-1][2].append((tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]], None))
            else:
                raise HandStudioError(f"{path}: bad PLY property line {line!r}")
        else:
            raise HandStudioError(f"{path}: unexpected PLY header line {line!r}")
    if fmt is None:
        raise HandStudioError(f"{path}: PLY header has no format line")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise HandStudioError(f"{path}: PLY file has no vertex element")
    if fmt == "ascii":
        return _ply_ascii(data[body:], elements, path)
    return _ply_binary(data, body, elements, "<" if fmt == "binary_little_endian" else ">", path)


def _vertex_columns(props, path):
    pnames = [p[0] for p in props]
    for c in ("x", "y", "z"):
        if c not in pnames:
            raise HandStudioError(f"{path}: PLY vertex element has no {c!r} property")
    has_n = all(c in pnames for c in ("nx", "ny", "nz"))
    return pnames, has_n


def _ply_ascii(body: bytes, elements, path):
    """ASCII PLY: one item per line. Line ends are found with NumPy; the vertex rows are
    parsed by NumPy's C parser (no Python object per value)."""
    ends = np.flatnonzero(np.frombuffer(body, np.uint8) == 10)
    if not len(body) or body[-1:] != b"\n":
        ends = np.append(ends, len(body))           # a last line without a newline
    line = 0
    for name, count, props in elements:
        if name != "vertex":
            if line + count > len(ends):
                raise HandStudioError(f"{path}: PLY data ends inside element {name!r}")
            line += count
            continue
        if any(p[2] is not None for p in props):
            raise HandStudioError(f"{path}: list properties in the PLY vertex element are not supported")
        guard.check_count(count, 2 * len(props), len(body), path, "PLY vertices", guard.MAX_POINTS)
        if line + count > len(ends):
            raise HandStudioError(f"{path}: PLY declares {count} vertices, the file holds fewer")
        pnames, has_n = _vertex_columns(props, path)
        start = 0 if line == 0 else int(ends[line - 1]) + 1
        stop = int(ends[line + count - 1]) if count else start
        del ends
        a = _parse_numbers(body[start:stop], count * len(props), path, "PLY vertex rows")
        if a is None:
            raise HandStudioError(f"{path}: PLY vertex rows do not have {len(props)} values each")
        a = a.reshape(count, len(props))
        pts = a[:, [pnames.index(c) for c in ("x", "y", "z")]]
        nrm = a[:, [pnames.index(c) for c in ("nx", "ny", "nz")]] if has_n else None
        return pts, nrm
    raise AssertionError("unreachable")


def _parse_numbers(text: bytes, expected: int, path, what):
    """Whitespace-separated numbers of `text` as a float64 array of exactly `expected`
    values, or None if there are more, fewer or non-numbers (NumPy's C parser)."""
    if expected == 0:
        return np.zeros(0) if not text.strip() else None
    try:
        s = text.decode("ascii")
    except UnicodeDecodeError:
        raise HandStudioError(f"{path}: {what} are not ASCII text") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")             # "could not be read to its end": checked below
        try:
            a = np.fromstring(s, dtype=np.float64, sep=" ")
        except ValueError:
            return None
    if a.size != expected:
        return None
    return a


def _ply_binary(data: bytes, pos: int, elements, endian, path):
    n = len(data)
    for name, count, props in elements:
        has_list = any(p[2] is not None for p in props)
        if name == "vertex":
            if has_list:
                raise HandStudioError(f"{path}: list properties in the PLY vertex element are not supported")
            dt = np.dtype([(f"{p[0]}_{i}", endian + p[1]) for i, p in enumerate(props)])
            if count > guard.MAX_POINTS:
                raise HandStudioError(f"{path}: declares {count} PLY vertices; at most "
                                      f"{guard.MAX_POINTS} are read")
            if pos + count * dt.itemsize > n:
                raise HandStudioError(f"{path}: PLY declares {count} vertices of {dt.itemsize} bytes, "
                                      f"the file holds only {n - pos} bytes of data")
            rec = np.frombuffer(data, dtype=dt, count=count, offset=pos)
            pnames, has_n = _vertex_columns(props, path)
            cols = dt.names
            pts = np.empty((count, 3))
            for j, c in enumerate(("x", "y", "z")):
                pts[:, j] = rec[cols[pnames.index(c)]]
            nrm = None
            if has_n:
                nrm = np.empty((count, 3))
                for j, c in enumerate(("nx", "ny", "nz")):
                    nrm[:, j] = rec[cols[pnames.index(c)]]
            return pts, nrm
        if not has_list:
            size = sum(np.dtype(p[1]).itemsize for p in props) * count
            if pos + size > n:
                raise HandStudioError(f"{path}: PLY data ends inside element {name!r}")
            pos += size
            continue
        if count > n - pos:  # every item takes at least one byte
            raise HandStudioError(f"{path}: PLY element {name!r} declares more items than the file holds")
        sizes = np.array([np.dtype(p[1]).itemsize for p in props], np.int64)
        csizes = np.array([0 if p[2] is None else np.dtype(p[2]).itemsize for p in props], np.int64)
        signed = np.array([p[2] is not None and np.dtype(p[2]).kind == "i" for p in props], bool)
        pos = int(ck.skip_list_element(np.frombuffer(data, np.uint8), pos, count, sizes, csizes,
                                       signed, endian == ">"))
        if pos == -2:
            raise HandStudioError(f"{path}: negative list length in PLY element {name!r}")
        if pos < 0:
            raise HandStudioError(f"{path}: PLY data ends inside element {name!r}")
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------------------------
# XYZ / TXT / CSV
# ---------------------------------------------------------------------------------------
_SEPARATORS = bytes.maketrans(b",;\t", b"   ")
_COMMENT = re.compile(rb"#[^\n]*")


def _read_xyz(data: bytes, path):
    """Rows of 3 or more numbers (separated by spaces, tabs, commas or semicolons; '#'
    starts a comment; one header line allowed); columns 4-6 are normals if they are unit
    vectors. Parsed by numpy.loadtxt (C), so memory stays a few times the file's size."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise HandStudioError(f"{path}: not a text file (not UTF-8)") from None
    del data
    raw = text.encode("utf-8").translate(_SEPARATORS)
    del text
    if b"#" in raw:
        raw = _COMMENT.sub(b"", raw)
    # the first non-blank line: a header ("x y z nx ny nz") is skipped
    skip, pos = 0, 0
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        first = raw[pos:end].split()
        if first:
            break
        skip += 1
        pos = end + 1
    else:
        raise HandStudioError(f"{path}: no numeric rows")
    try:
        [float(t) for t in first]
    except ValueError:
        skip += 1
    else:
        if len(first) < 3:
            raise HandStudioError(f"{path}: line {skip + 1} has {len(first)} values, need at least x y z")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")         # "empty input file"
            a = np.loadtxt(io.BytesIO(raw), dtype=np.float64, skiprows=skip, ndmin=2,
                           comments=None, encoding="ascii")
    except (ValueError, UnicodeDecodeError):
        raise HandStudioError(f"{path}: {_first_bad_row(raw, skip)}") from None
    del raw
    if a.size == 0:
        raise HandStudioError(f"{path}: no numeric rows")
    ncol = a.shape[1]
    if ncol < 3:
        raise HandStudioError(f"{path}: rows have {ncol} values, need at least x y z")
    pts = a[:, :3]
    nrm = None
    if ncol >= 6:
        cand = a[:, 3:6]
        length = np.linalg.norm(cand, axis=1)
        if np.isfinite(length).all() and np.all(np.abs(length - 1) < 0.1):
            nrm = cand   # columns 4-6 are unit vectors: normals (not colours)
    return pts, nrm


def _first_bad_row(raw: bytes, skip: int) -> str:
    """What is wrong with the first malformed row (only called once loadtxt has failed)."""
    ncol = None
    for lineno, line in enumerate(io.BytesIO(raw), 1):
        tok = line.split()
        if lineno <= skip or not tok:
            continue
        try:
            [float(t) for t in tok]
        except ValueError:
            text = line.strip()[:60].decode("utf-8", "replace")
            return f"line {lineno} is not numbers: {text!r}"
        if ncol is None:
            ncol = len(tok)
        elif len(tok) != ncol:
            return f"line {lineno} has {len(tok)} values, earlier lines {ncol}"
    return "not rows of numbers"


# ---------------------------------------------------------------------------------------
# NPY / NPZ
# ---------------------------------------------------------------------------------------
def _read_npy(path):
    """(N, 3) / (N, 6) .npy, or an .npz with 'points' (and 'normals'); headers checked
    before any data is read, other members never read."""
    path = Path(path)
    limit = guard.MAX_POINTS * 6 * 8
    if path.suffix.lower() == ".npy":
        fh, _ = guard.open_regular(path, "point-cloud file", guard.MAX_CLOUD_BYTES)
        with fh:
            head = fh.read(6)
        if head[:2] == b"PK":
            raise HandStudioError(f"{path}: an .npz archive named .npy (rename it to .npz)")
        shape, dtype = guard.npy_info(path, limit)
        _check_cloud_header(shape, dtype, path, "points")
        a, nrm = guard.read_npy(path, limit, "point-cloud file"), None
    else:
        with guard.NpzArchive(path, guard.CLOUD_LIMITS, "point-cloud .npz") as z:
            if "points" not in z:
                raise HandStudioError(f"{path}: NPZ has no 'points' array (has: {', '.join(z.files) or 'none'})")
            shape, dtype = z.header("points")
            _check_cloud_header(shape, dtype, path, "points")
            if "normals" in z:
                nshape, ndtype = z.header("normals")
                if ndtype.kind not in "fiu" or nshape != (shape[0], 3) or shape[1] != 3:
                    raise HandStudioError(f"{path}: normals have shape {nshape} (dtype {ndtype}), "
                                          f"points {shape}")
            a = z.array("points", limit)
            nrm = z.array("normals", limit) if "normals" in z else None
    if a.shape[1] == 6:
        a, nrm = a[:, :3], a[:, 3:]
    return a, nrm


def _check_cloud_header(shape, dtype, path, what):
    if dtype.kind not in "fiu":
        raise HandStudioError(f"{path}: {what} must be numeric, got dtype {dtype}")
    if len(shape) != 2 or shape[1] not in (3, 6):
        raise HandStudioError(f"{path}: expected an (N, 3) or (N, 6) array (xyz or xyz + normals), got shape {shape}")
    if shape[0] > guard.MAX_POINTS:
        raise HandStudioError(f"{path}: holds {shape[0]} points; at most {guard.MAX_POINTS} are read")


# ---------------------------------------------------------------------------------------
# OBJ
# ---------------------------------------------------------------------------------------
_OBJ_LINE = re.compile(rb"^[ \t]*(vn?)[ \t]+([^\r\n]*)$", re.M)


def _read_obj(data: bytes, path):
    """'v x y z [w]' and 'vn x y z' lines (everything else ignored); normals only if there
    is one per vertex. Lines are found with a compiled regular expression and their numbers
    parsed by NumPy."""
    v, vn, nv, nvn = [], [], 0, 0
    for m in _OBJ_LINE.finditer(data):
        kind = m.group(1)
        tok = m.group(2).split()
        if len(tok) < 3:
            lineno = data.count(b"\n", 0, m.start()) + 1
            raise HandStudioError(f"{path}: line {lineno}: {kind.decode()!r} needs three coordinates")
        (v if kind == b"v" else vn).append(b" ".join(tok[:3]))
        if kind == b"v":
            nv += 1
        else:
            nvn += 1
    if not v:
        raise HandStudioError(f"{path}: OBJ has no vertices ('v' lines)")

    def parse(rows, what):
        a = _parse_numbers(b" ".join(rows), 3 * len(rows), path, what)
        if a is None:
            raise HandStudioError(f"{path}: OBJ {what} coordinates are not numbers")
        return a.reshape(-1, 3)

    pts = parse(v, "vertex")
    del v
    nrm = parse(vn, "normal") if nvn == nv else None   # per-vertex normals only
    return pts, nrm


# ---------------------------------------------------------------------------------------
# PCD
# ---------------------------------------------------------------------------------------
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
LZF_INFLATE_RATIO, LZF_INFLATE_SLACK = 32, 4 << 20   # real clouds inflate 1-20x (NaN holes)


def _read_pcd(data: bytes, path):
    header, pos = {}, 0
    n = len(data)
    while True:
        end = data.find(b"\n", pos, MAX_HEADER)
        if end < 0:
            raise HandStudioError(f"{path}: PCD header has no DATA line in the first {MAX_HEADER} bytes")
        line = data[pos:end].decode("ascii").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        header[tok[0].upper()] = tok[1:]
        if tok[0].upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise HandStudioError(f"{path}: PCD header has no {key} line")
    fields = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    types = [t.upper() for t in header["TYPE"]]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    if not (len(fields) == len(sizes) == len(types) == len(counts)) or not fields:
        raise HandStudioError(f"{path}: PCD FIELDS, SIZE, TYPE and COUNT disagree in length")
    if any(c < 1 or c > 4096 for c in counts):
        raise HandStudioError(f"{path}: PCD COUNT values must be in 1..4096")
    try:
        dtypes = [np.dtype(_PCD_TYPES[(t, s)]) for t, s in zip(types, sizes)]
    except KeyError:
        raise HandStudioError(f"{path}: unsupported PCD TYPE/SIZE combination {list(zip(types, sizes))}") from None
    if "POINTS" in header:
        npts = int(header["POINTS"][0])
    else:
        npts = int(header.get("WIDTH", ["0"])[0]) * int(header.get("HEIGHT", ["1"])[0])
    if npts < 0:
        raise HandStudioError(f"{path}: negative PCD point count")
    if npts > guard.MAX_POINTS:
        raise HandStudioError(f"{path}: declares {npts} PCD points; at most {guard.MAX_POINTS} are read")
    for c in ("x", "y", "z"):
        if c not in fields:
            raise HandStudioError(f"{path}: PCD has no {c!r} field")
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    width = sum(c for c in counts)
    row_bytes = sum(d.itemsize * c for d, c in zip(dtypes, counts))
    want = [f for f in ("x", "y", "z", "normal_x", "normal_y", "normal_z") if f in fields]
    cols = {}
    if mode == "ascii":
        guard.check_count(npts, 2 * width, n - pos, path, "PCD points")
        body = data[pos:]
        ends = np.flatnonzero(np.frombuffer(body, np.uint8) == 10)
        stop = int(ends[npts - 1]) if npts and len(ends) >= npts else len(body)
        del ends
        a = _parse_numbers(body[:stop], npts * width, path, "PCD values")
        if a is None:
            raise HandStudioError(f"{path}: PCD declares {npts} points of {width} values, the data "
                                  "holds a different number of values")
        a = a.reshape(npts, width)
        off = 0
        for f, c in zip(fields, counts):
            if f in want:
                cols[f] = a[:, off]
            off += c
    elif mode == "binary":
        if pos + npts * row_bytes > n:
            raise HandStudioError(f"{path}: PCD declares {npts} points of {row_bytes} bytes, the file holds {n - pos} bytes")
        dt = np.dtype([(f"f{i}", d, (c,)) for i, (d, c) in enumerate(zip(dtypes, counts))])
        rec = np.frombuffer(data, dtype=dt, count=npts, offset=pos)
        for i, f in enumerate(fields):
            if f in want:
                cols[f] = rec[f"f{i}"][:, 0].astype(np.float64)
    elif mode == "binary_compressed":
        if pos + 8 > n:
            raise HandStudioError(f"{path}: PCD compressed data is missing its size words")
        csize, usize = struct.unpack("<II", data[pos:pos + 8])
        if usize != npts * row_bytes:
            raise HandStudioError(f"{path}: PCD uncompressed size {usize} does not match {npts} points of {row_bytes} bytes")
        if pos + 8 + csize > n:
            raise HandStudioError(f"{path}: PCD compressed block ({csize} bytes) runs past the end of the file")
        if usize > LZF_INFLATE_RATIO * csize + LZF_INFLATE_SLACK:
            raise HandStudioError(f"{path}: PCD compressed block of {csize} bytes declares {usize} "
                                  f"bytes of data (more than {LZF_INFLATE_RATIO}x); refusing it")
        raw = lzf_decompress(data[pos + 8:pos + 8 + csize], usize, path)
        off = 0
        for f, d, c in zip(fields, dtypes, counts):
            if f in want:
                block = np.frombuffer(raw, dtype=d, count=npts * c, offset=off).reshape(npts, c)
                cols[f] = block[:, 0].astype(np.float64)
            off += npts * c * d.itemsize
        del raw
    else:
        raise HandStudioError(f"{path}: unsupported PCD DATA mode {mode!r} (ascii, binary, binary_compressed)")
    pts = np.stack([cols.pop("x"), cols.pop("y"), cols.pop("z")], axis=1)
    nrm = None
    if all(c in cols for c in ("normal_x", "normal_y", "normal_z")):
        nrm = np.stack([cols["normal_x"], cols["normal_y"], cols["normal_z"]], axis=1)
    return pts, nrm


_LZF_ERRORS = {ck.LZF_LITERAL_PAST_END: "LZF literal runs past the end of the data",
               ck.LZF_TRUNCATED: "LZF data truncated",
               ck.LZF_BAD_REFERENCE: "LZF back reference before the start of the data"}


def lzf_decompress(src: bytes, expected: int, path="data") -> bytes:
    """LZF (liblzf) decompression, as used by PCD's binary_compressed mode, into exactly
    `expected` bytes (compiled: engine.data.cloud_kernels.lzf_kernel)."""
    out = np.empty(int(expected), np.uint8)
    status, written = ck.lzf_kernel(np.frombuffer(src, np.uint8), out)
    if status == ck.LZF_OUTPUT_OVERFLOW:
        raise HandStudioError(f"{path}: LZF data decompresses to more than the declared {expected} bytes")
    if status != ck.LZF_OK:
        raise HandStudioError(f"{path}: {_LZF_ERRORS[status]}")
    if written != expected:
        raise HandStudioError(f"{path}: LZF data decompresses to {written} bytes, header says {expected}")
    return out.data


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------
def save_points(path, points, normals=None) -> None:
    """Write a Frame or (N, 3) points (+ optional (N, 3) normals) as .ply (binary little
    endian, float32 x y z [nx ny nz]), .npy ((N, 3) or (N, 6) float64) or .xyz (text).
    Written atomically (temporary file, then rename)."""
    path = Path(path)
    if isinstance(points, Frame):
        normals = points.normals if normals is None else normals
        points = points.points
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise HandStudioError(f"{path}: points to save must be a non-empty (N, 3) array, got {pts.shape}")
    nrm = None if normals is None else np.asarray(normals, dtype=np.float64)
    if nrm is not None and nrm.shape != pts.shape:
        raise HandStudioError(f"{path}: normals {nrm.shape} do not match points {pts.shape}")
    suffix = path.suffix.lower()
    if suffix == ".ply":
        props = ["x", "y", "z"] + (["nx", "ny", "nz"] if nrm is not None else [])
        head = ["ply", "format binary_little_endian 1.0", "comment written by HandStudio (metres)",
                f"element vertex {pts.shape[0]}"] + [f"property float {p}" for p in props] + ["end_header"]
        arr = pts if nrm is None else np.hstack([pts, nrm])
        payload = ("\n".join(head) + "\n").encode("ascii") + arr.astype("<f4").tobytes()
    elif suffix == ".npy":
        import io
        buf = io.BytesIO()
        np.save(buf, pts if nrm is None else np.hstack([pts, nrm]), allow_pickle=False)
        payload = buf.getvalue()
    elif suffix in (".xyz", ".txt"):
        arr = pts if nrm is None else np.hstack([pts, nrm])
        payload = "\n".join(" ".join(f"{x:.9g}" for x in row) for row in arr).encode() + b"\n"
    else:
        raise HandStudioError(f"{path}: can save .ply, .npy or .xyz, not {suffix!r}")
    atomic_write_bytes(path, payload)
