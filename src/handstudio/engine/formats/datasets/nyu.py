"""NYU Hand Pose Dataset (Tompson et al., TOG 2014), as it ships.

    train/ or test/
        joint_data.mat          joint_xyz, joint_uvd (K kinects x F frames x 36 x 3), joint_names
        depth_K_NNNNNNN.png     640 x 480 RGB PNG, frames numbered from 1; K = kinect 1..3
        rgb_K_..., synthdepth_K_...   (not read)

Depth: "the top 8 bits of depth are packed into green and the lower 8 bits into blue"
(the dataset's visualize_example.m): depth_mm = (G << 8) + B. Camera: the dataset's
convert_uvd_to_xyz.m, x = (u / 640 - 0.5) z 1.08836710 and y = (0.5 - v / 480) z 0.817612648
with u, v counted from 1 (convert_depth_to_uvd.m), i.e. fx = 640 / 1.08836710 = 588.0369,
fy = 480 / 0.817612648 = 587.0751 and, for 0-based pixel centres, c = (319, 239); y is up,
so joints are read as (x, -y, z) / 1000 m. joint_xyz is in millimetres.

Principal point. The Python loaders other papers publish NYU joint errors with
(deep-prior-pp, V2V-PoseNet, A2J) use c = (320, 240) with 0-based pixels instead: a frame's
points then lie one pixel off ours (0.8 mm at 0.5 m). HandStudio keeps the dataset's own
MATLAB convention by default (center="matlab", CAMERA) and reads with theirs on request
(center="python", CAMERA_PYTHON; `--nyu-center python` on the command line), so joint
errors can be compared with published numbers. Only the depth-to-points step differs;
joint_xyz is metric either way.

Checks. Every annotated frame asked for must have its depth PNG, and every depth PNG of
the kinect an annotation (a joint_data.mat of fewer frames than PNGs is another take's);
an asked-for frame's joints must be finite where given (NaN: not annotated) and within
+-100 m, and at least one of its scored joints annotated.

The 36 joints: F1..F4 (pinky, ring, middle, index) and TH (thumb), each KNU3_A (the tip),
KNU3_B, KNU2_A, KNU2_B, KNU1_A, KNU1_B (down the finger, two points per phalanx), then
PALM_1..6. In the 21-point layout: a finger's MCP, PIP, DIP, tip are its KNU1_B, KNU2_B,
KNU3_B, KNU3_A, the thumb's CMC, MCP, IP, tip its TH_KNU1_B, TH_KNU2_B, TH_KNU3_B,
TH_KNU3_A. NYU has no wrist joint centre (PALM_1, PALM_2 mark the wrist's two sides): the
layout's wrist is not scored on NYU.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import scipy.io as sio
from PIL import Image

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.formats.datasets.base import (MAX_ANNOTATION, MAX_MAT_BYTES,
                                                     AnnotatedSequence, check_file, chosen,
                                                     layout_from_names, read_png)
from handstudio.engine.formats.depth_image import depth_counts16
from handstudio.engine.model.joint_layout import JOINT_NAMES as LAYOUT_NAMES

CAMERA = Camera(640, 480, 640 / 1.08836710, 480 / 0.817612648, 319.0, 239.0, None, 1e-3, "nyu")
CAMERA_PYTHON = Camera(640, 480, 640 / 1.08836710, 480 / 0.817612648, 320.0, 240.0, None, 1e-3,
                       "nyu")
CENTERS = {"matlab": CAMERA, "python": CAMERA_PYTHON}   # module docstring, "Principal point"
MAT_NAME = "joint_data.mat"
_FINGER = {"pinky": "F1", "ring": "F2", "middle": "F3", "index": "F4", "thumb": "TH"}
JOINT_NAMES = tuple(f"{p}_KNU{k}_{s}" for p in ("F1", "F2", "F3", "F4", "TH")
                    for k in (3, 2, 1) for s in ("A", "B")) + tuple(f"PALM_{i}" for i in range(1, 7))
_MAP = {}
for _f, _p in _FINGER.items():
    names = ("cmc", "mcp", "ip", "tip") if _f == "thumb" else ("mcp", "pip", "dip", "tip")
    for _j, _src in zip(names, ("KNU1_B", "KNU2_B", "KNU3_B", "KNU3_A")):
        _MAP[f"{_f}_{_j}"] = f"{_p}_{_src}"
LAYOUT = layout_from_names(JOINT_NAMES, _MAP)
_FILE = re.compile(r"^depth_(\d)_(\d{7})\.png$")


def decode(path, camera: Camera = CAMERA) -> np.ndarray:
    """(480, 640) uint16 millimetres from an NYU depth PNG (G high byte, B low byte)."""
    a = read_png(Path(path), camera.shape, ("RGB", "RGBA"), "NYU depth image (8-bit RGB)")
    return (a[..., 1].astype(np.uint16) << 8) | a[..., 2].astype(np.uint16)


def is_frame_file(path) -> bool:
    p = Path(path)
    return bool(_FILE.match(p.name)) and (p.parent / MAT_NAME).is_file()


def _load_joints(mat: Path, kinect: int) -> np.ndarray:
    """(F, 36, 3) metres, camera frame (y down), of kinect `kinect` (1-based)."""
    check_file(mat, MAX_MAT_BYTES, "joint_data.mat")
    try:
        info = {name: shape for name, shape, _ in sio.whosmat(str(mat))}
    except Exception as e:  # noqa: BLE001 - any unreadable MAT file
        raise HandStudioError(f"{mat}: not a readable MATLAB file ({type(e).__name__}: {e})") from None
    shape = info.get("joint_xyz")
    if shape is None:
        raise HandStudioError(f"{mat}: has no joint_xyz (has {', '.join(sorted(info)) or 'nothing'})")
    if len(shape) != 4 or shape[2] != len(JOINT_NAMES) or shape[3] != 3 or not shape[0] >= 1:
        raise HandStudioError(f"{mat}: joint_xyz has shape {tuple(shape)}, expected "
                              f"(kinects, frames, {len(JOINT_NAMES)}, 3)")
    if np.prod(shape, dtype=np.int64) * 8 > MAX_MAT_BYTES:
        raise HandStudioError(f"{mat}: joint_xyz {tuple(shape)} is larger than this reader takes")
    if not 1 <= kinect <= shape[0]:
        raise HandStudioError(f"{mat}: has kinects 1..{shape[0]}, not {kinect}")
    try:
        xyz = sio.loadmat(str(mat), variable_names=["joint_xyz"])["joint_xyz"]
    except Exception as e:  # noqa: BLE001
        raise HandStudioError(f"{mat}: joint_xyz does not load ({type(e).__name__}: {e})") from None
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.shape != tuple(shape):
        raise HandStudioError(f"{mat}: joint_xyz loaded as {xyz.shape}, declared {tuple(shape)}")
    j = xyz[kinect - 1] * 1e-3
    j[..., 1] *= -1.0                            # NYU's y is up
    return j


def camera_for(center: str = "matlab") -> Camera:
    """The NYU camera of a principal-point convention: "matlab" (319, 239), the dataset's
    scripts, or "python" (320, 240), the published Python loaders'."""
    if center not in CENTERS:
        raise HandStudioError(f"NYU principal point: 'matlab' (319, 239) or 'python' (320, 240), "
                              f"got {center!r}")
    return CENTERS[center]


