"""The frame-source protocol of recorded data: what a recording folder
(engine.formats.recording.Recording), a RealSense file (engine.formats.realsense_file.
RealSenseRecording) and every public dataset's sequence (engine.formats.datasets.base.
AnnotatedSequence) offer, and what their consumers use (tracking: engine.fit.tracking.
track_recording; fitting: engine.data.inputs.load_frames; the joint evaluation; the
window's replay source, engine.data.sources.ReplaySource; the window's subjects).

    seq = open_recording("capture.db3")          # or read_recording(folder), open_dataset(...)[0]
    len(seq), seq.name, seq.camera, seq.timestamps, seq.frame_rate, seq.kind
    seq.frame(i, options)                        # Frame (depth -> engine.data.depth.depth_to_frame)
    for frame in seq: ...                        # every frame with default options
    seq.frames(options)                          # the same with options
    seq.subset(range(0, len(seq), 10))           # every 10th frame, a FrameSequence again
    seq.frame_ref(i), seq.frame_label(i)         # what projects name frame i by; its short label

Every implementation is a frozen dataclass with the attributes `path` (Path), `name` (a
label: the folder's or file's name, a dataset sequence's name), `kind` ("depth" or
"points"), `camera` (Camera or None), `frame_rate` (frames per second), `timestamps`
((F,) float seconds), `side`, `group` and `meta`, and implements
`__len__`, `depth(i)`, `frame_ref(i)` and `_take(idx)` (the frames idx, checked); the
rest is written once, here.

Frame selections (the command line's --frames): parse_frame_selection("0:300:10") and
select_indices(n, selection, where) -> the chosen indices of n frames.
"""
from __future__ import annotations

import abc
import re
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import DepthOptions, depth_to_frame
from handstudio.engine.data.frame import Frame


class FrameSequence(abc.ABC):
    """A recorded sequence of frames (module docstring)."""

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of depth frame i (kind "depth")."""

    @abc.abstractmethod
    def frame_ref(self, i: int) -> str:
        """How projects and results name frame i (a file, or "FILE#i")."""

    @abc.abstractmethod
    def _take(self, idx: np.ndarray) -> "FrameSequence":
        """The frames idx (checked by subset), in that order."""

    def frame(self, i: int, options: DepthOptions | None = None) -> Frame:
        """Frame i: the depth image through depth_to_frame(options), at its timestamp."""
        return depth_to_frame(self.depth(i), self.camera, options,
                              timestamp=float(self.timestamps[i]), source=self.frame_ref(i))

    def frames(self, options: DepthOptions | None = None):
        """Every frame in order (see frame())."""
        for i in range(len(self)):
            yield self.frame(i, options)

    def __iter__(self):
        return self.frames()

    def frame_label(self, i: int) -> str:
        """The short name of frame i (its file's name; "FILE#i" for RealSense files)."""
        return Path(self.frame_ref(i)).name

    def subset(self, indices) -> "FrameSequence":
        """The frames `indices` (in that order), e.g. every 10th: subset(range(0, len(s), 10));
        frame_ref keeps naming each by its place in the file."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise HandStudioError(f"{self.path}: frame selection outside 0..{len(self) - 1}")
        return self._take(idx)


def natural_key(name) -> list:
    """Sort key: "2.png" < "10.png"."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(name))]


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
