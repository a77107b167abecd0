"""MSRA Hand Gesture dataset, "MSRA15" (Sun et al., CVPR 2015), as it ships.

    cvpr15_MSRAHandGestureDB/P0 .. P8/           9 subjects
        1 2 3 4 5 6 7 8 9 I IP L MP RP T TIP Y/  17 gestures each
            joint.txt                            line 1: N; then N lines of 63 numbers
            000000_depth.bin ... (N files)

From the dataset's readme: 320 x 240 depth, principal point = image centre (160, 120),
focal length 241.42. "Each bin file starts with 6 unsigned int: img_width img_height left
top right bottom. [left, right) and [top, bottom) is the bounding box coordinate in this
depth image. The bin file then stores all the depth pixel values in the bounding box in row
scanning order, which are (right - left) * (bottom - top) floats. The unit is millimeters."
(little-endian uint32 and float32; outside the box: no reading). joint.txt holds 21 joints
(x, y, z) per frame in millimetres: wrist, index_mcp, index_pip, index_dip, index_tip,
middle_*, ring_*, little_*, thumb_mcp, thumb_pip, thumb_dip, thumb_tip, in a frame with
y up and z < 0 in front of the camera (projecting them onto the depth image needs
u = cx + f x / -z, v = cy - f y / -z), so they are read as (x, -y, -z) / 1000 m.
In the 21-point layout: little = pinky, and the four thumb points, root to tip.
"""
from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.formats.datasets.base import (AnnotatedSequence, check_file, chosen,
                                                     layout_from_names, numbers, read_text)
from handstudio.engine.formats.sequence import natural_key

CAMERA = Camera(320, 240, 241.42, 241.42, 160.0, 120.0, None, 1e-3, "msra15")
GESTURES = ("1", "2", "3", "4", "5", "6", "7", "8", "9", "I", "IP", "L", "MP", "RP", "T", "TIP", "Y")
JOINT_NAMES = ("wrist",) + tuple(f"{f}_{j}" for f in ("index", "middle", "ring", "little")
                                 for j in ("mcp", "pip", "dip", "tip")) + tuple(
    f"thumb_{j}" for j in ("mcp", "pip", "dip", "tip"))
_MAP = {"wrist": "wrist", "thumb_cmc": "thumb_mcp", "thumb_mcp": "thumb_pip", "thumb_ip": "thumb_dip",
        "thumb_tip": "thumb_tip"}
for _f, _src in (("index", "index"), ("middle", "middle"), ("ring", "ring"), ("pinky", "little")):
    _MAP.update({f"{_f}_{j}": f"{_src}_{j}" for j in ("mcp", "pip", "dip", "tip")})
LAYOUT = layout_from_names(JOINT_NAMES, _MAP)
JOINT_FILE = "joint.txt"
_BIN = re.compile(r"^(\d+)_depth\.bin$")
HEADER = struct.Struct("<6I")


def decode(path, camera: Camera = CAMERA) -> np.ndarray:
    """(240, 320) float32 millimetres from an MSRA .bin (bounding-box header + floats)."""
    path = Path(path)
    size = check_file(path, 64 << 20, "MSRA depth file")
    if size < HEADER.size:
        raise HandStudioError(f"{path}: truncated: {size} bytes, the header alone is {HEADER.size}")
    raw, _ = guard.open_regular(path, "MSRA depth file", 64 << 20)
    with raw as fh, guard.memory_guard(path):
        w, h, left, top, right, bottom = HEADER.unpack(fh.read(HEADER.size))
        if (h, w) != camera.shape:
            raise HandStudioError(f"{path}: header says a {w} x {h} image, MSRA15 frames are "
                                  f"{camera.width} x {camera.height} (not an MSRA depth file?)")
        if not (left < right <= w and top < bottom <= h):
            raise HandStudioError(f"{path}: bad bounding box [{left}, {right}) x [{top}, {bottom}) "
                                  f"for a {w} x {h} image")
        n = (right - left) * (bottom - top)
        if size != HEADER.size + 4 * n:
            raise HandStudioError(f"{path}: {size} bytes, but a {right - left} x {bottom - top} box "
                                  f"needs {HEADER.size + 4 * n} (truncated or not an MSRA depth file)")
        box = np.frombuffer(fh.read(4 * n), dtype="<f4").reshape(bottom - top, right - left)
    out = np.zeros(camera.shape, dtype=np.float32)
    out[top:bottom, left:right] = box
    return out


def is_frame_file(path) -> bool:
    p = Path(path)
    return bool(_BIN.match(p.name)) and (p.parent / JOINT_FILE).is_file()


def is_gesture_folder(folder) -> bool:
    f = Path(folder)
    return f.is_dir() and (f / JOINT_FILE).is_file() and any(_BIN.match(p.name) for p in f.iterdir())


