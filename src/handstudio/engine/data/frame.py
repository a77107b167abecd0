"""One observation of a hand: the thing every input path (files, depth images, live
sensors, synthetic data) produces and the fitting consumes."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera


@dataclass(frozen=True, eq=False)
class Frame:
    """A point cloud in the camera frame (OpenCV axes, metres).

    points    : (N, 3) float64     observed surface points, metres
    normals   : (N, 3) float64 or None   unit normals, oriented towards the camera when
                                   they come from a depth image
    camera    : Camera or None     the camera that saw it (None for plain point clouds)
    pixels    : (N, 2) int32 or None     (u, v) = (column, row) of each point in the depth
                                   image it came from
    timestamp : float              seconds (from the start of a recording or the source)
    source    : str                file name or source label, used in messages

    Arrays are made read-only float64 (int32 for pixels); invalid shapes or non-finite
    values raise HandStudioError naming `source`.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    camera: Camera | None = None
    pixels: np.ndarray | None = None
    timestamp: float = 0.0
    source: str = ""

    def __post_init__(self):
        where = self.source or "frame"
        pts = _as_array(self.points, np.float64, where, "points")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise HandStudioError(f"{where}: points must have shape (N, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise HandStudioError(f"{where}: points contain NaN or infinite values")
        object.__setattr__(self, "points", _frozen(pts))
        if self.normals is not None:
            nrm = _as_array(self.normals, np.float64, where, "normals")
            if nrm.shape != pts.shape:
                raise HandStudioError(f"{where}: normals have shape {nrm.shape}, points {pts.shape}")
            if not np.isfinite(nrm).all():
                raise HandStudioError(f"{where}: normals contain NaN or infinite values")
            object.__setattr__(self, "normals", _frozen(nrm))
        if self.pixels is not None:
            pix = _as_array(self.pixels, None, where, "pixels")
            if pix.shape != (pts.shape[0], 2) or not np.issubdtype(pix.dtype, np.integer):
                raise HandStudioError(f"{where}: pixels must be integer (N, 2), got {pix.dtype} {pix.shape}")
            object.__setattr__(self, "pixels", _frozen(pix.astype(np.int32)))
        if self.camera is not None and not isinstance(self.camera, Camera):
            raise HandStudioError(f"{where}: camera must be a Camera, got {type(self.camera).__name__}")
        try:
            ts = float(self.timestamp)
        except (TypeError, ValueError):
            raise HandStudioError(f"{where}: timestamp must be a number, got {self.timestamp!r}") from None
        object.__setattr__(self, "timestamp", ts)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def __len__(self) -> int:
        return self.n_points

    def subset(self, index) -> "Frame":
        """The frame restricted to points[index] (a boolean mask or integer indices)."""
        return replace(self, points=self.points[index],
                       normals=None if self.normals is None else self.normals[index],
                       pixels=None if self.pixels is None else self.pixels[index])

    def with_(self, **changes) -> "Frame":
        return replace(self, **changes)


def _as_array(value, dtype, where, what):
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise HandStudioError(f"{where}: {what} is not a numeric array ({e})") from None


def _frozen(a):
    if a.flags.writeable or not a.flags.c_contiguous:
        a = np.array(a, order="C")  # own copy: never freeze the caller's array
        a.setflags(write=False)
    return a


def limit_points(frames, max_points: int, seed: int = 0) -> tuple:
    """Frames with more than max_points points subsampled to max_points (uniformly without
    replacement, deterministic for `seed`; the order of the kept points is preserved).
    Returns (frames, notes): one note per subsampled frame, in words."""
    if max_points < 1:
        raise HandStudioError(f"max_points must be positive, got {max_points}")
    out, notes = [], []
    for i, fr in enumerate(frames):
        n = fr.n_points
        if n > max_points:
            idx = np.sort(np.random.default_rng(seed + i).choice(n, max_points, replace=False))
            fr = fr.subset(idx)
            notes.append(f"{fr.source or f'frame {i}'}: {n} points subsampled to {max_points}")
        out.append(fr)
    return out, notes
