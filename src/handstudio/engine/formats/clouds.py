"""Point-cloud files: the two entry points and what every cloud reader shares.

    load_points(path, units="m") -> Frame (camera None, source = the file name)
    save_points(path, frame_or_points, normals=None)   .ply (binary), .npy, .xyz / .txt

Both pick the format by the file's suffix from the format table (engine.formats.table,
kind "cloud"): PLY, ascii or binary, with or without normals (engine.formats.ply),
XYZ/TXT/CSV/PTS text (engine.formats.text), NPY/NPZ (engine.formats.numpy_cloud), OBJ
vertices and per-vertex normals (engine.formats.obj) and PCD, ascii, binary or
binary_compressed (engine.formats.pcd).

All readers are small, bounded and written for untrusted input. Files come in through
engine.core.guard (regular files only, at most guard.MAX_CLOUD_BYTES, MemoryError turned
into HandStudioError); counts in headers are checked against the file's length before
anything is allocated (at most guard.MAX_POINTS points); NPY/NPZ headers are checked before
their data is read and never unpickled; the loops that cannot be vectorised (PLY list
elements, LZF) are compiled (engine.formats.cloud_kernels); text is parsed by NumPy's C
parsers. Every failure surfaces as HandStudioError naming the file and what is wrong.
Coordinates are metres; `units="mm"` converts, and coordinates beyond MAX_PLAUSIBLE_M are
rejected as "probably millimetres". `cloud_reader(decode)` makes a format's reader of
these checks and its decode(bytes, path) -> (points, normals).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.frame import Frame
from handstudio.engine.formats.table import TABLE

MAX_PLAUSIBLE_M = 50.0
MAX_HEADER = 1 << 16
UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
CLOUD_COMMENT = "written by HandStudio (metres)"


def cloud_suffixes() -> tuple:
    """The suffixes load_points reads (".ply", ".xyz", ...), from the format table."""
    return TABLE.suffixes("cloud")


def _check_units(units: str) -> None:
    if units not in UNITS and units != "auto":
        raise HandStudioError(f"unknown units {units!r} (m, mm, cm, auto)")


def load_points(path, units: str = "m") -> Frame:
    """Read a point cloud file into a Frame (points (N, 3) metres, normals (N, 3) or None).

    units : "m" (default), "mm", "cm" or "auto" (mm if coordinates exceed MAX_PLAUSIBLE_M).
    Raises HandStudioError for unreadable, empty, malformed, NaN-containing or
    implausibly scaled files. PCD points that are NaN (organised clouds' holes) are dropped.
    """
    path = Path(path)
    _check_units(units)
    fmt = TABLE.find(path, "cloud")
    if fmt is None:
        raise HandStudioError(f"{path}: unsupported point-cloud type {path.suffix.lower()!r} "
                              f"(supported: {', '.join(cloud_suffixes())})")
    return fmt.read(path, units=units)


def cloud_reader(decode, from_path: bool = False, drop_nan: bool = False):
    """A cloud format's reader, read(path, units="m") -> Frame, around its decoder.

    decode    : decode(data: bytes, path) -> (points, normals or None); with from_path,
                decode(path) (a format that reads its own header first: NPY/NPZ)
    drop_nan  : drop points with NaN coordinates (PCD's organised clouds) instead of
                refusing the file"""
    def read(path, units: str = "m") -> Frame:
        path = Path(path)
        _check_units(units)
        with guard.memory_guard(path), np.errstate(invalid="ignore", over="ignore"):
            if from_path:
                st = guard.regular_file(path, "point-cloud file")
                if st.st_size == 0:
                    raise HandStudioError(f"{path}: file is empty")
                pts, nrm = decode(path)
            else:
                data = guard.read_bytes(path, guard.MAX_CLOUD_BYTES, "point-cloud file")
                if not data:
                    raise HandStudioError(f"{path}: file is empty")
                try:
                    pts, nrm = decode(data, path)
                except (HandStudioError, MemoryError):
                    raise
                except Exception as e:  # noqa: BLE001 - malformed input of any kind is the file's fault
                    raise HandStudioError(f"{path}: malformed {path.suffix[1:].upper()} file "
                                          f"({type(e).__name__}: {e})") from None
                del data
            return _finish(pts, nrm, path, units, drop_nan=drop_nan)

    return read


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


def parse_numbers(text: bytes, expected: int, path, what):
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


def save_points(path, points, normals=None) -> None:
    """Write a Frame or (N, 3) points (+ optional (N, 3) normals) as .ply (binary little
    endian, float32 x y z [nx ny nz]), .npy ((N, 3) or (N, 6) float64) or .xyz / .txt
    (text), by the suffix (the format table's cloud writers). Written atomically
    (temporary file, then rename)."""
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
    TABLE.writer(path, "cloud", "a point cloud").write(path, pts, nrm)