def read_joint_file(path: Path) -> np.ndarray:
    """(N, 21, 3) metres, camera frame (OpenCV), from an MSRA joint.txt."""
    lines = [ln.split() for ln in read_text(path, "MSRA joint file").splitlines() if ln.strip()]
    if not lines or len(lines[0]) != 1 or not lines[0][0].isdigit():
        raise HandStudioError(f"{path}: first line must be the number of frames")
    n = int(lines[0][0])
    if len(lines) - 1 != n:
        raise HandStudioError(f"{path}: says {n} frames but has {len(lines) - 1} joint lines")
    j = np.stack([numbers(t, f"{path}: line {k + 2}", 3 * len(JOINT_NAMES))
                  for k, t in enumerate(lines[1:])]).reshape(n, len(JOINT_NAMES), 3) * 1e-3
    j[..., 1] *= -1.0
    j[..., 2] *= -1.0
    return j


def _gesture(folder: Path, subject: str, select=None) -> AnnotatedSequence:
    joints = read_joint_file(folder / JOINT_FILE)
    idx = chosen(len(joints), select, str(folder))
    bins = {int(m.group(1)): p for p in folder.iterdir() if (m := _BIN.match(p.name))}
    missing = [i for i in idx if i not in bins]
    if missing:
        raise HandStudioError(f"{folder}: {len(missing)} of the {len(idx)} annotated frames asked "
                              f"for have no depth file (e.g. {missing[0]:06d}_depth.bin)")
    files = tuple(bins[i] for i in idx)
    return AnnotatedSequence(folder, f"{subject}/{folder.name}" if subject else folder.name, subject,
                             "msra", CAMERA, files, JOINT_NAMES, LAYOUT, decode, joints[idx])


def read_msra(path, select=None) -> list:
    """[AnnotatedSequence] of a gesture folder, a subject folder (P0 ... P8: its gestures) or
    the dataset folder (every subject), in natural order. select (None, a slice or indices:
    engine.formats.sequence.parse_frame_selection): the frames of each gesture to read (only
    their depth files must be present)."""
    path = Path(path)
    if path.is_file():
        path = path.parent
    if is_gesture_folder(path):
        return [_gesture(path, path.parent.name if re.match(r"^P\d+$", path.parent.name) else "",
                         select)]
    subs = sorted((p for p in path.iterdir() if p.is_dir()), key=lambda p: natural_key(p.name)) \
        if path.is_dir() else []
    gestures = [g for g in subs if is_gesture_folder(g)]
    if gestures:
        return [_gesture(g, path.name, select) for g in gestures]
    out = []
    for s in subs:
        gs = sorted((g for g in s.iterdir() if is_gesture_folder(g)), key=lambda p: natural_key(p.name))
        out.extend(_gesture(g, s.name, select) for g in gs)
    if not out:
        raise HandStudioError(f"{path}: not an MSRA15 folder (no gesture folder with {JOINT_FILE} "
                              f"and NNNNNN_depth.bin files)")
    return out


def write_msra(folder, depths_m, joints21_m) -> Path:
    """Write frames as one MSRA gesture folder (NNNNNN_depth.bin with the bounding box of the
    valid pixels, and joint.txt) from (F, 21, 3) metres. For tests and converting data."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    j21 = np.asarray(joints21_m, dtype=np.float64)
    lines = [str(len(j21))]
    for i, z in enumerate(depths_m):
        z = np.asarray(z, dtype=np.float64)
        if z.shape != CAMERA.shape:
            raise HandStudioError(f"MSRA frame {i}: depth is {z.shape}, MSRA15 frames are {CAMERA.shape}")
        mm = np.where(np.isfinite(z) & (z > 0), z * 1e3, 0.0).astype(np.float32)
        v, u = np.nonzero(mm)
        if len(v) == 0:
            raise HandStudioError(f"MSRA frame {i}: no valid depth")
        top, bottom, left, right = int(v.min()), int(v.max()) + 1, int(u.min()), int(u.max()) + 1
        with open(folder / f"{i:06d}_depth.bin", "wb") as fh:
            fh.write(HEADER.pack(CAMERA.width, CAMERA.height, left, top, right, bottom))
            fh.write(np.ascontiguousarray(mm[top:bottom, left:right]).astype("<f4").tobytes())
        j = np.empty((len(JOINT_NAMES), 3))
        for k, src in enumerate(LAYOUT):
            j[src] = j21[i, k]
        j = j * 1e3
        j[:, 1] *= -1.0
        j[:, 2] *= -1.0
        lines.append(" ".join(f"{x:.6f}" for x in j.ravel()))
    (folder / JOINT_FILE).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return folder
