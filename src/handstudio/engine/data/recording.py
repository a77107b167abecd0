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
        000000.ply ...  or point clouds: any format engine.data.pointclouds reads

A RealSense recording file (`.bag`, `.db3`; engine.data.rsbag) is a recording too: wherever
a recording folder opens (`open_recording`, subjects, datasets, `load_frame` with
"FILE.db3#i" for its frame i), so does it.

A *dataset* is a folder of subjects; a subject is a folder holding recordings (sub-folders
with camera.json, RealSense files) or frames directly (the subject folder is itself a
recording), and an optional `subject.json` {"group": "woman", ...}; a RealSense file
directly in the dataset folder is a subject of its own (named by the file's stem). Other
files (e.g. the ground truth that `handstudio synth` writes beside its frames) are left
alone by these readers.

Every recording offers len(), depth(i), frame(i, options), frames(options), subset(indices),
frame_ref(i) (the file a project names frame i by), frame_label(i), camera, frame_rate,
timestamps (seconds), side, group, kind ("depth" or "points").
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import PRESETS, Camera
from handstudio.engine.data.depth import (DepthOptions, depth_to_frame, load_depth_image,
                                          save_depth_png)
from handstudio.engine.data.frame import Frame
from handstudio.engine.data.pointclouds import SUFFIXES as CLOUD_SUFFIXES
from handstudio.engine.data.pointclouds import load_points, save_points

META_NAME = "camera.json"
SUBJECT_NAME = "subject.json"
FORMAT = "handstudio-recording"
VERSION = 1
DEPTH_SUFFIXES = (".png", ".npy")
MAX_FRAMES = 100_000          # frames of one recording (an hour at 30 fps is 108,000)


def natural_key(name: str):
    """Sort key: "2.png" < "10.png"."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


@dataclass(frozen=True)
class Recording:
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

    def __len__(self) -> int:
        return len(self.files)

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of depth frame i (kind "depth" only)."""
        if self.kind != "depth":
            raise HandStudioError(f"{self.path}: a {self.kind} recording has no depth images")
        return load_depth_image(self.files[i], self.camera)

    def frame(self, i: int, options: DepthOptions | None = None) -> Frame:
        """Frame i: a depth frame through depth_to_frame(options), or the point cloud as stored."""
        f = self.files[i]
        ts = float(self.timestamps[i])
        if self.kind == "depth":
            return depth_to_frame(self.depth(i), self.camera, options, timestamp=ts, source=str(f))
        fr = load_points(f)
        return fr.with_(camera=self.camera, timestamp=ts, source=str(f))

    def frames(self, options: DepthOptions | None = None):
        """Iterate over all frames (see frame())."""
        for i in range(len(self)):
            yield self.frame(i, options)

    def frame_ref(self, i: int) -> str:
        """The file of frame i (what projects and results name it by)."""
        return str(self.files[i])

    def frame_label(self, i: int) -> str:
        return Path(self.files[i]).name

    def subset(self, indices) -> "Recording":
        """The frames `indices` (in that order), e.g. every 10th: subset(range(0, len(r), 10))."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise HandStudioError(f"{self.path}: frame selection outside 0..{len(self) - 1}")
        return replace(self, files=tuple(self.files[int(i)] for i in idx),
                       timestamps=np.asarray(self.timestamps)[idx])


def is_recording(folder) -> bool:
    """True for a recording folder (camera.json inside)."""
    return (Path(folder) / META_NAME).is_file()


def is_recording_path(path) -> bool:
    """True for a recording folder or a RealSense recording file (.bag, .db3)."""
    from handstudio.engine.data.rsbag import is_realsense_file
    return is_recording(path) or is_realsense_file(path)


def open_recording(path):
    """A recording folder (read_recording) or a RealSense .bag/.db3 file
    (engine.data.rsbag.read_realsense); HandStudioError if `path` is neither."""
    from handstudio.engine.data.rsbag import SUFFIXES, read_realsense
    path = Path(path)
    if path.suffix.lower() in SUFFIXES and not path.is_dir():
        return read_realsense(path)
    return read_recording(path)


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
    suffixes = DEPTH_SUFFIXES if kind == "depth" else CLOUD_SUFFIXES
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
        if self.depth_format == "png":
            save_depth_png(path, depth_m, self.camera.depth_unit_m)
        else:
            import io
            counts = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0) / self.camera.depth_unit_m
            buf = io.BytesIO()
            np.save(buf, counts.astype(np.float32), allow_pickle=False)
            atomic_write_bytes(path, buf.getvalue())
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


def _recording_entries(folder: Path) -> list:
    """The recordings in a folder: sub-folders with camera.json and RealSense files, in
    natural order."""
    from handstudio.engine.data.rsbag import is_realsense_file
    return [p for p in sorted(folder.iterdir(), key=lambda p: natural_key(p.name))
            if not p.name.startswith(".") and ((p.is_dir() and is_recording(p)) or is_realsense_file(p))]


def read_subject(folder) -> Subject:
    """A subject: a recording folder, a folder of recordings (sub-folders, RealSense files),
    or one RealSense file (a subject named by its stem)."""
    from handstudio.engine.data.rsbag import is_realsense_file
    folder = Path(folder)
    if is_realsense_file(folder):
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
    returning what stands in the subject's place (engine.fit.dataset: a subject whose
    frames() raises that error, so it becomes a failed row and the others are fitted)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise HandStudioError(f"{folder}: not a folder")
    from handstudio.engine.data.rsbag import is_realsense_file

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
        if is_realsense_file(p):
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


def frame_in_recording(ref) -> tuple:
    """(recording, index) for a frame reference "FILE.bag#i" / "FILE.db3#i" of a RealSense
    recording, else (None, -1)."""
    from handstudio.engine.data.rsbag import FRAME_SEP, SUFFIXES, read_realsense_cached
    text = str(ref)
    head, sep, tail = text.rpartition(FRAME_SEP)
    if sep and Path(head).suffix.lower() in SUFFIXES and tail.isdigit():
        rec = read_realsense_cached(head)
        i = int(tail)
        if i >= len(rec):
            raise HandStudioError(f"{head}: has {len(rec)} frames, no frame {i}")
        return rec, i
    return None, -1


def load_frame(path, camera: Camera | None = None, options: DepthOptions | None = None,
               units: str = "m") -> Frame:
    """Any single input file -> Frame.

    A frame of a RealSense recording ("FILE.db3#i") or of a public dataset (an NYU, ICVL,
    MSRA15 or BigHand frame file, recognised by its layout) loads with that recording's
    camera and encoding.

    Depth images (.png, 2-D .npy) go through depth_to_frame(options) with `camera`, or
    when it is None the camera of a camera.json beside the file (so a frame of a recording
    loads with its own parameters), else the Kinect v2 preset for 512 x 424 images.
    Point clouds (any engine.data.pointclouds format, incl. (N, 3)/(N, 6) .npy) load as stored.
    """
    rec, i = frame_in_recording(path)
    if rec is not None:
        return rec.frame(i, options)
    if camera is None:
        from handstudio.engine.data.datasets import load_dataset_frame
        fr = load_dataset_frame(path, options)
        if fr is not None:
            return fr
    path = Path(path)
    suffix = path.suffix.lower()
    is_depth = suffix == ".png"
    if suffix == ".npy" and path.is_file():
        try:
            shape, _ = guard.npy_info(path)
            is_depth = len(shape) == 2 and shape[1] not in (3, 6)
        except HandStudioError:  # let the real loader produce the message
            is_depth = False
    if not is_depth:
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
