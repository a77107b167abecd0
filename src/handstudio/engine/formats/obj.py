"""Wavefront OBJ: the 'v x y z [w]' and 'vn x y z' lines of a file as a point cloud (all
else ignored; normals only if there is one per vertex), and a triangle mesh written as
text (v, vn, f with 1-based v//vn indices): the posed limit mesh of engine.files.export.
"""
from __future__ import annotations

import io
import re

import numpy as np

from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.formats.clouds import cloud_reader, parse_numbers
from handstudio.engine.formats.table import Format, register

_OBJ_LINE = re.compile(rb"^[ \t]*(vn?)[ \t]+([^\r\n]*)$", re.M)


def decode(data: bytes, path):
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
        a = parse_numbers(b" ".join(rows), 3 * len(rows), path, what)
        if a is None:
            raise HandStudioError(f"{path}: OBJ {what} coordinates are not numbers")
        return a.reshape(-1, 3)

    pts = parse(v, "vertex")
    del v
    nrm = parse(vn, "normal") if nvn == nv else None   # per-vertex normals only
    return pts, nrm




def obj_text(vertices, faces, normals=None, comment: str = "") -> str:
    """Wavefront OBJ text: v, vn (if normals), f (1-based, v//vn)."""
    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64) + 1
    buf = io.StringIO()
    for line in (comment or "").splitlines():
        buf.write(f"# {line}\n")
    np.savetxt(buf, V, fmt="v %.9g %.9g %.9g")
    if normals is not None:
        np.savetxt(buf, np.asarray(normals, float), fmt="vn %.7g %.7g %.7g")
        np.savetxt(buf, np.repeat(F, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
    else:
        np.savetxt(buf, F, fmt="f %d %d %d")
    return buf.getvalue()


def write_mesh(path, vertices, faces, normals=None, comment: str = "") -> None:
    """A triangle mesh as OBJ text, atomically."""
    atomic_write_bytes(path, obj_text(vertices, faces, normals, comment).encode("utf-8"))


register(Format("obj", "cloud", "OBJ vertices", (".obj",), read=cloud_reader(decode)))
register(Format("obj", "mesh", "Posed mesh OBJ", (".obj",), write=write_mesh))
