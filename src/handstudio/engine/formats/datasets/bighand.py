"""BigHand2.2M (Yuan et al., CVPR 2017) as the HANDS 2017 challenge ships it.

    training/Training_Annotation.txt    one line per frame: NAME x1 y1 z1 ... x21 y21 z21
    training/images/image_D00000001.png 640 x 480 16-bit PNG, millimetres

Camera: the Intel RealSense SR300 it was captured with, fx = 475.065948, fy = 475.065857,
c = (315.944855, 245.287079) (the intrinsics the dataset's authors use: uvd2xyz with
x = (u - u0) z / fx, y = (v - v0) z / fy). Joints are millimetres in that camera frame
(x right, y down, z forward), in the HANDS 2017 order
[Wrist, TMCP, IMCP, MMCP, RMCP, PMCP, TPIP, TDIP, TTIP, IPIP, IDIP, ITIP, MPIP, MDIP, MTIP,
RPIP, RDIP, RTIP, PPIP, PDIP, PTIP]; in the 21-point layout the thumb's TMCP, TPIP, TDIP,
TTIP are its CMC, MCP, IP and tip. Frame names are resolved in images/ beside the
annotation file, else beside it.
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

CAMERA = Camera(640, 480, 475.065948, 475.065857, 315.944855, 245.287079, None, 1e-3, "sr300-hands2017")
JOINT_NAMES = ("Wrist", "TMCP", "IMCP", "MMCP", "RMCP", "PMCP", "TPIP", "TDIP", "TTIP", "IPIP", "IDIP",
               "ITIP", "MPIP", "MDIP", "MTIP", "RPIP", "RDIP", "RTIP", "PPIP", "PDIP", "PTIP")
_MAP = {"wrist": "Wrist", "thumb_cmc": "TMCP", "thumb_mcp": "TPIP", "thumb_ip": "TDIP", "thumb_tip": "TTIP"}
for _f, _c in (("index", "I"), ("middle", "M"), ("ring", "R"), ("pinky", "P")):
    _MAP.update({f"{_f}_{j.lower()}": f"{_c}{j}" for j in ("MCP", "PIP", "DIP", "TIP")})
LAYOUT = layout_from_names(JOINT_NAMES, _MAP)
ANNOTATION = re.compile(r"^.*annotation.*\.txt$", re.IGNORECASE)
FRAME = re.compile(r"^image_D\d+\.png$")
decode = decode_png16


def annotation_files(folder: Path) -> list:
    return sorted(p for p in Path(folder).iterdir() if ANNOTATION.match(p.name) and p.is_file())


def is_annotation_file(path) -> bool:
    return first_line_fields(path, 1 + 3 * len(JOINT_NAMES))


def is_frame_file(path) -> bool:
    p = Path(path)
    if not FRAME.match(p.name):
        return False
    for folder in (p.parent, p.parent.parent):
        if any(ANNOTATION.match(q.name) for q in folder.glob("*.txt")):
            return True
    return False


def read_bighand(path, select=None) -> list:
    """[AnnotatedSequence] of an annotation file, or of the annotation files in a folder.
    select (None, a slice or indices: engine.formats.sequence.parse_frame_selection): the frames
    of each file to read; only their annotations are parsed and checked, only their images
    must be present."""
    path = Path(path)
    files = [path] if path.is_file() else annotation_files(path)
    if not files:
        raise HandStudioError(f"{path}: not a HANDS2017/BigHand folder (no *Annotation*.txt)")
    return [_read(f, select) for f in files]


def _read(af: Path, select=None) -> AnnotatedSequence:
    """One annotation file, streamed: a first pass lists its lines (each frame once), a
    second parses the selected frames' joints."""
    images = af.parent / "images"
    base = images if images.is_dir() else af.parent
    n = 3 * len(JOINT_NAMES)
    lines, _ = annotation_index(af, "BigHand annotation file", n)
    if not lines:
        raise HandStudioError(f"{af}: has no annotated frames")
    wanted = [lines[j] for j in chosen(len(lines), select, str(af))]
    read = sorted(set(wanted))                   # in the file's order, each line once
    names, joints = annotation_numbers(af, "BigHand annotation file", read, n)
    at = {k: j for j, k in enumerate(read)}
    back = [at[k] for k in wanted]               # the selection's order (e.g. 5,1,9)
    files = [base / names[j] for j in back]
    for j, (f, k) in enumerate(zip(files, wanted)):
        if not f.is_file():
            raise HandStudioError(f"{af}: line {k}: annotated frame {f} is missing (frame {j} "
                                  f"of the {len(files)} asked for)")
    return AnnotatedSequence(base, af.stem, "", "bighand", CAMERA, tuple(files), JOINT_NAMES,
                             LAYOUT, decode, joints[back].reshape(len(files), -1, 3) * 1e-3,
                             meta={"annotation": str(af), "lines": wanted})


def write_bighand(folder, depths_m, joints21_m, annotation: str = "Training_Annotation.txt") -> Path:
    """Write frames in the HANDS2017 layout (FOLDER/ANNOTATION, FOLDER/images/image_DNNNNNNNN.png)
    from (F, 21, 3) metres. For tests and for converting data."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    j21 = np.asarray(joints21_m, dtype=np.float64)
    lines = []
    for i, z in enumerate(depths_m):
        name = f"image_D{i + 1:08d}.png"
        save_depth_png(folder / "images" / name, z, CAMERA.depth_unit_m)
        j = np.empty((len(JOINT_NAMES), 3))
        for k, src in enumerate(LAYOUT):
            j[src] = j21[i, k]
        lines.append(name + "\t" + "\t".join(f"{x:.6f}" for x in (j * 1e3).ravel()))
    (folder / annotation).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return folder
