"""Depth images: a 16-bit PNG (pixel value = depth in the camera's units, 0 = no reading)
or a 2-D NPY (integer or float counts in the same units, NaN = no reading), read to
(H, W) float32 metres through a Camera, and written from metres.

Reading checks, before any pixel is decoded, that the file is a regular file of at most
guard.MAX_DEPTH_BYTES and that its size (from the PNG or NPY header) is at most
MAX_DEPTH_SIDE a side and matches the camera; the counts then go through
engine.data.depth.depth_counts_to_metres (finite, non-negative, a plausible median depth
for the unit). Rows of the format table (kind "depth"): "png" and "npy" (an .npy is a
depth image when it is 2-D and not (N, 3) or (N, 6), which are point clouds).
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write, atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import PRESETS, Camera
from handstudio.engine.data.depth import depth_counts_to_metres
from handstudio.engine.formats.table import TABLE, Format, register


def load_depth_image(path, camera: Camera | None = None, depth_unit_m: float | None = None) -> np.ndarray:
    """Read a depth image and convert it to metres.

    path         : a 16-bit PNG (pixel value = depth in camera units, 0 = no reading) or an
                   NPY holding a 2-D integer or float array in the same units (NaN = no
                   reading).
    camera       : its size must match the image; its depth_unit_m converts counts to
                   metres. None: the Kinect v2 preset if the image is 512 x 424, else error.
    depth_unit_m : overrides camera.depth_unit_m (e.g. 1.0 for an NPY already in metres).
    Returns (H, W) float32 metres, 0 where there is no reading.
    Raises HandStudioError naming the file for unreadable, empty, non-2-D, negative,
    wrong-size or implausibly scaled images.
    """
    path = Path(path)
    with guard.memory_guard(path):
        raw = _read_raw_depth(path, None if camera is None else camera.shape)
        return _depth_from_raw(raw, path, camera, depth_unit_m)


def _depth_from_raw(raw, path, camera, depth_unit_m):
    if raw.ndim != 2 or raw.size == 0:
        raise HandStudioError(f"{path}: a depth image must be a non-empty 2-D array, got shape {raw.shape}")
    if camera is None:
        if raw.shape == PRESETS["kinect2"].shape:
            camera = PRESETS["kinect2"]
        else:
            raise HandStudioError(
                f"{path}: image is {raw.shape[1]} x {raw.shape[0]}; give the camera intrinsics "
                "(a preset or fx,fy,cx,cy) for anything but a 512 x 424 Kinect v2 frame")
    if raw.shape != camera.shape:
        raise HandStudioError(
            f"{path}: image is {raw.shape[1]} x {raw.shape[0]} pixels but camera {camera.name} is "
            f"{camera.width} x {camera.height}")
    unit = camera.depth_unit_m if depth_unit_m is None else float(depth_unit_m)
    return depth_counts_to_metres(raw, unit, where=str(path))


MAX_DEPTH_SIDE = 16384          # as Camera: width and height in 1..16384


def _read_raw_depth(path: Path, shape=None) -> np.ndarray:
    """The stored counts of a depth image; `shape` (H, W), if known, is checked from the
    file's header before its pixels are read."""
    st = guard.regular_file(path, "depth image")
    if st.st_size == 0:
        raise HandStudioError(f"{path}: file is empty")
    if st.st_size > guard.MAX_DEPTH_BYTES:
        raise HandStudioError(f"{path}: is {st.st_size >> 20} MiB; a depth image over "
                              f"{guard.MAX_DEPTH_BYTES >> 20} MiB is not read")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        hshape, dtype = guard.npy_info(path, guard.MAX_DEPTH_BYTES)
        if len(hshape) != 2 or 0 in hshape:
            raise HandStudioError(f"{path}: a depth image must be a non-empty 2-D array, got shape {hshape}")
        _check_depth_shape(hshape, shape, path)
        if dtype.kind not in "iuf":
            raise HandStudioError(f"{path}: depth must be integer or float, got dtype {dtype}")
        return guard.read_npy(path, guard.MAX_DEPTH_BYTES, "depth image")
    if suffix == ".png":
        return read_png16(path, shape)
    raise HandStudioError(f"{path}: unsupported depth image type {suffix!r} (use a 16-bit .png or .npy)")


def _check_depth_shape(hshape, shape, path):
    h, w = hshape
    if not (1 <= h <= MAX_DEPTH_SIDE and 1 <= w <= MAX_DEPTH_SIDE):
        raise HandStudioError(f"{path}: image is {w} x {h} pixels; a depth image is at most "
                              f"{MAX_DEPTH_SIDE} pixels a side")
    if shape is not None and tuple(hshape) != tuple(shape):
        raise HandStudioError(f"{path}: image is {w} x {h} pixels but the camera is "
                              f"{shape[1]} x {shape[0]}")


