"""Point clouds as text: XYZ, TXT, CSV, PTS.

Rows of 3 or more numbers (separated by spaces, tabs, commas or semicolons; '#' starts a
comment; one header line allowed); columns 4-6 are normals if they are unit vectors.
Parsed by numpy.loadtxt (C), so memory stays a few times the file's size. Written as
.xyz / .txt: one "x y z [nx ny nz]" row per point, 9 significant digits.
"""
from __future__ import annotations

import io
import re
import warnings

import numpy as np

from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.formats.clouds import cloud_reader
from handstudio.engine.formats.table import Format, register

_SEPARATORS = bytes.maketrans(b",;\t", b"   ")
_COMMENT = re.compile(rb"#[^\n]*")


def decode(data: bytes, path):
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




def write_cloud(path, points, normals=None) -> None:
    """(N, 3) points (+ normals) as text rows, atomically."""
    arr = points if normals is None else np.hstack([points, normals])
    payload = "\n".join(" ".join(f"{x:.9g}" for x in row) for row in arr).encode() + b"\n"
    atomic_write_bytes(path, payload)


register(Format("xyz", "cloud", "XYZ text point cloud", (".xyz", ".txt"),
                read=cloud_reader(decode), write=write_cloud))
register(Format("csv", "cloud", "CSV / PTS text point cloud", (".csv", ".pts"),
                read=cloud_reader(decode)))
