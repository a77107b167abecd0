"""Point clouds as NumPy files: an (N, 3) or (N, 6) (xyz + normals) .npy, or an .npz with
'points' (and 'normals'); headers checked before any data is read, other members never
read, nothing unpickled (engine.core.guard). Written as .npy, (N, 3) or (N, 6) float64.

(A 2-D .npy of another shape is a depth image: engine.formats.depth_image.)
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.formats.clouds import cloud_reader
from handstudio.engine.formats.table import Format, register


def decode(path):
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




def write_cloud(path, points, normals=None) -> None:
    """(N, 3) points (+ normals: (N, 6)) as a float64 .npy, atomically."""
    buf = io.BytesIO()
    np.save(buf, points if normals is None else np.hstack([points, normals]), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


register(Format("npy", "cloud", "NumPy point cloud (N x 3 or N x 6)", (".npy",),
                read=cloud_reader(decode, from_path=True), write=write_cloud))
register(Format("npz", "cloud", "NumPy point cloud archive ('points', 'normals')", (".npz",),
                read=cloud_reader(decode, from_path=True)))