def png_size(path):
    """(H, W) of a PNG from its header (reads no pixels)."""
    path = Path(path)
    fh, _ = guard.open_regular(path, "depth image", guard.MAX_DEPTH_BYTES)
    try:
        with fh, Image.open(fh) as im:
            if im.format != "PNG":
                raise HandStudioError(f"{path}: not a PNG file (format {im.format})")
            return (im.size[1], im.size[0])
    except HandStudioError:
        raise
    except Exception as e:  # noqa: BLE001 - Pillow raises many types on corrupt files
        raise HandStudioError(f"{path}: not a readable PNG image ({type(e).__name__}: {e})") from None


def read_png16(path, shape=None) -> np.ndarray:
    """A single-channel 16-bit PNG as an (H, W) uint16 array (Pillow). Its size, from the
    header, is checked (against `shape` (H, W) if given) before the pixels are decoded."""
    path = Path(path)
    fh, _ = guard.open_regular(path, "depth image", guard.MAX_DEPTH_BYTES)
    try:
        with fh, guard.memory_guard(path), Image.open(fh) as im:
            if im.format != "PNG":
                raise HandStudioError(f"{path}: not a PNG file (format {im.format})")
            _check_depth_shape((im.size[1], im.size[0]), shape, path)
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                im.load()
                a = np.array(im)
            else:
                raise HandStudioError(
                    f"{path}: PNG mode {mode!r} is not a 16-bit single-channel depth image")
    except HandStudioError:
        raise
    except Exception as e:  # noqa: BLE001 - Pillow raises many types on corrupt files
        raise HandStudioError(f"{path}: not a readable PNG image ({type(e).__name__}: {e})") from None
    if a.ndim != 2:
        raise HandStudioError(f"{path}: expected a single-channel image, got shape {a.shape}")
    if a.dtype != np.uint16:
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise HandStudioError(f"{path}: pixel values outside the 16-bit range")
        a = a.astype(np.uint16)
    return a

def depth_counts16(depth_m: np.ndarray, depth_unit_m: float, where) -> np.ndarray:
    """(H, W) metres -> (H, W) uint16 counts: depth / depth_unit_m rounded, 0 where there
    is no reading (NaN, 0, negative); HandStudioError naming `where` for a depth that 16
    bits do not hold. (Every 16-bit depth file HandStudio writes goes through this.)"""
    z = np.asarray(depth_m, dtype=np.float64)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    counts = np.rint(z / depth_unit_m)
    if counts.max(initial=0) > 65535:
        raise HandStudioError(f"{where}: depth {float(z.max()):.3f} m does not fit 16 bits at {depth_unit_m} m per count")
    return counts.astype(np.uint16)


def save_depth_png(path, depth_m: np.ndarray, depth_unit_m: float) -> None:
    """Write (H, W) metres as a 16-bit PNG of counts (depth / depth_unit_m, 0 = no reading),
    atomically."""
    im = Image.fromarray(depth_counts16(depth_m, depth_unit_m, path))
    atomic_write(Path(path), lambda fh: im.save(fh, format="PNG"))


def save_depth_npy(path, depth_m: np.ndarray, depth_unit_m: float) -> None:
    """Write (H, W) metres as a float32 .npy of counts (depth / depth_unit_m, exact; 0 = no
    reading), atomically."""
    z = np.asarray(depth_m)
    counts = np.where(np.isfinite(z) & (z > 0), z, 0) / depth_unit_m
    buf = io.BytesIO()
    np.save(buf, counts.astype(np.float32), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def save_depth_image(path, depth_m: np.ndarray, depth_unit_m: float) -> None:
    """Write (H, W) metres as the depth image format of the suffix (.png or .npy)."""
    TABLE.writer(path, "depth", "a depth image").write(path, depth_m, depth_unit_m)


def is_depth_npy(path) -> bool:
    """An .npy whose header says a 2-D array that is not (N, 3) or (N, 6) (a point cloud)."""
    try:
        shape, _ = guard.npy_info(path)
    except HandStudioError:
        return False  # let the cloud loader report what is wrong
    return len(shape) == 2 and shape[1] not in (3, 6)


register(Format("png", "depth", "16-bit depth PNG", (".png",), read=load_depth_image,
                write=save_depth_png))
register(Format("npy", "depth", "2-D NumPy depth image", (".npy",), read=load_depth_image,
                write=save_depth_npy, detect=is_depth_npy))