def read_nyu(folder, kinect: int = 1, select=None, center: str = "matlab") -> list:
    """[AnnotatedSequence] of one NYU folder (train/ or test/) for camera `kinect`: its
    annotated frames, in order (select: which of them, None for all; engine.formats.sequence.
    parse_frame_selection). center: the principal-point convention (camera_for)."""
    camera = camera_for(center)
    folder = Path(folder)
    if folder.is_file():
        folder = folder.parent
    mat = folder / MAT_NAME
    if not mat.is_file():
        raise HandStudioError(f"{folder}: not an NYU folder (no {MAT_NAME})")
    joints = _load_joints(mat, kinect)
    present = {int(m.group(2)): p for p in folder.iterdir()
               if (m := _FILE.match(p.name)) and int(m.group(1)) == kinect}
    extra = sorted(n for n in present if not 1 <= n <= len(joints))
    if extra:
        raise HandStudioError(f"{present[extra[0]]}: has no annotation: {mat} holds "
                              f"{len(joints)} frames, {len(extra)} depth_{kinect}_*.png "
                              f"beyond them (another take's annotations?)")
    keep = chosen(len(joints), select, str(folder))
    missing = [i for i in keep if (i + 1) not in present]
    if missing:
        raise HandStudioError(f"{folder / f'depth_{kinect}_{missing[0] + 1:07d}.png'}: missing: "
                              f"{len(missing)} of the {len(keep)} annotated frames asked for "
                              f"have no depth image")
    picked = joints[keep]
    _check_joints(picked, mat, keep)
    files = tuple(present[i + 1] for i in keep)
    return [AnnotatedSequence(folder, f"{folder.name}/kinect{kinect}", "", "nyu", camera, files,
                              JOINT_NAMES, LAYOUT, decode, picked,
                              meta={"frame_numbers": [i + 1 for i in keep], "kinect": kinect,
                                    "center": center})]


