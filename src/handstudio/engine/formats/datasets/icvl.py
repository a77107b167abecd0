"""ICVL Hand Posture Dataset (Tang et al., CVPR 2014), as it ships.

    Training/labels.txt                 one line per frame: RELPATH u1 v1 d1 ... u16 v16 d16
    Training/Depth/SEQUENCE/image_NNNN.png
    Testing/test_seq_1.txt, test_seq_2.txt   (the same line format)
    Testing/Depth/test_seq_1/image_NNNN.png

Depth: 16-bit single-channel PNG, 320 x 240, millimetres. Camera: f = 241.42,
c = (160, 120) (the values every ICVL loader uses). Labels are image coordinates: u, v in
pixels, d in millimetres; they become camera-frame points x = (u - cx) d / fx,
y = (v - cy) d / fy, z = d. RELPATH is relative to the Depth folder beside the labels file
(or to the labels file's own folder).

The 16 joints: Palm, then Thumb, Index, Middle, Ring, Pinky each root, mid, tip. In the
21-point layout (a positional mapping; ICVL does not define its joints further): a finger's
root, mid, tip are its MCP, PIP, tip, the thumb's its MCP, IP, tip; the palm centre is not
the wrist, so ICVL scores 15 joints (no wrist, no DIPs, no thumb CMC).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.formats.datasets.base import (AnnotatedSequence, annotation_index,
                                                     annotation_numbers, chosen, first_line_fields,
                                                     decode_png16, layout_from_names)
from handstudio.engine.formats.depth_image import save_depth_png
from handstudio.engine.formats.sequence import natural_key
from handstudio.engine.model.joint_layout import JOINT_NAMES as L

CAMERA = Camera(320, 240, 241.42, 241.42, 160.0, 120.0, None, 1e-3, "icvl")
FINGERS = ("Thumb", "Index", "Middle", "Ring", "Pinky")
JOINT_NAMES = ("Palm",) + tuple(f"{f}_{p}" for f in FINGERS for p in ("root", "mid", "tip"))
_MAP = {"thumb_mcp": "Thumb_root", "thumb_ip": "Thumb_mid", "thumb_tip": "Thumb_tip"}
for _f in FINGERS[1:]:
    _MAP.update({f"{_f.lower()}_mcp": f"{_f}_root", f"{_f.lower()}_pip": f"{_f}_mid",
                 f"{_f.lower()}_tip": f"{_f}_tip"})
LAYOUT = layout_from_names(JOINT_NAMES, _MAP)
LABEL_FILE = re.compile(r"^(labels|test_seq_\d+)\.txt$")
decode = decode_png16


def is_labels_file(path) -> bool:
    return first_line_fields(path, 1 + 3 * len(JOINT_NAMES))


def labels_files(folder: Path) -> list:
    return sorted((p for p in Path(folder).iterdir() if LABEL_FILE.match(p.name) and p.is_file()),
                  key=lambda p: natural_key(p.name))


def is_frame_file(path) -> bool:
    """A PNG under a "Depth" folder whose parent holds an ICVL labels file."""
    p = Path(path)
    if p.suffix.lower() != ".png":
        return False
    for parent in p.parents:
        if parent.name == "Depth":
            return any(LABEL_FILE.match(q.name) for q in parent.parent.glob("*.txt"))
    return False


def read_icvl(path, select=None) -> list:
    """[AnnotatedSequence], one per sequence folder named in the labels (a labels file, or a
    folder holding labels.txt / test_seq_N.txt). select (None, a slice or indices: engine.
    formats.sequence.parse_frame_selection): the frames of each sequence to read; only their
    labels are parsed and checked, only their depth files must be present."""
    path = Path(path)
    files = [path] if path.is_file() else labels_files(path)
    if not files:
        raise HandStudioError(f"{path}: not an ICVL folder (no labels.txt or test_seq_N.txt)")
    out = []
    for lf in files:
        out.extend(_read_labels(lf, select))
    return out


def _read_labels(lf: Path, select=None) -> list:
    """The sequences of one labels file, streamed: a first pass lists the lines and their
    sequences (annotation_index), a second parses the labels of the selected frames."""
    base = lf.parent / "Depth"
    if not base.is_dir():
        base = lf.parent
    n = 3 * len(JOINT_NAMES)
    lines, names = annotation_index(lf, "ICVL labels file", n)
    if not lines:
        raise HandStudioError(f"{lf}: has no labelled frames")
    groups = {}
    for i, name in enumerate(names):
        seq = name.split("/", 1)[0] if "/" in name else lf.stem
        groups.setdefault(seq, []).append(i)
    del names
    picked = []                                # (sequence, [row indices]) in sequence order
    for seq in sorted(groups, key=natural_key):
        rows = groups[seq]
        picked.append((seq, [rows[j] for j in chosen(len(rows), select, f"{lf}: {seq}")]))
    rows = sorted({r for _, sel in picked for r in sel})    # in the file's order, once each
    names, uvd = annotation_numbers(lf, "ICVL labels file", [lines[r] for r in rows], n)
    at = {r: j for j, r in enumerate(rows)}
    out = []
    for seq, sel in picked:
        files = [base / names[at[r]] for r in sel]
        for j, (f, r) in enumerate(zip(files, sel)):
            if not f.is_file():
                raise HandStudioError(f"{lf}: line {lines[r]}: labelled frame {f} is missing "
                                      f"(frame {j} of the {len(sel)} of {seq} asked for)")
        u = uvd[[at[r] for r in sel]].reshape(len(sel), -1, 3)
        out.append(AnnotatedSequence(base / seq if (base / seq).is_dir() else lf.parent, seq, "",
                                     "icvl", CAMERA, tuple(files), JOINT_NAMES, LAYOUT,
                                     decode, uvd_to_xyz(u, CAMERA),
                                     meta={"labels": str(lf), "lines": [lines[r] for r in sel]}))
    return out


def uvd_to_xyz(uvd: np.ndarray, camera: Camera) -> np.ndarray:
    """(..., 3) pixels + millimetres -> metres in the camera frame."""
    z = uvd[..., 2] * 1e-3
    return np.stack([(uvd[..., 0] - camera.cx) / camera.fx * z, (uvd[..., 1] - camera.cy) / camera.fy * z,
                     z], axis=-1)


def xyz_to_uvd(xyz: np.ndarray, camera: Camera) -> np.ndarray:
    z = xyz[..., 2]
    return np.stack([xyz[..., 0] / z * camera.fx + camera.cx, xyz[..., 1] / z * camera.fy + camera.cy,
                     z * 1e3], axis=-1)


def write_icvl(folder, depths_m, joints21_m, sequence: str = "seq01", labels: str = "labels.txt") -> Path:
    """Write frames in the ICVL layout (FOLDER/labels.txt, FOLDER/Depth/SEQUENCE/image_NNNN.png)
    from (F, 21, 3) metres; the palm is written as the mean of the wrist and the middle MCP.
    Appends to an existing labels file. For tests and for converting data."""
    folder = Path(folder)
    d = folder / "Depth" / sequence
    d.mkdir(parents=True, exist_ok=True)
    j21 = np.asarray(joints21_m, dtype=np.float64)
    lines = []
    for i, z in enumerate(depths_m):
        save_depth_png(d / f"image_{i:04d}.png", z, CAMERA.depth_unit_m)
        j = np.empty((len(JOINT_NAMES), 3))
        j[0] = 0.5 * (j21[i, L.index("wrist")] + j21[i, L.index("middle_mcp")])
        for k, src in enumerate(LAYOUT):
            if src >= 0:
                j[src] = j21[i, k]
        uvd = xyz_to_uvd(j, CAMERA)
        lines.append(f"{sequence}/image_{i:04d}.png " + " ".join(f"{x:.6f}" for x in uvd.ravel()))
    with open(folder / labels, "a", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    return folder
