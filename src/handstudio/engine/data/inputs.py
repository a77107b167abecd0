"""Turn what a user names on the command line into engine Frames.

A path may be a recording folder (camera.json), a RealSense recording (.bag, .db3), a
public dataset's file or folder (NYU, ICVL, MSRA15, HANDS2017; engine.data.datasets), a
depth image (16-bit PNG, or a 2-D NPY), or a point cloud (any format
engine.data.pointclouds reads; an NPY of shape (N, 3) or (N, 6)). `--frames` picks frames
of each recording (parse_frame_selection: START:STOP:STEP or indices).
Depth images need a camera: `--camera PRESET` or `--intrinsics fx,fy,cx,cy` with
`--depth-unit MM_PER_UNIT`; a recording folder carries its own, and so does a frame file
named inside one (unless a camera is given). A subject folder (subject.json and/or
recording sub-folders) gives its recordings' frames; a dataset folder is refused here (a
fit is of one subject; engine.fit.dataset fits a dataset subject by subject, and
is_dataset_folder tells the command line which it was given).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path


from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.depth import DepthOptions, depth_to_frame, load_depth_image
from handstudio.engine.data.pointclouds import load_points
from handstudio.engine.data.recording import (SUBJECT_NAME, is_recording, natural_key,
                                              open_recording, read_recording, read_subject)


def _is_depth_file(path: Path) -> bool:
    if path.suffix.lower() == ".png":
        return True
    if path.suffix.lower() == ".npy":
        try:
            shape, _ = guard.npy_info(path)
        except HandStudioError:
            return False  # let the cloud loader report what is wrong
        return len(shape) == 2 and shape[1] not in (3, 6)
    return False


def _is_subject(folder: Path) -> bool:
    return (folder / SUBJECT_NAME).is_file() or any(
        q.is_dir() and is_recording(q) for q in folder.iterdir())


def is_dataset_folder(path) -> bool:
    """True for a dataset folder: not a recording or a subject itself, with sub-folders
    that are subjects or recordings (what `handstudio fit DATASET` fits subject by subject)."""
    folder = Path(path)
    if not folder.is_dir() or is_recording(folder) or (folder / SUBJECT_NAME).is_file():
        return False
    subs = [q for q in folder.iterdir() if q.is_dir() and not q.name.startswith(".")]
    if any(is_recording(q) for q in subs):
        return False                      # a subject folder (its recordings)
    return any(_is_subject(q) for q in subs)


def _subject_recordings(folder: Path) -> list:
    """The recordings of a subject folder (subject.json and/or recording sub-folders), []
    if it is not one; a dataset folder (sub-folders that are subjects) is refused."""
    subs = sorted((q for q in folder.iterdir() if q.is_dir() and not q.name.startswith(".")),
                  key=lambda q: natural_key(q.name))
    if (folder / SUBJECT_NAME).is_file() or any(is_recording(q) for q in subs):
        return list(read_subject(folder).recordings)
    subjects = [q.name for q in subs if _is_subject(q) or is_recording(q)]
    if subjects:
        raise HandStudioError(
            f"{folder}: a dataset folder ({len(subjects)} subjects): fit it on its own "
            f"(handstudio fit DATASET --out RESULTS_DIR fits every subject), or name one "
            f"subject's folder, e.g. {folder / subjects[0]}")
    return []


def _in_recording(path: Path):
    """(Recording, index) if `path` is one of the frames of the recording folder it is in,
    else (None, -1)."""
    if not is_recording(path.parent):
        return None, -1
    try:
        rec = read_recording(path.parent)
    except HandStudioError:
        if _is_depth_file(path):
            raise                          # its camera is what is missing: say why
        return None, -1
    target = path.resolve()
    for i, f in enumerate(rec.files):
        if Path(f).resolve() == target:
            return rec, i
    return None, -1


def parse_frame_selection(text) -> object:
    """`--frames` text -> a slice or a list of indices: "0:300:10", "::5", "7", "1,4,9".
    None/"" -> None (every frame)."""
    if text is None or (isinstance(text, str) and not text.strip()):
        return None
    t = str(text).strip()
    try:
        if ":" in t:
            parts = t.split(":")
            if len(parts) > 3:
                raise ValueError
            nums = [int(x) if x.strip() else None for x in parts] + [None] * (3 - len(parts))
            if nums[2] is not None and nums[2] <= 0:
                raise HandStudioError(f"--frames {text!r}: the step must be positive")
            if any(n is not None and n < 0 for n in nums[:2]):
                raise HandStudioError(f"--frames {text!r}: start and stop count from 0")
            return slice(*nums)
        out = [int(x) for x in t.split(",") if x.strip()]
    except ValueError:
        raise HandStudioError(f"--frames {text!r}: expected START:STOP:STEP (e.g. 0:300:10, ::5) or "
                              f"indices 1,4,9") from None
    if not out or min(out) < 0:
        raise HandStudioError(f"--frames {text!r}: indices count from 0")
    return out


def select_indices(n: int, select, where: str = "recording") -> list:
    """The frame indices of `select` (None, a slice or a list) among n frames."""
    if select is None:
        return list(range(n))
    if isinstance(select, slice):
        idx = list(range(n))[select]
    else:
        idx = [int(i) for i in select]
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise HandStudioError(f"{where}: has {n} frames, no frame {bad[0]}")
    if not idx:
        raise HandStudioError(f"{where}: the frame selection picks none of its {n} frames")
    return idx


def _select(rec, select):
    return rec if select is None else rec.subset(select_indices(len(rec), select, str(rec.path)))


def _dataset_frames(p: Path, fmt, options, select, nyu_center="matlab") -> list:
    """Frames of a public dataset file or folder (one subject only: a fit is of one); only
    the selected frames are read (engine.data.datasets.open_dataset)."""
    from handstudio.engine.data.datasets import group_by_subject, open_dataset
    seqs = open_dataset(p, fmt, select=select, nyu_center=nyu_center)
    subjects = group_by_subject(seqs)
    if len(subjects) > 1 and any(s.subject for s in seqs):
        raise HandStudioError(f"{p}: {len(subjects)} subjects ({', '.join(n for n, _ in subjects[:3])}"
                              f"{', ...' if len(subjects) > 3 else ''}); a fit is of one subject: "
                              f"name one subject's folder")
    out = []
    for s in seqs:
        out.extend(s.frames(options))
    return out


def load_frames(paths, camera: Camera | None = None, options: DepthOptions | None = None,
                select=None, format: str | None = None, units: str = "m",
                nyu_center: str = "matlab") -> list:
    """Frames from files, recordings and datasets, in the order given (folders: natural
    order).

    paths  : point clouds, depth images, recording folders, RealSense .bag/.db3 files,
             subject folders, public dataset files or folders (engine.data.datasets)
    select : None, a slice or indices (parse_frame_selection): which frames of each
             recording or dataset sequence (and of each folder of loose files) to use
    format : a public dataset format to read the paths as (None: recognised from their
             layout)
    units  : the unit of point-cloud files' coordinates ("m", "mm", "cm", "auto";
             engine.data.pointclouds.load_points)
    nyu_center : NYU's principal-point convention (engine.data.datasets.nyu.camera_for)
    """
    from handstudio.engine.data.datasets import detect_format, format_name
    from handstudio.engine.data.rsbag import is_realsense_file
    fmt = format_name(format) if format else None
    frames = []
    for p in paths:
        p = Path(p)
        if is_realsense_file(p):
            frames.extend(_select(open_recording(p), select).frames(options))
            continue
        if fmt is not None or (p.is_dir() and not is_recording(p) and detect_format(p)) \
                or (p.is_file() and p.suffix.lower() in (".mat", ".txt") and detect_format(p)):
            frames.extend(_dataset_frames(p, fmt, options, select, nyu_center))
            continue
        if p.is_dir():
            if is_recording(p):
                frames.extend(_select(read_recording(p), select).frames(options))
                continue
            subject = _subject_recordings(p)
            if subject:                       # a subject folder: its recordings
                for rec in subject:
                    frames.extend(_select(rec, select).frames(options))
                continue
            files = sorted((q for q in p.iterdir() if q.is_file()), key=lambda q: natural_key(q.name))
            if not files:
                raise HandStudioError(f"{p}: an empty folder (and no camera.json)")
            files = [files[i] for i in select_indices(len(files), select, str(p))]
            frames.extend(load_frames(files, camera, options, units=units))
            continue
        if not p.exists():
            raise HandStudioError(f"{p}: no such file or folder")
        if camera is None:
            rec, i = _in_recording(p)
            if rec is not None:               # a frame of a recording: its camera.json
                frames.append(rec.frame(i, options))
                continue
            from handstudio.engine.data.datasets import load_dataset_frame
            fr = load_dataset_frame(p, options)
            if fr is not None:                # a frame of a public dataset: its camera
                frames.append(fr)
                continue
        if _is_depth_file(p):
            if camera is None:
                raise HandStudioError(f"{p}: a depth image needs a camera: give --camera "
                                      "(e.g. kinect2, sr305) or --intrinsics and --depth-unit")
            cam = camera
            if cam.name == "custom":   # --intrinsics: the image itself says its size
                from handstudio.engine.data.depth import png_size
                shape = (png_size(p) if p.suffix.lower() == ".png" else guard.npy_info(p)[0])
                cam = replace(cam, width=int(shape[1]), height=int(shape[0]))
            depth = load_depth_image(p, cam)
            frames.append(depth_to_frame(depth, cam, options, source=str(p)))
        else:
            fr = load_points(p, units=units)
            frames.append(fr if fr.camera is not None or camera is None else fr.with_(camera=camera))
    if not frames:
        raise HandStudioError("no frames given")
    return frames
