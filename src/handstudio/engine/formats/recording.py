"""Recorded sequences and datasets on disk (layout documented in docs/data-layout.md).

A *recording* is a folder of frames plus `camera.json`:

    recording/
        camera.json     {"format": "handstudio-recording", "version": 1,
                         "kind": "depth" | "points",
                         "camera": {width, height, fx, fy, cx, cy, distortion, depth_unit_m, name}
                                   (required for "depth", optional for "points"),
                         "frame_rate": 30.0, "side": "right" | "left",
                         "group": null | "woman" | "man" | "child" | ...,
                         "frames": ["000000.png", ...]   (optional: default = every frame
                                   file in the folder, in natural order),
                         "timestamps": [0.0, ...]       (optional, seconds; default i / frame_rate)}
        000000.png ...  depth frames: 16-bit PNG or 2-D NPY in camera depth units
        000000.ply ...  or point clouds: any format engine.formats.clouds.load_points reads

A RealSense recording file (`.bag`, `.db3`; engine.formats.realsense_file) is a recording too:
wherever a recording folder opens (`open_recording`, subjects, datasets,
engine.data.inputs.load_frame with "FILE.db3#i" for its frame i), so does it.

A *dataset* is a folder of subjects; a subject is a folder holding recordings (sub-folders
with camera.json, RealSense files) or frames directly (the subject folder is itself a
recording), and an optional `subject.json` {"group": "woman", ...}; a RealSense file
directly in the dataset folder is a subject of its own (named by the file's stem). Other
files (e.g. the ground truth that `handstudio synth` writes beside its frames) are left
alone by these readers.

A recording is a FrameSequence (engine.formats.sequence): len(), depth(i), frame(i,
options), iteration, frames(options), subset(indices), frame_ref(i) (the file a project
names frame i by), frame_label(i), name, camera, frame_rate, timestamps (seconds), side,
group, kind ("depth" or "points").

Its row of the format table: "recording" (a recording folder, kind recording). Subject and
dataset folders are folders of recordings, read by read_subject and read_dataset.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.frame import Frame
from handstudio.engine.formats.clouds import cloud_suffixes, load_points, save_points
from handstudio.engine.formats.depth_image import (load_depth_image, save_depth_npy,
                                                   save_depth_png)
from handstudio.engine.formats.sequence import FrameSequence, natural_key
from handstudio.engine.formats.table import TABLE, Format, register

META_NAME = "camera.json"
SUBJECT_NAME = "subject.json"
FORMAT = "handstudio-recording"
VERSION = 1
MAX_FRAMES = 100_000          # frames of one recording (an hour at 30 fps is 108,000)


@dataclass(frozen=True)
class Recording(FrameSequence):
    """A recorded sequence (see module docstring).

    path       : Path of the folder
    kind       : "depth" or "points"
    camera     : Camera or None
    frame_rate : float frames per second
    side       : "right" or "left"
    group      : str or None
    files      : tuple of Path, one per frame, in order
    timestamps : (F,) float seconds
    meta       : the whole camera.json (extra keys included)
    """

    path: Path
    kind: str
    camera: Camera | None
    frame_rate: float
    side: str
    group: str | None
    files: tuple
    timestamps: np.ndarray = field(repr=False)
    meta: dict = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self.files)

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of depth frame i (kind "depth" only)."""
        if self.kind != "depth":
            raise HandStudioError(f"{self.path}: a {self.kind} recording has no depth images")
        return load_depth_image(self.files[i], self.camera)

    def frame(self, i: int, options: DepthOptions | None = None) -> Frame:
        """Frame i: a depth frame through depth_to_frame(options), or the point cloud as stored."""
        if self.kind == "depth":
            return super().frame(i, options)
        f = self.files[i]
        fr = load_points(f)
        return fr.with_(camera=self.camera, timestamp=float(self.timestamps[i]), source=str(f))

    def frame_ref(self, i: int) -> str:
        """The file of frame i (what projects and results name it by)."""
        return str(self.files[i])

    def _take(self, idx) -> "Recording":
        return replace(self, files=tuple(self.files[int(i)] for i in idx),
                       timestamps=np.asarray(self.timestamps)[idx])


