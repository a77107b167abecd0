"""Public depth-hand datasets as they ship: NYU, ICVL, MSRA15, HANDS2017/BigHand2.2M.

    seqs = open_dataset("cvpr15_MSRAHandGestureDB/P3")          # format recognised
    seqs = open_dataset("nyu/test", format="nyu")
    for s in seqs: s.frame(0), s.joints21(0)                     # Frame; (21, 3) metres

Each reader gives AnnotatedSequence objects (engine.formats.datasets.base): FrameSequences
(engine.formats.sequence) with the dataset's camera and depth encoding, and its joints in
metres in the camera frame. The formats, their cameras and encodings are described in each
module. Rows of the format table: per dataset, kind "dataset" (its annotation file or
folder: open_dataset) and kind "frame" (one of its frame files, read with its camera).
"""
from __future__ import annotations

from functools import partial
from pathlib import Path

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import depth_counts_to_metres, depth_to_frame
from handstudio.engine.formats.datasets import bighand, icvl, msra, nyu
from handstudio.engine.formats.datasets.base import AnnotatedSequence
from handstudio.engine.formats.table import TABLE, Format, register

FORMATS = {"nyu": nyu, "icvl": icvl, "msra": msra, "bighand": bighand}
ALIASES = {"msra15": "msra", "hands2017": "bighand", "bighand2.2m": "bighand"}
_READERS = {"nyu": nyu.read_nyu, "icvl": icvl.read_icvl, "msra": msra.read_msra,
            "bighand": bighand.read_bighand}

__all__ = ["FORMATS", "AnnotatedSequence", "detect_format", "open_dataset", "format_name",
           "group_by_subject", "frame_format", "load_dataset_frame"]


def format_name(name: str) -> str:
    """The canonical format name of `name` (nyu, icvl, msra, bighand, or an alias)."""
    key = str(name).strip().lower()
    key = ALIASES.get(key, key)
    if key not in FORMATS:
        raise HandStudioError(f"unknown dataset format {name!r} (choose one of "
                              f"{', '.join(FORMATS)}; also msra15, hands2017)")
    return key


def detect_format(path) -> str | None:
    """The dataset format of a file or folder, recognised from its layout, else None."""
    p = Path(path)
    if p.is_file():
        if p.name == nyu.MAT_NAME or nyu.is_frame_file(p):
            return "nyu"
        if p.name == msra.JOINT_FILE or msra.is_frame_file(p):
            return "msra"
        if icvl.is_labels_file(p) or icvl.is_frame_file(p):
            return "icvl"
        if bighand.is_annotation_file(p) or bighand.is_frame_file(p):
            return "bighand"
        return None
    if not p.is_dir():
        return None
    if (p / nyu.MAT_NAME).is_file():
        return "nyu"
    if msra.is_gesture_folder(p):
        return "msra"
    if any(icvl.is_labels_file(f) for f in icvl.labels_files(p)):
        return "icvl"
    if any(bighand.is_annotation_file(f) for f in bighand.annotation_files(p)):
        return "bighand"
    subs = [q for q in p.iterdir() if q.is_dir() and not q.name.startswith(".")]
    for q in subs:                                  # an MSRA subject or the whole dataset
        if msra.is_gesture_folder(q) or any(msra.is_gesture_folder(g) for g in q.iterdir() if g.is_dir()):
            return "msra"
    return None


def open_dataset(path, format: str | None = None, select=None,
                 nyu_center: str = "matlab") -> list:
    """[AnnotatedSequence] of a dataset file or folder in `format` (None: recognised from
    the layout; HandStudioError if it is not one of the formats).

    select     : None (every frame), or a slice or indices (engine.formats.sequence.
                 parse_frame_selection): the frames of each sequence to read; the readers
                 stream their annotation files and parse and check only these frames
    nyu_center : NYU's principal-point convention, "matlab" (319, 239; default) or
                 "python" (320, 240; engine.formats.datasets.nyu.camera_for)"""
    p = Path(path)
    if not p.exists():
        raise HandStudioError(f"{p}: no such file or folder")
    fmt = format_name(format) if format else detect_format(p)
    if fmt is None:
        raise HandStudioError(f"{p}: not a dataset HandStudio recognises (NYU, ICVL, MSRA15, "
                              f"HANDS2017/BigHand); give --format if it is one")
    if fmt == "nyu":
        return nyu.read_nyu(p, select=select, center=nyu_center)
    nyu.camera_for(nyu_center)                      # a bad name is said for every format
    return _READERS[fmt](p, select=select)


def group_by_subject(seqs) -> list:
    """[(subject name, [sequences])] in order; sequences without a subject are their own."""
    out = {}
    for s in seqs:
        out.setdefault(s.subject or s.name, []).append(s)
    return list(out.items())


def frame_format(path) -> str | None:
    """The format of a single dataset frame file (recognised from its name and the
    annotation beside it), else None. Cheap: no annotation is read."""
    row = TABLE.find(path, "frame")
    return None if row is None else row.name


def load_dataset_frame(path, options=None):
    """The Frame of one dataset frame file with its dataset's camera and encoding, or None
    if `path` is not a recognised dataset frame."""
    row = TABLE.find(path, "frame")
    return None if row is None else row.read(path, options)


def _read_frame(mod, path, options=None):
    """Frame file `path` of the dataset `mod` (its camera and encoding)."""
    cam = mod.CAMERA
    z = depth_counts_to_metres(mod.decode(Path(path), cam), cam.depth_unit_m, where=str(path))
    return depth_to_frame(z, cam, options, source=str(path))


def _detects(name, path) -> bool:
    return detect_format(path) == name


_TITLES = {"nyu": ("NYU hand pose dataset", (".mat",), (nyu.MAT_NAME,)),
           "msra": ("MSRA15 hand gesture dataset", (".txt",), (msra.JOINT_FILE,)),
           "icvl": ("ICVL hand posture dataset", (".txt",), ("labels.txt", "test_seq_*.txt")),
           "bighand": ("HANDS2017 / BigHand2.2M", (".txt",), ("*Annotation*.txt",))}
_FRAME_SUFFIXES = {"nyu": (".png",), "msra": (".bin",), "bighand": (".png",), "icvl": (".png",)}

for _name, (_title, _suffixes, _patterns) in _TITLES.items():
    register(Format(_name, "dataset", _title, _suffixes, folder=True,
                    read=partial(open_dataset, format=_name), detect=partial(_detects, _name),
                    patterns=_patterns))
for _name in ("nyu", "msra", "bighand", "icvl"):          # frame_format's order
    register(Format(_name, "frame", f"{_TITLES[_name][0]} frame", _FRAME_SUFFIXES[_name],
                    read=partial(_read_frame, FORMATS[_name]), detect=FORMATS[_name].is_frame_file))
