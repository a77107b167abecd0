"""Turn what a user names on the command line into engine Frames.

A path may be a recording folder (camera.json), a depth image (16-bit PNG, or a 2-D NPY),
or a point cloud (any format engine.data.pointclouds reads; an NPY of shape (N, 3) or (N, 6)).
Depth images need a camera: `--camera PRESET` or `--intrinsics fx,fy,cx,cy` with
`--depth-unit MM_PER_UNIT`; a recording folder carries its own, and so does a frame file
named inside one (unless a camera is given). A subject folder (subject.json and/or
recording sub-folders) gives its recordings' frames; a dataset folder is refused (a fit is
of one subject).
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
                                              read_recording, read_subject)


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
            f"{folder}: a dataset folder ({len(subjects)} subjects); a fit is of one subject: "
            f"name its folder, e.g. {folder / subjects[0]}")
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


def load_frames(paths, camera: Camera | None = None,
                options: DepthOptions | None = None) -> list:
    """Frames from files and recording folders, in the order given (folders: natural order)."""
    frames = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            if is_recording(p):
                frames.extend(read_recording(p).frames(options))
                continue
            subject = _subject_recordings(p)
            if subject:                       # a subject folder: its recordings
                for rec in subject:
                    frames.extend(rec.frames(options))
                continue
            files = sorted((q for q in p.iterdir() if q.is_file()), key=lambda q: natural_key(q.name))
            if not files:
                raise HandStudioError(f"{p}: an empty folder (and no camera.json)")
            frames.extend(load_frames(files, camera, options))
            continue
        if not p.exists():
            raise HandStudioError(f"{p}: no such file or folder")
        if camera is None:
            rec, i = _in_recording(p)
            if rec is not None:               # a frame of a recording: its camera.json
                frames.append(rec.frame(i, options))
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
            fr = load_points(p)
            frames.append(fr if fr.camera is not None or camera is None else fr.with_(camera=camera))
    if not frames:
        raise HandStudioError("no frames given")
    return frames
