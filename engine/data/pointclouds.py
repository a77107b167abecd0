"""Point-cloud files: PLY (ascii / binary, with or without normals), XYZ/TXT/CSV, NPY/NPZ,
OBJ (vertices and per-vertex normals) and PCD (ascii, binary, binary_compressed).

All readers are small, bounded and written for untrusted input: sizes in headers are
checked against the file's length before anything is allocated, NPY is read with
allow_pickle=False, and every failure surfaces as HandStudioError naming the file and
what is wrong. Coordinates are metres; `units="mm"` converts, and coordinates beyond
MAX_PLAUSIBLE_M are rejected as "probably millimetres".

    load_points(path, units="m") -> Frame (camera None, source = the file name)
    save_points(path, frame_or_points, normals=None)   .ply (binary), .npy, .xyz
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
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
    if not path.is_file():
        raise HandStudioError(f"{path}: no such file")
    suffix = path.suffix.lower()
    readers = {".ply": _read_ply, ".xyz": _read_xyz, ".txt": _read_xyz, ".csv": _read_xyz,
               ".pts": _read_xyz, ".npy": _read_npy, ".npz": _read_npy, ".obj": _read_obj,
               ".pcd": _read_pcd}
    if suffix not in readers:
        raise HandStudioError(f"{path}: unsupported point-cloud type {suffix!r} "
                              f"(supported: {', '.join(SUFFIXES)})")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise HandStudioError(f"{path}: cannot read ({e.strerror or e})") from None
    if not data:
        raise HandStudioError(f"{path}: file is empty")
    try:
        pts, nrm = readers[suffix](data, path)
    except HandStudioError:
        raise
    except Exception as e:  # noqa: BLE001 - malformed input of any kind is the file's fault
        raise HandStudioError(f"{path}: malformed {suffix[1:].upper()} file ({type(e).__name__}: {e})") from None
    return _finish(pts, nrm, path, units, drop_nan=(suffix == ".pcd"))


def _finish(pts, nrm, path, units, drop_nan=False):
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if nrm is not None:
        nrm = np.asarray(nrm, dtype=np.float64).reshape(-1, 3)
    if drop_nan:
        ok = np.isfinite(pts).all(axis=1)
        pts = pts[ok]
        nrm = None if nrm is None else nrm[ok]
    if pts.shape[0] == 0:
        raise HandStudioError(f"{path}: no points")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise HandStudioError(f"{path}: {int(bad.sum())} of {pts.shape[0]} points have NaN or infinite coordinates")
    big = float(np.abs(pts).max())
    scale = 1e-3 if (units == "auto" and big > MAX_PLAUSIBLE_M) else UNITS.get(units, 1.0)
    pts = pts * scale
    if float(np.abs(pts).max()) > MAX_PLAUSIBLE_M:
        raise HandStudioError(
            f"{path}: coordinates reach {big:.4g} {units if units != 'auto' else 'units'}, implausible for "
            "metres; the file is probably in millimetres (load it with units='mm')")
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
    lines = body.decode("ascii").splitlines()
    pos = 0
    for name, count, props in elements:
        if name != "vertex":
            if pos + count > len(lines):
                raise HandStudioError(f"{path}: PLY data ends inside element {name!r}")
            pos += count
            continue
        if any(p[2] is not None for p in props):
            raise HandStudioError(f"{path}: list properties in the PLY vertex element are not supported")
        if pos + count > len(lines):
            raise HandStudioError(f"{path}: PLY declares {count} vertices, the file holds fewer")
        pnames, has_n = _vertex_columns(props, path)
        rows = lines[pos:pos + count]
        values = " ".join(rows).split()
        if len(values) != count * len(props):
            raise HandStudioError(f"{path}: PLY vertex rows do not have {len(props)} values each")
        a = np.array(values, dtype=np.float64).reshape(count, len(props))
        pts = a[:, [pnames.index(c) for c in ("x", "y", "z")]]
        nrm = a[:, [pnames.index(c) for c in ("nx", "ny", "nz")]] if has_n else None
        return pts, nrm
    raise AssertionError("unreachable")


def _ply_binary(data: bytes, pos: int, elements, endian, path):
    n = len(data)
    for name, count, props in elements:
        has_list = any(p[2] is not None for p in props)
        if name == "vertex":
            if has_list:
                raise HandStudioError(f"{path}: list properties in the PLY vertex element are not supported")
            dt = np.dtype([(f"{p[0]}_{i}", endian + p[1]) for i, p in enumerate(props)])
            if pos + count * dt.itemsize > n:
                raise HandStudioError(f"{path}: PLY declares {count} vertices of {dt.itemsize} bytes, "
                                      f"the file holds only {n - pos} bytes of data")
            rec = np.frombuffer(data, dtype=dt, count=count, offset=pos)
            pnames, has_n = _vertex_columns(props, path)
            cols = dt.names
            pts = np.stack([rec[cols[pnames.index(c)]].astype(np.float64) for c in ("x", "y", "z")], axis=1)
            nrm = (np.stack([rec[cols[pnames.index(c)]].astype(np.float64) for c in ("nx", "ny", "nz")], axis=1)
                   if has_n else None)
            return pts, nrm
        if not has_list:
            size = sum(np.dtype(p[1]).itemsize for p in props) * count
            if pos + size > n:
                raise HandStudioError(f"{path}: PLY data ends inside element {name!r}")
            pos += size
            continue
        if count > n - pos:  # every item takes at least one byte
            raise HandStudioError(f"{path}: PLY element {name!r} declares more items than the file holds")
        for _ in range(count):
            for _pname, dtype, ldtype in props:
                if ldtype is None:
                    pos += np.dtype(dtype).itemsize
                else:
                    lsize = np.dtype(ldtype).itemsize
                    if pos + lsize > n:
                        raise HandStudioError(f"{path}: PLY data ends inside element {name!r}")
                    k = int(np.frombuffer(data, dtype=endian + ldtype, count=1, offset=pos)[0])
                    if k < 0:
                        raise HandStudioError(f"{path}: negative list length in PLY element {name!r}")
                    pos += lsize + k * np.dtype(dtype).itemsize
            if pos > n:
                raise HandStudioError(f"{path}: PLY data ends inside element {name!r}")
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------------------------
# XYZ / TXT / CSV
# ---------------------------------------------------------------------------------------
def _read_xyz(data: bytes, path):
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise HandStudioError(f"{path}: not a text file (not UTF-8)") from None
    rows, ncol, first_line = [], None, None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.replace(",", " ").replace(";", " ").replace("\t", " ").split()
        try:
            vals = [float(t) for t in tok]
        except ValueError:
            if not rows and first_line is None:   # one header line ("x y z nx ny nz") is fine
                first_line = lineno
                continue
            raise HandStudioError(f"{path}: line {lineno} is not numbers: {line[:60]!r}") from None
        if ncol is None:
            ncol = len(vals)
            if ncol < 3:
                raise HandStudioError(f"{path}: line {lineno} has {ncol} values, need at least x y z")
        elif len(vals) != ncol:
            raise HandStudioError(f"{path}: line {lineno} has {len(vals)} values, earlier lines {ncol}")
        rows.append(vals)
    if not rows:
        raise HandStudioError(f"{path}: no numeric rows")
    a = np.array(rows, dtype=np.float64)
    pts = a[:, :3]
    nrm = None
    if ncol >= 6:
        cand = a[:, 3:6]
        length = np.linalg.norm(cand, axis=1)
        if np.isfinite(length).all() and np.all(np.abs(length - 1) < 0.1):
            nrm = cand   # columns 4-6 are unit vectors: normals (not colours)
    return pts, nrm


# ---------------------------------------------------------------------------------------
# NPY / NPZ
# ---------------------------------------------------------------------------------------
def _read_npy(data: bytes, path):
    import io
    try:
        obj = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # noqa: BLE001
        raise HandStudioError(f"{path}: not a readable NumPy file ({type(e).__name__}: {e})") from None
    if isinstance(obj, np.ndarray):
        a, nrm = obj, None
    else:
        with obj:
            if "points" not in obj.files:
                raise HandStudioError(f"{path}: NPZ has no 'points' array (has: {', '.join(obj.files) or 'none'})")
            a = obj["points"]
            nrm = obj["normals"] if "normals" in obj.files else None
    if a.dtype.kind not in "fiu":
        raise HandStudioError(f"{path}: points must be numeric, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] not in (3, 6):
        raise HandStudioError(f"{path}: expected an (N, 3) or (N, 6) array (xyz or xyz + normals), got shape {a.shape}")
    if a.shape[1] == 6:
        a, nrm = a[:, :3], a[:, 3:]
    if nrm is not None:
        if nrm.dtype.kind not in "fiu" or nrm.shape != a.shape:
            raise HandStudioError(f"{path}: normals have shape {nrm.shape} (dtype {nrm.dtype}), points {a.shape}")
    return a, nrm


# ---------------------------------------------------------------------------------------
# OBJ
# ---------------------------------------------------------------------------------------
def _read_obj(data: bytes, path):
    text = data.decode("utf-8", errors="replace")
    v, vn = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "v" or tok[0] == "vn":
            if len(tok) < 4:
                raise HandStudioError(f"{path}: line {lineno}: {tok[0]!r} needs three coordinates")
            try:
                xyz = [float(t) for t in tok[1:4]]
            except ValueError:
                raise HandStudioError(f"{path}: line {lineno}: coordinates are not numbers: {line[:60]!r}") from None
            (v if tok[0] == "v" else vn).append(xyz)
    if not v:
        raise HandStudioError(f"{path}: OBJ has no vertices ('v' lines)")
    nrm = np.array(vn) if len(vn) == len(v) else None   # per-vertex normals only
    return np.array(v), nrm


# ---------------------------------------------------------------------------------------
# PCD
# ---------------------------------------------------------------------------------------
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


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
    for c in ("x", "y", "z"):
        if c not in fields:
            raise HandStudioError(f"{path}: PCD has no {c!r} field")
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    width = sum(c for c in counts)
    row_bytes = sum(d.itemsize * c for d, c in zip(dtypes, counts))
    cols = {}
    if mode == "ascii":
        values = data[pos:].decode("ascii").split()
        if len(values) < npts * width:
            raise HandStudioError(f"{path}: PCD declares {npts} points of {width} values, the data holds {len(values)} values")
        a = np.array(values[:npts * width], dtype=np.float64).reshape(npts, width)
        off = 0
        for f, c in zip(fields, counts):
            cols[f] = a[:, off]
            off += c
    elif mode == "binary":
        if pos + npts * row_bytes > n:
            raise HandStudioError(f"{path}: PCD declares {npts} points of {row_bytes} bytes, the file holds {n - pos} bytes")
        dt = np.dtype([(f"f{i}", d, (c,)) for i, (d, c) in enumerate(zip(dtypes, counts))])
        rec = np.frombuffer(data, dtype=dt, count=npts, offset=pos)
        for i, f in enumerate(fields):
            cols[f] = rec[f"f{i}"][:, 0].astype(np.float64)
    elif mode == "binary_compressed":
        if pos + 8 > n:
            raise HandStudioError(f"{path}: PCD compressed data is missing its size words")
        csize, usize = struct.unpack("<II", data[pos:pos + 8])
        if usize != npts * row_bytes:
            raise HandStudioError(f"{path}: PCD uncompressed size {usize} does not match {npts} points of {row_bytes} bytes")
        if pos + 8 + csize > n:
            raise HandStudioError(f"{path}: PCD compressed block ({csize} bytes) runs past the end of the file")
        raw = lzf_decompress(data[pos + 8:pos + 8 + csize], usize, path)
        off = 0
        for f, d, c in zip(fields, dtypes, counts):
            block = np.frombuffer(raw, dtype=d, count=npts * c, offset=off).reshape(npts, c)
            cols[f] = block[:, 0].astype(np.float64)
            off += npts * c * d.itemsize
    else:
        raise HandStudioError(f"{path}: unsupported PCD DATA mode {mode!r} (ascii, binary, binary_compressed)")
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    nrm = None
    if all(c in cols for c in ("normal_x", "normal_y", "normal_z")):
        nrm = np.stack([cols["normal_x"], cols["normal_y"], cols["normal_z"]], axis=1)
    return pts, nrm


def lzf_decompress(src: bytes, expected: int, path="data") -> bytes:
    """LZF (liblzf) decompression, as used by PCD's binary_compressed mode; bounded by `expected`."""
    out = bytearray()
    ip, n = 0, len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:                                  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > n:
                raise HandStudioError(f"{path}: LZF literal runs past the end of the data")
            out += src[ip:ip + length]
            ip += length
        else:                                          # back reference
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    raise HandStudioError(f"{path}: LZF data truncated")
                length += src[ip]
                ip += 1
            if ip >= n:
                raise HandStudioError(f"{path}: LZF data truncated")
            ref = len(out) - ((ctrl & 0x1F) << 8) - 1 - src[ip]
            ip += 1
            length += 2
            if ref < 0:
                raise HandStudioError(f"{path}: LZF back reference before the start of the data")
            if ref + length <= len(out):
                out += out[ref:ref + length]
            else:                                      # overlapping copy
                for _ in range(length):
                    out.append(out[ref])
                    ref += 1
        if len(out) > expected:
            raise HandStudioError(f"{path}: LZF data decompresses to more than the declared {expected} bytes")
    if len(out) != expected:
        raise HandStudioError(f"{path}: LZF data decompresses to {len(out)} bytes, header says {expected}")
    return bytes(out)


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
