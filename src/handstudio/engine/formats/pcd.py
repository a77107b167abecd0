"""PCD (the Point Cloud Library's files): ascii, binary and binary_compressed (LZF, through
the compiled engine.formats.cloud_kernels.lzf_kernel), fields x y z (and normal_x/y/z);
points that are NaN (an organised cloud's holes) are dropped. Declared sizes are checked
against the file, and an LZF block may inflate at most LZF_INFLATE_RATIO times.
"""
from __future__ import annotations

import struct

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.formats import cloud_kernels as ck
from handstudio.engine.formats.clouds import MAX_HEADER, cloud_reader, parse_numbers
from handstudio.engine.formats.table import Format, register

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
LZF_INFLATE_RATIO, LZF_INFLATE_SLACK = 32, 4 << 20   # real clouds inflate 1-20x (NaN holes)


def decode(data: bytes, path):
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
        a = parse_numbers(body[:stop], npts * width, path, "PCD values")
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


register(Format("pcd", "cloud", "PCD point cloud", (".pcd",), read=cloud_reader(decode, drop_nan=True)))
