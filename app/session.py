"""What the window has open: subjects and their frames, with fit results (no Qt here).

A `SubjectEntry` is one subject: a name, a group, its frames (`FrameRef`s that load on
first use and then keep the engine Frame) and, once fitted, its engine FitResult. The
dataset panel lists a `Session`'s subjects; the fit worker takes a subject's frames.

Loading goes through engine.data.recording (recording folders, dataset folders, any single
frame file) and engine.fit.result (fit result files); every reader raises
HandStudioError naming the file, and a failed load leaves the session unchanged (each
`load_*` builds its entries first and only then adds them).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import DepthOptions

# Points per depth frame: enough for a fit, small enough for a responsive view.
DEFAULT_DEPTH_OPTIONS = DepthOptions(max_points=1000)
LOOSE_SUBJECT = "Opened files"
LIVE_SUBJECT = "Live capture"


class FrameRef:
    """One frame of a subject: a label and a loader, or an engine Frame already made."""

    def __init__(self, label: str, loader=None, frame=None, path: str | None = None):
        if loader is None and frame is None:
            raise ValueError("FrameRef needs a loader or a frame")
        self.label = label
        self.path = path          # the file it comes from (projects reference it), or None
        self._loader = loader
        self._frame = frame
        self._lock = threading.Lock()

    @property
    def loaded(self) -> bool:
        return self._frame is not None

    def load(self):
        """The engine Frame (loaded once; HandStudioError from the reader if it fails)."""
        with self._lock:
            if self._frame is None:
                self._frame = self._loader()
            return self._frame


@dataclass(eq=False)
class SubjectEntry:
    """A subject: name, group label (or None), frames, and its fit result (or None)."""

    name: str
    frames: list
    group: str | None = None
    path: str | None = None
    result: object = None            # engine.fit.result.FitResult
    beta: object = None              # (K,) shape from a result or a project, else None

    @property
    def fitted_beta(self):
        if self.result is not None:
            return self.result.beta
        return self.beta


@dataclass(eq=False)
class Session:
    """The subjects the window shows, in order."""

    subjects: list = field(default_factory=list)

    def add(self, entries) -> list:
        """Append entries; returns their indices."""
        start = len(self.subjects)
        self.subjects.extend(entries)
        return list(range(start, len(self.subjects)))

    def find(self, name: str):
        for i, s in enumerate(self.subjects):
            if s.name == name:
                return i
        return None

    def subject_named(self, name: str, group=None) -> int:
        """The index of the subject `name`, made (empty) if there is none."""
        i = self.find(name)
        if i is None:
            i = self.add([SubjectEntry(name, [], group)])[0]
        return i


def _recording_refs(rec, options):
    return [FrameRef(Path(f).name, loader=(lambda i=i: rec.frame(i, options)),
                     path=str(Path(f).resolve()))
            for i, f in enumerate(rec.files)]


def entries_for_folder(path, options: DepthOptions | None = None) -> list:
    """SubjectEntries for a recording folder (one subject) or a dataset folder (one per
    subject). HandStudioError (naming the folder) if it is neither."""
    from handstudio.engine.data.recording import (is_recording, read_dataset, read_recording,
                                                  read_subject)

    options = options or DEFAULT_DEPTH_OPTIONS
    path = Path(path)
    if not path.is_dir():
        raise HandStudioError(f"{path}: not a folder")
    if is_recording(path):
        rec = read_recording(path)
        return [SubjectEntry(path.name, _recording_refs(rec, options), rec.group, str(path))]
    if (path / "subject.json").is_file():
        subjects = [read_subject(path)]
    else:
        subjects = read_dataset(path).subjects
    out = []
    for s in subjects:
        refs = []
        for rec in s.recordings:
            many = len(s.recordings) > 1
            for r in _recording_refs(rec, options):
                if many:
                    r.label = f"{rec.path.name}/{r.label}"
                refs.append(r)
        out.append(SubjectEntry(s.name, refs, s.group, str(s.path)))
    return out


def frame_ref_for_file(path, options: DepthOptions | None = None) -> FrameRef:
    """A FrameRef for one cloud or depth-image file, loaded now (so errors show now)."""
    from handstudio.engine.data.recording import load_frame

    path = Path(path)
    frame = load_frame(path, options=options or DEFAULT_DEPTH_OPTIONS)
    return FrameRef(path.name, frame=frame, path=str(path.resolve()))


def entry_for_result(path) -> tuple:
    """(SubjectEntry, FitResult) for a fit result file (engine.fit.result.load_result)."""
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.fit.result import load_result

    path = Path(path)
    res = load_result(path)
    refs = []
    for i, (p, n) in enumerate(zip(res.points, res.normals)):
        src = res.sources[i] if i < len(res.sources) and res.sources[i] else f"frame {i}"
        refs.append(FrameRef(Path(src).name or f"frame {i}",
                             frame=Frame(p, n, source=src)))
    return SubjectEntry(path.stem, refs, None, str(path), result=res), res
