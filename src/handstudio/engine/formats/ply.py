"""PLY (Stanford polygon files): point clouds and meshes, the one PLY reader and writer.

Reading (untrusted input, engine.formats.clouds' checks): ascii, binary_little_endian and
binary_big_endian; the vertex element's x y z (and nx ny nz when all three are there),
any other elements before or after it skipped (list elements through the compiled
engine.formats.cloud_kernels.skip_list_element); counts checked against the file's
length before anything is allocated.

Writing: ply_bytes(vertices, faces=None, normals=None, comment="") is binary little
endian, float32 x y z [nx ny nz] and, for a mesh, a face element of uchar-count int
lists. Rows of the format table: "ply" of kind cloud (read, write: a point cloud) and of
kind mesh (write: the posed limit mesh of engine.files.export).
"""
from __future__ import annotations

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.formats import cloud_kernels as ck
from handstudio.engine.formats.clouds import (CLOUD_COMMENT, MAX_HEADER, cloud_reader,
                                              parse_numbers)
from handstudio.engine.formats.table import Format, register

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}




def decode(data: bytes, path):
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
        a = parse_numbers(body[start:stop], count * len(props), path, "PLY vertex rows")
        if a is None:
            raise HandStudioError(f"{path}: PLY vertex rows do not have {len(props)} values each")
        a = a.reshape(count, len(props))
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




def ply_bytes(vertices, faces=None, normals=None, comment: str = "") -> bytes:
    """Binary little-endian PLY: float x y z [nx ny nz] per vertex, and with `faces` (F, 3)
    a face element of uchar-count int lists; each line of `comment` a comment line."""
    V = np.asarray(vertices, np.float32)
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in (comment or "").splitlines()]
    head += [f"element vertex {len(V)}"] + [f"property float {p}" for p in props]
    if faces is not None:
        F = np.asarray(faces, np.int32)
        head += [f"element face {len(F)}", "property list uchar int vertex_indices"]
    head += ["end_header"]
    cols = np.c_[V, np.asarray(normals, np.float32)] if normals is not None else V
    out = [("\n".join(head) + "\n").encode("ascii"), np.ascontiguousarray(cols, "<f4").tobytes()]
    if faces is not None:
        fa = np.empty(len(F), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        fa["n"] = 3
        fa["i"] = F
        out.append(fa.tobytes())
    return b"".join(out)


def write_cloud(path, points, normals=None) -> None:
    """A point cloud (N, 3) metres (+ normals) as binary PLY, atomically."""
    atomic_write_bytes(path, ply_bytes(points, None, normals, CLOUD_COMMENT))


def write_mesh(path, vertices, faces, normals=None, comment: str = "") -> None:
    """A triangle mesh as binary PLY, atomically."""
    atomic_write_bytes(path, ply_bytes(vertices, faces, normals, comment))


register(Format("ply", "cloud", "PLY point cloud", (".ply",),
                read=cloud_reader(decode), write=write_cloud))
register(Format("ply", "mesh", "Posed mesh PLY", (".ply",), write=write_mesh))
