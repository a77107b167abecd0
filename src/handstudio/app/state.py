"""The window's state, without Qt: what is open, what is selected, what runs.

`AppState` holds the session's state in one place and says when it changes, by plain
Python signals (`Signal`: connect(callback), emit(*args); after napari's evented models):

    model, source        the model shown and where it came from       model_changed()
    session.subjects     the subjects open (app.session.SubjectEntry)  subjects_changed()
    selection            (subject index, frame index or -1) or None    selection_changed()
    frame                the engine Frame shown (a subject's, or live) frame_changed()
    a subject's result   its engine FitResult (or None)                result_changed(i)
    project_path         the project file the session is saved in      project_changed()
    modified             unsaved subjects, frames or results           modified_changed()
    scatter              the shape-space plot's axes (ScatterAxes)     view_changed()
    kernels              "unknown" | "compiling" | "ready" | "failed"  kernels_changed()
    live                 a live source is shown (no subject's fit)
    status               the status model (StatusModel): the job that runs, its progress,
                         the last job's outcome, a log of jobs, passing notes

Controllers change it and panels show it; neither reaches into the window. Linked selection
(the dataset tree, the shape-space plot, the fit table, the 3D view's subjects) is
`select()`'s one signal; starting over is `clear()`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

from handstudio.app.session import Session


class Signal:
    """A plain-Python signal: callbacks connected in order, called by emit(*args)."""

    def __init__(self):
        self._slots: list = []

    def connect(self, callback):
        self._slots.append(callback)
        return callback

    def disconnect(self, callback) -> None:
        if callback in self._slots:
            self._slots.remove(callback)

    def emit(self, *args) -> None:
        for callback in list(self._slots):
            callback(*args)


# ---------------------------------------------------------------------------------------
# the status model: one job's progress, its outcome, passing notes
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JobLine:
    """The job that runs: its title ("Fit"), its line of text, its phase ("compiling",
    "initialising", "iterating", ...) and the fraction done (0..1; None: not known, the bar
    is busy)."""

    title: str
    text: str
    phase: str = ""
    fraction: float | None = 0.0
    started: float = 0.0
    counter: str = ""            # shown on the bar instead of the percentage ("2 of 4 subjects")


class StatusModel:
    """What the status bar shows, owned here (app.controllers.jobs.StatusBar draws it):

    - `job`: the one job running (JobLine) or None; begin() / progress() / finish().
      Its fraction only moves forward (progress() keeps the largest seen) and a job that
      succeeds ends at 1.0; `fractions` records every value shown (None while busy).
    - `outcome`: (title, text, ok) of the last job that ended; it stays until the next
      one ends (the status bar's "last job" button; the log reopens the older ones).
    - `background`: work that runs beside the jobs ({key: text}: the kernels compiling).
    - `note`: a passing remark ("995 points from ..."), replaced by the next one.
    - `log`: [(time, title, text)] of every job's start, phases and outcome.

    line() is the one text of the status line: the job's, else the background's, else the
    note; texts from different sources are never joined.
    """

    def __init__(self):
        self.changed = Signal()
        self.job: JobLine | None = None
        self.outcome: tuple | None = None
        self.background: dict = {}
        self.note = ""
        self.log: list = []
        self.fractions: list = []

    # ---- jobs --------------------------------------------------------------------
    def begin(self, title: str, text: str, fraction: float | None = 0.0,
              phase: str = "starting") -> None:
        """A job starts (the one before, if any, is replaced)."""
        self.job = JobLine(title, text, phase, None if fraction is None else
                           _clip(fraction), time.monotonic())
        self.fractions = [self.job.fraction]
        self.note = ""
        self._log(title, text)
        self.changed.emit()

    def progress(self, text: str | None = None, fraction: float | None = None,
                 phase: str | None = None, busy: bool = False, counter: str | None = None) -> None:
        """The job moved on: its text, fraction (kept from going back), phase and the bar's
        `counter` text (None: as it was); busy=True shows the bar busy."""
        job = self.job
        if job is None:
            return
        last = max((f for f in self.fractions if f is not None), default=0.0)
        if busy:
            f = None
        elif fraction is None:
            f = job.fraction
        else:
            f = max(last, _clip(fraction))
        new_phase = job.phase if phase is None else phase
        if new_phase != job.phase:
            self._log(job.title, text or new_phase)
        self.job = replace(job, text=job.text if text is None else text, phase=new_phase,
                           fraction=f, counter=job.counter if counter is None else counter)
        if f != job.fraction or not self.fractions:
            self.fractions.append(f)
        self.changed.emit()

    def finish(self, text: str, ok: bool = True) -> None:
        """The job ended: `text` is its outcome (kept visible); a success ends at 1.0."""
        title = self.job.title if self.job is not None else ""
        if self.job is not None and ok:
            self.fractions.append(1.0)
            self.job = replace(self.job, fraction=1.0)
        self.job = None
        self.outcome = (title, text, bool(ok))
        self._log(title, text)
        self.changed.emit()

    def elapsed(self) -> float:
        return 0.0 if self.job is None else time.monotonic() - self.job.started

    # ---- the rest ------------------------------------------------------------------
    def say(self, text: str) -> None:
        """A passing note (replaces the last one; never joins a job's text)."""
        self.note = str(text).splitlines()[0] if text else ""
        self.changed.emit()

    def set_background(self, key: str, text: str | None) -> None:
        """Work beside the jobs (None: it ended)."""
        if text is None:
            if self.background.pop(key, None) is None:
                return
        else:
            if self.background.get(key) == text:
                return
            self.background[key] = text
            self._log("", text)
        self.changed.emit()

    def record(self, title: str, text: str) -> None:
        """A line in the log only (e.g. what a background work ended with)."""
        self._log(title, text)
        self.changed.emit()

    def line(self) -> str:
        if self.job is not None:
            return self.job.text
        if self.background:
            return next(reversed(self.background.values()))
        return self.note

    def log_text(self) -> str:
        return "\n".join(time.strftime("%H:%M:%S", time.localtime(t)) + "  "
                         + (f"{title}: " if title and not text.startswith(title) else "")
                         + text for t, title, text in self.log)

    def _log(self, title: str, text: str) -> None:
        self.log.append((time.time(), title, text))
        del self.log[:-500]


def _clip(f: float) -> float:
    return min(max(float(f), 0.0), 1.0)


# ---------------------------------------------------------------------------------------
# the app's state
# ---------------------------------------------------------------------------------------
SCATTER_MODES = ("pair", "pca", "matrix")


@dataclass(frozen=True)
class ScatterAxes:
    """The shape-space plot's axes: "pair" (beta_x against beta_y, 1-based), "pca" (the
    first two principal directions of the betas) or "matrix" (every pair, K <= 5)."""

    mode: str = "pair"
    x: int = 2
    y: int = 3

    def to_dict(self) -> dict:
        return {"mode": self.mode, "x": int(self.x), "y": int(self.y)}

    @classmethod
    def from_dict(cls, d) -> ScatterAxes:
        """From a project's settings (anything unknown gives the default)."""
        if not isinstance(d, dict):
            return cls()
        mode = d.get("mode") if d.get("mode") in SCATTER_MODES else cls.mode
        x, y = d.get("x", cls.x), d.get("y", cls.y)
        ok = all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 64 for v in (x, y))
        return cls(mode, x, y) if ok else cls(mode)


class AppState:
    """The session's state (module docstring). Change it through these methods: each says
    what changed by its signal."""

    def __init__(self, model, source: str = "model"):
        self.model, self.source = model, source
        self.session = Session()
        self.selection = None            # (subject, frame or -1) or None
        self.frame = None                # the engine Frame shown
        self.project_path = None
        self.scatter = ScatterAxes()
        self.kernels = "unknown"
        self.live = False
        self.status = StatusModel()
        for name in ("model_changed", "subjects_changed", "selection_changed",
                     "frame_changed", "result_changed", "project_changed",
                     "modified_changed", "view_changed", "kernels_changed"):
            setattr(self, name, Signal())

    # ---- reading -------------------------------------------------------------------
    @property
    def subjects(self) -> list:
        return self.session.subjects

    @property
    def modified(self) -> bool:
        return self.session.modified

    def subject(self, i):
        """SubjectEntry i, or None when there is none."""
        if i is None or not 0 <= i < len(self.subjects):
            return None
        return self.subjects[i]

    def selected_subject(self):
        """The index of the selected subject, or None."""
        sel = self.selection
        if sel is not None and 0 <= sel[0] < len(self.subjects):
            return sel[0]
        return None

    def shown_result(self):
        """(FitResult, frame index) when the frame shown is the selected subject's and that
        subject was fitted with a model of this topology, else (None, None)."""
        import numpy as np

        if self.selection is None or self.live or self.frame is None:
            return None, None
        si, fi = self.selection
        entry = self.subject(si)
        res = None if entry is None else entry.result
        if res is None or fi < 0 or fi >= res.n_frames:
            return None, None
        if res.model.n_vertices != self.model.n_vertices or \
                not np.array_equal(res.model.faces, self.model.faces):
            return None, None
        return res, fi

    # ---- changing ------------------------------------------------------------------
    def set_model(self, model, source: str = "model") -> None:
        self.model, self.source = model, source
        self.model_changed.emit()

    def set_modified(self, on: bool = True) -> None:
        if self.session.modified != bool(on):
            self.session.modified = bool(on)
            self.modified_changed.emit()

    def add_subjects(self, entries) -> list:
        """Append entries; returns their indices."""
        idx = self.session.add(entries)
        self.set_modified()
        self.subjects_changed.emit()
        return idx

    def replace_subjects(self, entries) -> None:
        """The session is now `entries` (nothing selected, nothing shown)."""
        self.session.subjects[:] = list(entries)
        self._deselect()
        self.subjects_changed.emit()

    def remove_subject(self, i: int) -> None:
        """Close subject i (the selection follows the subjects after it)."""
        if self.subject(i) is None:
            return
        del self.session.subjects[i]
        sel = self.selection
        if sel is not None and sel[0] == i:
            self._deselect()
        elif sel is not None and sel[0] > i:
            self.selection = (sel[0] - 1, sel[1])
        self.set_modified()
        self.subjects_changed.emit()

    def frames_added(self, i: int) -> None:
        """Subject i has new frames (a capture, an opened file)."""
        self.set_modified()
        self.subjects_changed.emit()

    def clear(self) -> None:
        """Start over: no subjects, no project, nothing selected, not modified."""
        self.session.subjects[:] = []
        self._deselect()
        self.project_path = None
        self.scatter = ScatterAxes()
        self.session.modified = False
        self.subjects_changed.emit()
        self.project_changed.emit()
        self.modified_changed.emit()
        self.view_changed.emit()

    def select(self, subject, frame: int = -1, shown=None) -> None:
        """Select (subject, frame) (None: nothing) and show `shown` (its engine Frame, or
        None to keep the frame shown when only the subject row was chosen)."""
        new = None if subject is None else (int(subject), int(frame))
        if shown is not None:
            self.frame = shown
            self.live = False
        old, self.selection = self.selection, new
        if shown is not None:
            self.frame_changed.emit()
        if old != new or shown is not None:
            self.selection_changed.emit()

    def show_frame(self, frame, live: bool = False) -> None:
        """Show a frame that belongs to no subject (a live source's)."""
        self.frame, self.live = frame, bool(live)
        self.frame_changed.emit()

    def set_result(self, i: int, result, beta=None) -> None:
        """Subject i's fit result (None drops it) and shape (default: the result's)."""
        entry = self.subject(i)
        if entry is None:
            return
        entry.result = result
        entry.beta = result.beta if beta is None and result is not None else beta
        self.set_modified()
        self.result_changed.emit(i)

    def set_project_path(self, path) -> None:
        from pathlib import Path

        self.project_path = None if path is None else Path(path)
        self.project_changed.emit()

    def set_scatter(self, axes: ScatterAxes) -> None:
        """The shape-space axes (saved with a project: a change is unsaved)."""
        if axes != self.scatter:
            self.scatter = axes
            if self.subjects:
                self.set_modified()
            self.view_changed.emit()

    def set_kernels(self, kernels: str) -> None:
        if kernels != self.kernels:
            self.kernels = kernels
            self.kernels_changed.emit()

    def _deselect(self) -> None:
        had = self.selection is not None or self.frame is not None
        self.selection, self.frame, self.live = None, None, False
        if had:
            self.frame_changed.emit()
            self.selection_changed.emit()