def is_recording(folder) -> bool:
    """True for a recording folder (camera.json inside)."""
    return (Path(folder) / META_NAME).is_file()


def is_recording_path(path) -> bool:
    """True for a recording folder or a RealSense recording file (.bag, .db3): a path the
    format table reads as kind "recording"."""
    return TABLE.find(path, "recording") is not None


def open_recording(path) -> FrameSequence:
    """The recording at `path` by the format table (kind "recording"): a recording folder
    (read_recording) or a RealSense .bag/.db3 file (engine.formats.realsense_file.read_realsense);
    a path that is neither is read as a folder (read_recording says what is wrong)."""
    fmt = TABLE.find(path, "recording", fallback=True)
    return read_recording(path) if fmt is None else fmt.read(path)


def read_recording(folder) -> Recording:
    """Read a recording folder's camera.json and list its frames; HandStudioError if invalid."""
    folder = Path(folder)
    meta_path = folder / META_NAME
    if not folder.is_dir():
        raise HandStudioError(f"{folder}: not a folder")
    if not meta_path.is_file():
        raise HandStudioError(f"{folder}: not a recording (no {META_NAME})")
    meta = _read_json(meta_path)
    if meta.get("format", FORMAT) != FORMAT:
        raise HandStudioError(f"{meta_path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    version = meta.get("version", VERSION)
    if not isinstance(version, int) or version > VERSION:
        raise HandStudioError(f"{meta_path}: version {version!r} is newer than this HandStudio reads ({VERSION})")
    kind = meta.get("kind", "depth")
    if kind not in ("depth", "points"):
        raise HandStudioError(f"{meta_path}: kind must be 'depth' or 'points', got {kind!r}")
    camera = None
    if meta.get("camera") is not None:
        camera = Camera.from_dict(meta["camera"], where=str(meta_path))
    elif kind == "depth":
        raise HandStudioError(f"{meta_path}: a depth recording needs a camera")
    rate = meta.get("frame_rate", 30.0)
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not (0 < rate <= 10000):
        raise HandStudioError(f"{meta_path}: frame_rate must be a positive number, got {rate!r}")
    side = meta.get("side", "right")
    if side not in ("right", "left"):
        raise HandStudioError(f"{meta_path}: side must be 'right' or 'left', got {side!r}")
    group = meta.get("group")
    if group is not None and not isinstance(group, str):
        raise HandStudioError(f"{meta_path}: group must be a string or null, got {group!r}")
    suffixes = TABLE.suffixes("depth") if kind == "depth" else cloud_suffixes()
    if "frames" in meta:
        names = meta["frames"]
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise HandStudioError(f"{meta_path}: frames must be a list of file names")
        if len(names) > MAX_FRAMES:
            raise HandStudioError(f"{meta_path}: lists {len(names)} frames; a recording holds at "
                                  f"most {MAX_FRAMES}")
        checked = {}
        for name in dict.fromkeys(names):            # each distinct name checked once
            pn = Path(name)
            if not name or pn.is_absolute() or ".." in pn.parts or "\0" in name:
                raise HandStudioError(f"{meta_path}: frame {name!r} points outside the recording folder")
            p = folder / pn
            try:
                guard.regular_file(p, "frame file")
            except HandStudioError as exc:
                if "no such file" in str(exc):
                    raise HandStudioError(f"{meta_path}: frame file {name!r} is missing") from None
                raise
            checked[name] = p
        files = [checked[n] for n in names]
    else:
        files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes
                        and p.name != META_NAME), key=lambda p: natural_key(p.name))
    if not files:
        raise HandStudioError(f"{folder}: recording has no frame files ({', '.join(suffixes)})")
    if "timestamps" in meta:
        ts = meta["timestamps"]
        try:
            ts = np.asarray(ts, dtype=np.float64)
        except (TypeError, ValueError):
            raise HandStudioError(f"{meta_path}: timestamps must be numbers") from None
        if ts.shape != (len(files),) or not np.isfinite(ts).all():
            raise HandStudioError(f"{meta_path}: need {len(files)} finite timestamps, got shape {ts.shape}")
    else:
        ts = np.arange(len(files)) / float(rate)
    return Recording(folder, kind, camera, float(rate), side, group, tuple(files), ts, meta)


