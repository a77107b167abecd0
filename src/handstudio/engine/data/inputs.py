"""Turn what a user names on the command line (and a project's frame references) into
engine Frames, dispatching on the format table (engine.formats.table).

A path may be a recording (kind "recording": a folder with camera.json, a RealSense .bag or
.db3), a public dataset's file or folder (kind "dataset": NYU, ICVL, MSRA15, HANDS2017), a
frame file of one (kind "frame"), a depth image (kind "depth": a 16-bit PNG, or a 2-D NPY),
or a point cloud (kind "cloud": any format engine.formats.clouds.load_points reads; an NPY
of shape (N, 3) or (N, 6)). `--frames` picks frames of each recording
(engine.formats.sequence.parse_frame_selection: START:STOP:STEP or indices).
Depth images need a camera: `--camera PRESET` or `--intrinsics fx,fy,cx,cy` with
`--depth-unit MM_PER_UNIT`; a recording folder carries its own, and so does a frame file
named inside one (unless a camera is given). A subject folder (subject.json and/or
recording sub-folders) gives its recordings' frames; a dataset folder is refused here (a
fit is of one subject; engine.jobs.dataset_fit fits a dataset subject by subject, and
engine.formats.recording.is_dataset_folder tells the command line which it was given).

    load_frames(paths, camera, options, select, format, units)   the command line's FRAMES
    load_frame(ref, camera, options, units)                      one file, or "FILE.db3#i"
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import PRESETS, Camera
from handstudio.engine.data.depth import DepthOptions, depth_to_frame
from handstudio.engine.data.frame import Frame
from handstudio.engine.formats.clouds import load_points
from handstudio.engine.formats.datasets import format_name, group_by_subject, open_dataset
from handstudio.engine.formats.depth_image import load_depth_image, png_size
from handstudio.engine.formats.realsense_file import frame_in_recording
from handstudio.engine.formats.recording import (META_NAME, is_recording, is_subject_folder,
                                                 read_recording, read_subject)
from handstudio.engine.formats.sequence import natural_key, select_indices
from handstudio.engine.formats.table import TABLE


def _is_depth_file(path: Path) -> bool:
    return TABLE.find(path, "depth") is not None


def _dataset_frame(path, options) -> Frame | None:
    """The Frame of a public dataset's frame file (kind "frame": its camera), else None."""
    row = TABLE.find(path, "frame")
    return None if row is None else row.read(path, options)


def _subject_recordings(folder: Path) -> list:
    """The recordings of a subject folder (subject.json and/or recording sub-folders), []
    if it is not one; a dataset folder (sub-folders that are subjects) is refused."""
    subs = sorted((q for q in folder.iterdir() if q.is_dir() and not q.name.startswith(".")),
                  key=lambda q: natural_key(q.name))
    if is_subject_folder(folder):
        return list(read_subject(folder).recordings)
    subjects = [q.name for q in subs if is_subject_folder(q) or is_recording(q)]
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


def _select(rec, select):
    return rec if select is None else rec.subset(select_indices(len(rec), select, str(rec.path)))


def _dataset_frames(p: Path, fmt, options, select, nyu_center="matlab") -> list:
    """Frames of a public dataset file or folder (one subject only: a fit is of one); only
    the selected frames are read (engine.formats.datasets.open_dataset)."""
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
             subject folders, public dataset files or folders (engine.formats.datasets)
    select : None, a slice or indices (engine.formats.sequence.parse_frame_selection):
             which frames of each recording or dataset sequence (and of each folder of
             loose files) to use
    format : a public dataset format to read the paths as (None: recognised from their
             layout)
    units  : the unit of point-cloud files' coordinates ("m", "mm", "cm", "auto";
             engine.formats.clouds.load_points)
    nyu_center : NYU's principal-point convention (engine.formats.datasets.nyu.camera_for)
    """
    fmt = format_name(format) if format else None
    frames = []
    for p in paths:
        p = Path(p)
        rec_row = TABLE.find(p, "recording")
        if rec_row is not None and not p.is_dir():            # a RealSense file
            frames.extend(_select(rec_row.read(p), select).frames(options))
            continue
        if fmt is not None or (rec_row is None and TABLE.find(p, "dataset") is not None):
            frames.extend(_dataset_frames(p, fmt, options, select, nyu_center))
            continue
        if p.is_dir():
            if rec_row is not None:                            # a recording folder
                frames.extend(_select(rec_row.read(p), select).frames(options))
                continue
            subject = _subject_recordings(p)
            if subject:                       # a subject folder: its recordings
                for rec in subject:
                    frames.extend(_select(rec, select).frames(options))
                continue
            files = sorted((q for q in p.iterdir() if q.is_file()), key=lambda q: natural_key(q.name))
            if not files:
                raise HandStudioError(f"{p}: an empty folder (and no {META_NAME})")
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
            fr = _dataset_frame(p, options)
            if fr is not None:                # a frame of a public dataset: its camera
                frames.append(fr)
                continue
        if _is_depth_file(p):
            if camera is None:
                raise HandStudioError(f"{p}: a depth image needs a camera: give --camera "
                                      "(e.g. kinect2, sr305) or --intrinsics and --depth-unit")
            cam = camera
            if cam.name == "custom":   # --intrinsics: the image itself says its size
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


def load_frame(path, camera: Camera | None = None, options: DepthOptions | None = None,
               units: str = "m") -> Frame:
    """Any single input file -> Frame.

    A frame of a RealSense recording ("FILE.db3#i") or of a public dataset (an NYU, ICVL,
    MSRA15 or BigHand frame file, recognised by its layout) loads with that recording's
    camera and encoding.

    Depth images (.png, 2-D .npy) go through depth_to_frame(options) with `camera`, or
    when it is None the camera of a camera.json beside the file (so a frame of a recording
    loads with its own parameters), else the Kinect v2 preset for 512 x 424 images.
    Point clouds (any engine.formats.clouds format, incl. (N, 3)/(N, 6) .npy) load as stored.
    """
    rec, i = frame_in_recording(path)
    if rec is not None:
        return rec.frame(i, options)
    if camera is None:
        fr = _dataset_frame(path, options)
        if fr is not None:
            return fr
    path = Path(path)
    if not _is_depth_file(path):
        return load_points(path, units=units)
    if camera is None and (path.parent / META_NAME).is_file():
        try:
            rec = read_recording(path.parent)
            camera = rec.camera if rec.kind == "depth" else None
        except HandStudioError:
            camera = None
    z = load_depth_image(path, camera)
    cam = camera if camera is not None else PRESETS["kinect2"]   # load_depth_image checked the size
    return depth_to_frame(z, cam, options, source=str(path))