def _check_joints(j: np.ndarray, mat: Path, frames) -> None:
    """(F, 36, 3) metres of the frames asked for: finite where given (NaN = not annotated),
    within MAX_ANNOTATION mm, and each frame with a scored joint annotated."""
    with np.errstate(invalid="ignore"):
        bad = np.isinf(j) | (np.abs(j) > MAX_ANNOTATION * 1e-3)
    if bad.any():
        f, jj, _ = np.argwhere(bad)[0]
        raise HandStudioError(f"{mat}: joint_xyz of frame {frames[f] + 1} ({JOINT_NAMES[jj]}) is "
                              f"{j[f, jj][bad[f, jj]][0] * 1e3:.6g} mm: no annotation (finite, "
                              f"within +-{MAX_ANNOTATION:g} mm)")
    scored = [k for k in LAYOUT if k >= 0]
    empty = ~np.isfinite(j[:, scored]).all(axis=2).any(axis=1)
    if empty.any():
        f = int(np.argmax(empty))
        raise HandStudioError(f"{mat}: frame {frames[f] + 1} has no annotated joint (joint_xyz "
                              f"is NaN for all of its scored joints; {int(empty.sum())} of the "
                              f"{len(j)} frames asked for)")


def write_nyu(folder, depths_m, joints21_m, kinect: int = 1, kinects: int = 1) -> Path:
    """Write frames in the NYU layout: depth_K_NNNNNNN.png (G/B packed millimetres) and
    joint_data.mat. joints21_m: (F, 21, 3) metres, camera frame; the 36 NYU joints get the
    mapped ones, the in-between points (KNU1_A, KNU2_A) halfway along, and PALM_* the
    wrist (NaN rows if the wrist is NaN). For tests and for converting data."""

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    j21 = np.asarray(joints21_m, dtype=np.float64)
    F = len(j21)
    xyz = np.full((kinects, F, len(JOINT_NAMES), 3), np.nan)
    for k21, src in enumerate(LAYOUT):
        if src >= 0:
            xyz[kinect - 1, :, src] = j21[:, k21]
    for p in ("F1", "F2", "F3", "F4", "TH"):
        a = JOINT_NAMES.index
        xyz[kinect - 1, :, a(f"{p}_KNU1_A")] = 0.5 * (xyz[kinect - 1, :, a(f"{p}_KNU1_B")]
                                                    + xyz[kinect - 1, :, a(f"{p}_KNU2_B")])
        xyz[kinect - 1, :, a(f"{p}_KNU2_A")] = 0.5 * (xyz[kinect - 1, :, a(f"{p}_KNU2_B")]
                                                    + xyz[kinect - 1, :, a(f"{p}_KNU3_B")])
    wrist = j21[:, LAYOUT_NAMES.index("wrist")]
    for i in range(1, 7):
        xyz[kinect - 1, :, JOINT_NAMES.index(f"PALM_{i}")] = wrist
    mm = xyz * 1e3
    mm[..., 1] *= -1.0
    uvd = np.zeros_like(mm)
    uvd[..., 2] = mm[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        uvd[..., 0] = mm[..., 0] / (mm[..., 2] * 1.08836710) * 640 + 320
        uvd[..., 1] = (0.5 - mm[..., 1] / (mm[..., 2] * 0.817612648)) * 480
    sio.savemat(str(folder / MAT_NAME), {"joint_xyz": mm, "joint_uvd": uvd,
                                         "joint_names": np.array(JOINT_NAMES, dtype=object)})
    for i, z in enumerate(depths_m):
        z = np.asarray(z, dtype=np.float64)
        if z.shape != CAMERA.shape:
            raise HandStudioError(f"NYU frame {i}: depth is {z.shape}, NYU frames are {CAMERA.shape}")
        c = depth_counts16(z, 1e-3, f"NYU frame {i}")
        rgb = np.zeros(z.shape + (3,), np.uint8)
        rgb[..., 1] = (c >> 8).astype(np.uint8)
        rgb[..., 2] = (c & 0xFF).astype(np.uint8)
        Image.fromarray(rgb, "RGB").save(str(folder / f"depth_{kinect}_{i + 1:07d}.png"), format="PNG")
    return folder