def write_recording_meta(folder, kind: str, camera: Camera | None, frame_rate: float = 30.0,
                         side: str = "right", group: str | None = None, frames=None,
                         timestamps=None, extra: dict | None = None) -> Path:
    """Write folder/camera.json atomically (creating the folder); returns its path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "version": VERSION, "kind": kind,
            "camera": camera.to_dict() if camera is not None else None,
            "frame_rate": float(frame_rate), "side": side, "group": group}
    if frames is not None:
        meta["frames"] = [str(f) for f in frames]
    if timestamps is not None:
        meta["timestamps"] = [float(t) for t in timestamps]
    if extra:
        meta.update(extra)
    path = folder / META_NAME
    atomic_write_bytes(path, (json.dumps(meta, indent=2) + "\n").encode())
    return path


class RecordingWriter:
    """Append frames to a recording folder; camera.json is (re)written by close().

        w = RecordingWriter(folder, kind="depth", camera=cam, frame_rate=30)
        w.add_depth(depth_m, timestamp)     # or w.add_points(frame) for kind "points"
        w.close()
    """

    def __init__(self, folder, kind: str = "depth", camera: Camera | None = None,
                 frame_rate: float = 30.0, side: str = "right", group: str | None = None,
                 depth_format: str = "png"):
        if kind not in ("depth", "points"):
            raise HandStudioError(f"recording kind must be 'depth' or 'points', got {kind!r}")
        if kind == "depth" and camera is None:
            raise HandStudioError("a depth recording needs a camera")
        if depth_format not in ("png", "npy"):
            raise HandStudioError(f"depth_format must be 'png' or 'npy', got {depth_format!r}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.kind, self.camera, self.frame_rate = kind, camera, frame_rate
        self.side, self.group, self.depth_format = side, group, depth_format
        self.names, self.timestamps = [], []
        self.closed = False

    def __len__(self):
        return len(self.names)

    def add_depth(self, depth_m: np.ndarray, timestamp: float | None = None) -> Path:
        """Store one (H, W) metres depth frame (16-bit PNG in the camera's units, or float NPY counts)."""
        if self.kind != "depth":
            raise HandStudioError("add_depth on a points recording")
        depth_m = np.asarray(depth_m)
        if depth_m.shape != self.camera.shape:
            raise HandStudioError(f"depth frame {depth_m.shape} does not match camera {self.camera.shape}")
        name = f"{len(self.names):06d}.{self.depth_format}"
        path = self.folder / name
        write = save_depth_png if self.depth_format == "png" else save_depth_npy
        write(path, depth_m, self.camera.depth_unit_m)
        return self._added(name, timestamp)

    def add_points(self, frame: Frame, timestamp: float | None = None) -> Path:
        """Store one point cloud (PLY with normals when it has them)."""
        if self.kind != "points":
            raise HandStudioError("add_points on a depth recording")
        name = f"{len(self.names):06d}.ply"
        save_points(self.folder / name, frame)
        return self._added(name, frame.timestamp if timestamp is None else timestamp)

    def _added(self, name, timestamp):
        self.names.append(name)
        self.timestamps.append(len(self.timestamps) / self.frame_rate if timestamp is None else float(timestamp))
        if len(self.names) == 1:
            self._write_meta()  # a crash mid-recording still leaves a readable folder
        return self.folder / name

    def _write_meta(self):
        write_recording_meta(self.folder, self.kind, self.camera, self.frame_rate, self.side,
                             self.group, frames=self.names, timestamps=self.timestamps)

    def close(self):
        if not self.closed:
            if self.names:
                self._write_meta()
            self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------
# datasets
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Subject:
    """name: folder name; group: from subject.json (or the recordings'), or None;
    recordings: tuple of Recording; meta: the subject.json contents."""

    name: str
    path: Path
    group: str | None
    recordings: tuple
    meta: dict = field(default_factory=dict, repr=False)

    def frames(self, options: DepthOptions | None = None):
        for rec in self.recordings:
            yield from rec.frames(options)

    @property
    def n_frames(self) -> int:
        return sum(len(r) for r in self.recordings)


@dataclass(frozen=True)
class Dataset:
    path: Path
    subjects: tuple

    def __len__(self):
        return len(self.subjects)

    def __iter__(self):
        return iter(self.subjects)

    def groups(self) -> dict:
        """{group label: [subject names]} (None for unlabelled subjects)."""
        out = {}
        for s in self.subjects:
            out.setdefault(s.group, []).append(s.name)
        return out


def is_recording_file(path) -> bool:
    """A file (not a folder) the format table reads as a recording: a RealSense .bag/.db3."""
    p = Path(path)
    return not p.is_dir() and TABLE.find(p, "recording") is not None


def _recording_entries(folder: Path) -> list:
    """The recordings in a folder: sub-folders with camera.json and RealSense files, in
    natural order."""
    return [p for p in sorted(folder.iterdir(), key=lambda p: natural_key(p.name))
            if not p.name.startswith(".") and ((p.is_dir() and is_recording(p)) or is_recording_file(p))]


def read_subject(folder) -> Subject:
    """A subject: a recording folder, a folder of recordings (sub-folders, RealSense files),
    or one RealSense file (a subject named by its stem)."""
    folder = Path(folder)
    if is_recording_file(folder):
        rec = open_recording(folder)
        return Subject(folder.stem, folder, None, (rec,), {})
    meta = {}
    if (folder / SUBJECT_NAME).is_file():
        meta = _read_json(folder / SUBJECT_NAME)
    if is_recording(folder):
        recs = [read_recording(folder)]
    else:
        recs = [open_recording(p) for p in _recording_entries(folder)]
    if not recs:
        raise HandStudioError(f"{folder}: subject has no recordings (no {META_NAME} or .bag/.db3 "
                              f"file in it or its sub-folders)")
    group = meta.get("group")
    if group is None:
        groups = {r.group for r in recs if r.group is not None}
        group = groups.pop() if len(groups) == 1 else None
    if group is not None and not isinstance(group, str):
        raise HandStudioError(f"{folder / SUBJECT_NAME}: group must be a string, got {group!r}")
    return Subject(folder.name, folder, group, tuple(recs), meta)


def read_dataset(folder, unreadable=None) -> Dataset:
    """All subjects (sub-folders holding recordings) of a dataset folder, in natural order.

    unreadable: None (a subject that cannot be read raises), or unreadable(path, error)
    returning what stands in the subject's place (engine.jobs.dataset_fit: a subject whose
    frames() raises that error, so it becomes a failed row and the others are fitted)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise HandStudioError(f"{folder}: not a folder")

    def read(p):
        if unreadable is None:
            return read_subject(p)
        try:
            return read_subject(p)
        except HandStudioError as exc:
            return unreadable(p, exc)

    subs = []
    for p in sorted(folder.iterdir(), key=lambda p: natural_key(p.name)):
        if p.name.startswith("."):
            continue
        if is_recording_file(p):
            subs.append(read(p))
        elif p.is_dir() and (is_recording(p) or (p / SUBJECT_NAME).is_file() or _recording_entries(p)):
            subs.append(read(p))
    if not subs:
        raise HandStudioError(f"{folder}: dataset has no subjects (sub-folders with recordings)")
    return Dataset(folder, tuple(subs))


def write_subject_meta(folder, group: str | None = None, **extra) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / SUBJECT_NAME
    atomic_write_bytes(path, (json.dumps({"group": group, **extra}, indent=2) + "\n").encode())
    return path


def _read_json(path: Path) -> dict:
    meta = guard.read_json(path, "JSON file", max_bytes=guard.MAX_JSON_BYTES)
    if not isinstance(meta, dict):
        raise HandStudioError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def is_subject_folder(folder) -> bool:
    """A subject folder: subject.json, or sub-folders that are recordings."""
    folder = Path(folder)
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
    return any(is_subject_folder(q) for q in subs)


register(Format("recording", "recording", "HandStudio recording folder (camera.json)",
                folder=True, detect=is_recording, read=read_recording, patterns=(META_NAME,)))
