"""What the window has open: subjects and their frames, with fit results (no Qt here).

A `SubjectEntry` is one subject: a name, a group, its frames (`FrameRef`s that load on
first use and then keep the engine Frame) and, once fitted, its engine FitResult. The
dataset panel lists a `Session`'s subjects; the fit worker takes a subject's frames.

Loading dispatches on the format table (engine.files.catalog: recording folders and
RealSense files, subject and dataset folders, the public datasets, any single frame file,
models, fit results, projects); every reader raises HandStudioError naming the file, and a
failed load leaves the session unchanged (each reader builds its entries first and only
then are they added). `read_file(path)` says what a file is (the table's row for it: by
suffix, an .npz by its kind tag) and reads it.

Projects (engine.files.project): `session_to_project` makes a Project of a session, the
model, the pose shown and the fit panel's `FitChoices`; `session_from_project` gives back
what the window needs to show a loaded one (`ProjectState`).

Dataset jobs: `held_dataset(entries)` is the subjects as an engine Dataset of
`HeldSubject`s (the frames the window holds) for engine.jobs.dataset_fit.fit_dataset (Fit all
subjects); `ClusterChoice` is where that fit or a training runs (threads, a local Dask
cluster of N workers, a scheduler's address) as fit_dataset's and train_model's
`scheduler=` / `workers=`.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.fit.schedules import WINDOW_FIT

# Points per depth frame: enough for a fit, small enough for a responsive view.
DEFAULT_DEPTH_OPTIONS = DepthOptions(max_points=1000)
LOOSE_SUBJECT = "Opened files"
LIVE_SUBJECT = "Live capture"
# what read_file opens: the format table's kinds (a folder or a recording file opens as
# subjects: entries_for_folder)
OPENED_KINDS = ("project", "model", "result", "cloud", "depth")
SUBJECT_KINDS = ("recording", "dataset")


def format_table():
    """The format table with every format registered (engine.files.catalog)."""
    from handstudio.engine.files.catalog import TABLE
    return TABLE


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
    thetas: object = None            # (F, D) poses from a training (no fit result), or None

    @property
    def fitted_beta(self):
        if self.result is not None:
            return self.result.beta
        return self.beta


@dataclass(eq=False)
class Session:
    """The subjects the window shows, in order. `modified`: subjects, frames or results
    changed since the last save or open (pose edits are the undo stack's)."""

    subjects: list = field(default_factory=list)
    modified: bool = False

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


def _absolute_ref(ref: str) -> str:
    """A frame reference with its file made absolute ("FILE.db3#i" keeps its "#i")."""
    from handstudio.engine.formats.realsense_file import FRAME_SEP, SUFFIXES
    head, sep, tail = str(ref).rpartition(FRAME_SEP)
    if sep and Path(head).suffix.lower() in SUFFIXES and tail.isdigit():
        return f"{Path(head).resolve()}{FRAME_SEP}{tail}"
    return str(Path(ref).resolve())


def _recording_refs(rec, options):
    """One FrameRef per frame of any recording (folder, RealSense file, dataset sequence)."""
    return [FrameRef(rec.frame_label(i), loader=(lambda i=i: rec.frame(i, options)),
                     path=_absolute_ref(rec.frame_ref(i)))
            for i in range(len(rec))]


def is_recording_file(path) -> bool:
    """A RealSense recording (.bag, .db3): opens as a subject, like a recording folder."""
    from handstudio.engine.formats.recording import is_recording_file as is_file
    return is_file(path)


def opens_as_subjects(path) -> bool:
    """Files that open like folders (entries_for_folder): the table's recording files
    (RealSense .bag/.db3) and public datasets' annotation files (NYU joint_data.mat, MSRA
    joint.txt, ICVL labels, HANDS2017 annotations). A dataset's single frame file opens as
    one frame."""
    p = Path(path)
    return p.is_file() and format_table().find(p, SUBJECT_KINDS) is not None


def entries_for_folder(path, options: DepthOptions | None = None) -> list:
    """SubjectEntries for a recording (a folder, or a RealSense .bag/.db3 file: one
    subject), a dataset folder (one per subject), or a public dataset's file or folder
    (NYU, ICVL, MSRA15, HANDS2017: one per subject it names). HandStudioError (naming the
    path) if it is none of these."""
    from handstudio.engine.formats.datasets import group_by_subject
    from handstudio.engine.formats.recording import (SUBJECT_NAME, is_recording, read_dataset,
                                                     read_recording, read_subject)

    table = format_table()
    options = options or DEFAULT_DEPTH_OPTIONS
    path = Path(path)
    if is_recording_file(path):
        rec = table.find(path, "recording").read(path)
        return [SubjectEntry(path.stem, _recording_refs(rec, options), rec.group, str(path))]
    public = table.find(path, "dataset")
    if not path.is_dir() and public is None:
        raise HandStudioError(f"{path}: not a folder")
    if not path.is_dir() or (not is_recording(path) and not (path / SUBJECT_NAME).is_file()
                             and public is not None):
        out = []
        for name, seqs in group_by_subject(public.read(path)):
            refs = []
            for seq in seqs:
                for r in _recording_refs(seq, options):
                    if len(seqs) > 1:
                        r.label = f"{seq.name.split('/')[-1]}/{r.label}"
                    refs.append(r)
            out.append(SubjectEntry(name, refs, None, str(seqs[0].path)))
        return out
    if is_recording(path):
        rec = read_recording(path)
        return [SubjectEntry(path.name, _recording_refs(rec, options), rec.group, str(path))]
    if (path / SUBJECT_NAME).is_file():
        subjects = [read_subject(path)]
    else:
        subjects = read_dataset(path).subjects
    out = []
    for s in subjects:
        refs = []
        for rec in s.recordings:
            many = len(s.recordings) > 1
            for r in _recording_refs(rec, options):
                if many and not r.label.startswith(rec.path.name):
                    r.label = f"{rec.path.name}/{r.label}"
                refs.append(r)
        out.append(SubjectEntry(s.name, refs, s.group, str(s.path)))
    return out


def frame_ref_for_file(path, options: DepthOptions | None = None) -> FrameRef:
    """A FrameRef for one cloud or depth-image file, loaded now (so errors show now)."""
    from handstudio.engine.data.inputs import load_frame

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


def read_file(path) -> tuple:
    """(kind, what) for a file the window opens, by its row of the format table (its
    suffix; an .npz by its kind tag): ("model", HandModel), ("result", SubjectEntry),
    ("project", Project) or ("frame", FrameRef) for a point cloud or depth image.
    HandStudioError naming the file when it is missing, of a suffix HandStudio does not
    open, or unreadable."""
    table = format_table()
    path = Path(path)
    opened = table.suffixes(OPENED_KINDS)
    if path.suffix.lower() not in opened:
        raise HandStudioError(f"{path}: HandStudio cannot open '{path.suffix}' files "
                              f"(it opens: {', '.join(sorted(set(opened)))} and folders)")
    if not path.exists():
        raise HandStudioError(f"{path}: no such file")
    from handstudio.engine.core import guard

    guard.regular_file(path, "file HandStudio opens")
    if path.suffix.lower() == ".npz":
        _npz_kind(path)                  # an archive that does not open says so
    row = table.find(path, OPENED_KINDS)
    if row.kind in ("project", "model"):
        return row.kind, row.read(path)
    if row.kind == "result":
        return "result", entry_for_result(path)[0]
    return "frame", frame_ref_for_file(path)


def _npz_kind(path: Path) -> str:
    """The kind tag of an .npz ("" when it has none: a point cloud), read through
    engine.core.guard (a FIFO or device is refused; only the tag is read); HandStudioError
    naming the file when it is no readable archive."""
    from handstudio.engine.core import guard
    from handstudio.engine.core.npz import open_npz

    with open_npz(path, guard.PROJECT_LIMITS, ".npz file") as z:
        return z.string("kind", 4096, "kind tag") if "kind" in z else ""


# ---------------------------------------------------------------------------------------
# session <-> project (engine.files.project)
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitChoices:
    """The fit panel's choices: the schedule's name (engine.fit.schedules), whether the fit
    starts from the pose set by hand (on the frame shown, or on every frame) and whether it
    first searches the fingers from that pose. Saved in a project's settings."""

    schedule: str = WINDOW_FIT
    start_from_pose: bool = False
    search_fingers: bool = True
    pose_every_frame: bool = False


# what a project's settings hold of FitChoices, by settings key (the schedule is saved but,
# as before, not restored: a project opens with the window's default schedule)
RESTORED_CHOICES = ("start_from_pose", "search_fingers", "pose_every_frame")


@dataclass(eq=False)
class ProjectState:
    """What the window shows of a loaded project: its model, subjects, the saved pose
    (theta (D,), beta (K,); None when absent or not of this model) and the saved fit
    choices (a dict of the RESTORED_CHOICES it holds)."""

    model: object
    subjects: list
    theta: np.ndarray | None = None
    beta: np.ndarray | None = None
    choices: dict = field(default_factory=dict)
    view: dict = field(default_factory=dict)


def session_to_project(session: Session, model, theta, beta, choices: FitChoices,
                       view: dict | None = None):
    """An engine.files.project.Project of the session: the model embedded, every subject
    with its frames (file references, else embedded frames), poses, beta and fit result,
    and in its settings the pose shown (theta (D,), beta (K,)), the fit choices and
    `view` (the views' choices: {"scatter": the shape-space axes, "selection": {"subject":
    name, "frame": index}}; docs/project-format.md)."""
    from handstudio.engine.files.project import FrameEntry, Project
    from handstudio.engine.files.project import SubjectEntry as ProjectSubject

    subjects = []
    for s in session.subjects:
        frames = [FrameEntry(path=ref.path) if getattr(ref, "path", None)
                  else FrameEntry(frame=ref.load()) for ref in s.frames]
        res = s.result
        subjects.append(ProjectSubject(
            name=s.name, frames=frames, group=s.group or "",
            init_thetas=None if res is None else res.init_thetas,
            thetas=None if res is None else res.thetas, beta=s.fitted_beta, result=res))
    settings = {"pose": np.asarray(theta, float).tolist(),
                "beta": np.asarray(beta, float).tolist(), "schedule": choices.schedule,
                "start_from_pose": bool(choices.start_from_pose),
                "search_fingers": bool(choices.search_fingers),
                "pose_every_frame": bool(choices.pose_every_frame)}
    if view:
        settings["view"] = dict(view)
    return Project(model=model, subjects=tuple(subjects), settings=settings)


def _project_frame_ref(fe) -> FrameRef:
    if fe.path is not None:
        from handstudio.engine.data.inputs import load_frame

        return FrameRef(Path(fe.path).name, path=fe.path,
                        loader=lambda p=fe.path: load_frame(p, options=DEFAULT_DEPTH_OPTIONS))
    return FrameRef(Path(fe.frame.source).name or "embedded frame", frame=fe.frame)


def session_from_project(project, model) -> ProjectState:
    """The subjects (frames referenced load on first use), model (the project's, else
    `model`: the window's) and saved pose, choices and view choices of a loaded Project
    (a project without them, from an older HandStudio, gives empty ones)."""
    from handstudio.engine.files.project import project_model

    model = project_model(project) or model
    subjects = [SubjectEntry(s.name, [_project_frame_ref(fe) for fe in s.frames],
                             s.group or None, result=s.result, beta=s.beta)
                for s in project.subjects]
    st = project.settings or {}
    view = st.get("view") if isinstance(st.get("view"), dict) else {}
    state = ProjectState(model, subjects,
                         choices={k: bool(st[k]) for k in RESTORED_CHOICES
                                  if st.get(k) is not None}, view=view)
    pose, beta = st.get("pose"), st.get("beta")
    if pose is not None and len(pose) == model.n_dofs and beta is not None \
            and len(beta) == model.K:
        state.theta, state.beta = np.array(pose, float), np.array(beta, float)
    return state


# ---------------------------------------------------------------------------------------
# Fit all subjects and training on Dask: the session's subjects as an engine Dataset, and
# where the job runs
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ClusterChoice:
    """Where a dataset fit or a training runs (engine.core.cluster): "threads" (training
    only: the threads of one process, as before), "local" (a Dask LocalCluster of
    `workers` processes on this machine) or "scheduler" (the workers of the Dask scheduler
    at `address`, e.g. tcp://host:8786)."""

    mode: str = "local"
    workers: int = 2
    address: str = ""

    MODES = ("threads", "local", "scheduler")

    def __post_init__(self):
        if self.mode not in self.MODES:
            raise HandStudioError(f"unknown place to run {self.mode!r} (one of "
                                  f"{', '.join(self.MODES)})")
        if self.mode == "local" and not 1 <= int(self.workers) <= 1024:
            raise HandStudioError(f"a local Dask cluster needs 1..1024 workers, got "
                                  f"{self.workers}")
        if self.mode == "scheduler" and not self.address.strip():
            raise HandStudioError("give the Dask scheduler's address (e.g. tcp://host:8786)")

    def kwargs(self) -> dict:
        """The `scheduler=` / `workers=` of fit_dataset and train_model."""
        if self.mode == "scheduler":
            return {"scheduler": self.address.strip(), "workers": None}
        if self.mode == "local":
            return {"scheduler": None, "workers": int(self.workers)}
        return {"scheduler": None, "workers": None}

    @property
    def dask(self) -> bool:
        return self.mode != "threads"

    def describe(self) -> str:
        if self.mode == "scheduler":
            return f"on the Dask scheduler {self.address.strip()}"
        if self.mode == "local":
            return f"on {self.workers} local Dask worker{'s' if self.workers != 1 else ''}"
        return "on this process's threads"


@dataclass(frozen=True)
class HeldSubject:
    """A subject as the window holds it, for engine.jobs.dataset_fit.fit_dataset: its name, its
    folder (or None) and its frames, already loaded (engine Frames, read with
    DEFAULT_DEPTH_OPTIONS): what Fit subject would fit."""

    name: str
    path: str | None
    held: tuple

    def frames(self, options=None):
        """The frames as held (`options` is not applied: they were read with
        DEFAULT_DEPTH_OPTIONS, whose max_points the dataset fit is told)."""
        return iter(self.held)


def common_folder(paths):
    """The folder holding every path of `paths` (a subject's folder or file), e.g. the
    dataset folder they were opened from; None when there are none."""
    import os

    parents = [str(Path(p).resolve().parent) for p in paths if p]
    if not parents:
        return None
    try:
        return Path(os.path.commonpath(parents))
    except ValueError:                      # different drives (Windows)
        return None


def held_dataset(entries):
    """An engine.formats.recording.Dataset of SubjectEntries (each one's frames loaded here:
    HandStudioError from a frame that does not load), its path their common folder."""
    from handstudio.engine.formats.recording import Dataset

    subjects = tuple(HeldSubject(e.name, e.path, tuple(r.load() for r in e.frames))
                     for e in entries)
    return Dataset(common_folder(e.path for e in entries), subjects)
