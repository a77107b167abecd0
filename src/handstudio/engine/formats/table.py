"""The format table: every file HandStudio reads or writes, one row per format.

A row (`Format`) says what a file of that format holds (`kind`), how it is named
(`suffixes`, or `folder` for a folder), how to tell it from another format of the same
suffix (`detect`: a cheap look, no data read), and which function reads it and which
writes it. Readers and writers live in one module per format (engine.formats.ply, ...);
each module registers its rows here when it is imported (TABLE.register). The
data-level formats are engine.formats' own modules (importing engine.formats imports
them all); the formats of objects made higher in the engine register from there: fit
results and pose files (engine.fit.result, engine.formats.pose_file), pose sequences,
projects and the exports (engine.files.animation, engine.files.project,
engine.files.export). engine.files.catalog imports all of those, so whoever dispatches
on the whole table (the command line, the window's open and export dialogs) imports it.

Kinds (what a reader returns / a writer takes):

    cloud        a point cloud: Frame (camera None)          read(path, units="m")
                                                             write(path, points, normals)
    depth        a depth image: (H, W) float32 metres         read(path, camera=None,
                                                                   depth_unit_m=None)
                                                             write(path, depth_m, unit_m)
    frame        one frame file of a public dataset, read     read(path, options=None)
                 with the dataset's camera: Frame
    recording    a recorded sequence: FrameSequence           read(path)
                 (engine.formats.sequence)
    dataset      a public dataset's file or folder:           read(path, select=None,
                 [FrameSequence] with joint annotations            nyu_center="matlab")
    model        a hand model: HandModel                      read(path); write(path, model)
    result       a fit result: FitResult                      read(path); write(path, result)
    pose         initial poses of a fit: (D,) or (F, D)       read(path, n_dofs, names=None)
    poses        a tracked pose sequence: TrackedSequence     read(path); write(path, seq)
    project      a project: Project                           read(path, allow_outside=None)
                                                             write(path, project)
    mesh         a triangle mesh                              write(path, vertices, faces,
                                                                    normals=None, comment="")
    export       what `handstudio export` writes from an      write(path, src, frame=0,
                 ExportSource (engine.files.export)                 level=2, rest=False,
                                                                    pose_as="animation")
    poses-export what it writes from a pose sequence          write(path, seq, level=None)

A lookup (`find`) takes the rows of the kinds asked for whose suffix (or folder-ness)
fits the path; rows with a `detect` are asked first, in the order they were registered,
then the first row without one. Nothing here opens a file: `detect` functions read at
most a header, through engine.core.guard.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from handstudio.engine.core.errors import HandStudioError


@dataclass(frozen=True, eq=False)
class Format:
    """One format: a row of the table (module docstring).

    name     : short name, unique within its kind ("ply", "nyu", "glb"; the --format of
               an export)
    kind     : what the file holds (module docstring)
    title    : words for dialogs and messages ("PLY point cloud")
    suffixes : lower-case file suffixes with the dot; () for a folder format
    read     : reader (signature by kind), or None (write-only)
    write    : writer (signature by kind), or None (read-only)
    detect   : detect(Path) -> bool, a cheap look that never raises: is this file (or
               folder) of this format? None: the suffix says so
    folder   : the format is a folder (its detect says which folders)
    patterns : file names a dialog offers besides *.suffix ("joint_data.mat")
    """

    name: str
    kind: str
    title: str
    suffixes: tuple = ()
    read: Callable | None = None
    write: Callable | None = None
    detect: Callable | None = None
    folder: bool = False
    patterns: tuple = ()

    def fits(self, path: Path, is_dir: bool) -> bool:
        """The path's name fits this format (folder-ness and suffix; detect not asked)."""
        if self.folder:
            return is_dir or (bool(self.suffixes) and path.suffix.lower() in self.suffixes)
        return not is_dir and path.suffix.lower() in self.suffixes

    def says_yes(self, path: Path) -> bool:
        """detect(path), False if it raises (a detect must not, but a file may vanish)."""
        if self.detect is None:
            return True
        try:
            return bool(self.detect(path))
        except (HandStudioError, OSError, ValueError):
            return False


def _as_kinds(kinds) -> tuple | None:
    if kinds is None:
        return None
    return (kinds,) if isinstance(kinds, str) else tuple(kinds)


class FormatTable:
    """The rows, in the order they were registered (module docstring)."""

    def __init__(self):
        self._rows: list = []

    def register(self, fmt: Format) -> Format:
        """Add `fmt` (a row of the same kind and name is replaced: registering twice, e.g.
        on a module reload, keeps one)."""
        self._rows = [r for r in self._rows if not (r.kind == fmt.kind and r.name == fmt.name)]
        self._rows.append(fmt)
        return fmt

    def unregister(self, fmt: Format) -> None:
        """Remove the row `fmt` (a format added for a while, e.g. by a test)."""
        self._rows = [r for r in self._rows if r is not fmt]

    def rows(self, kinds=None, reads: bool | None = None, writes: bool | None = None) -> list:
        """The rows of `kinds` (None: all), optionally only those with a reader / writer."""
        ks = _as_kinds(kinds)
        return [r for r in self._rows if (ks is None or r.kind in ks)
                and (reads is None or (r.read is not None) == reads)
                and (writes is None or (r.write is not None) == writes)]

    def find(self, path, kinds=None, write: bool = False,
             fallback: bool = False) -> Format | None:
        """The row that reads (write=False) or writes `path` among `kinds`, or None.

        Reading: the rows whose name fits; those with a detect that says yes first (in
        registration order), else the first without a detect; with `fallback`, else the
        first row whose name fits at all (its reader then says what is wrong with the
        file, e.g. that it does not exist). Writing: the first row of the kinds with a
        writer for the suffix (nothing is looked at)."""
        p = Path(path)
        if write:
            suffix = p.suffix.lower()
            for r in self.rows(kinds, writes=True):
                if suffix in r.suffixes:
                    return r
            return None
        is_dir = p.is_dir()
        fitting = [r for r in self.rows(kinds, reads=True) if r.fits(p, is_dir)]
        for r in fitting:
            if r.detect is not None and r.says_yes(p):
                return r
        for r in fitting:
            if r.detect is None:
                return r
        return fitting[0] if fallback and fitting else None

    def reader(self, path, kinds, what: str = "file") -> Format:
        """find(path, kinds), or HandStudioError naming the path and what is supported."""
        r = self.find(path, kinds)
        if r is None:
            p = Path(path)
            raise HandStudioError(f"{p}: unsupported {what} type {p.suffix.lower()!r} "
                                  f"(supported: {', '.join(self.suffixes(kinds))})")
        return r

    def writer(self, path, kinds, what: str = "file") -> Format:
        """find(path, kinds, write=True), or HandStudioError naming the suffixes it writes."""
        r = self.find(path, kinds, write=True)
        if r is None:
            p = Path(path)
            raise HandStudioError(f"{p}: can save {_words(self.suffixes(kinds, write=True))}, "
                                  f"not {p.suffix.lower()!r} ({what})")
        return r

    def named(self, name: str, kinds) -> Format | None:
        """The row called `name` among `kinds` (e.g. an export's --format), or None."""
        for r in self.rows(kinds):
            if r.name == name:
                return r
        return None

    def names(self, kinds, writes: bool | None = None) -> tuple:
        """The rows' names among `kinds`, in order, each once."""
        return tuple(dict.fromkeys(r.name for r in self.rows(kinds, writes=writes)))

    def suffixes(self, kinds=None, write: bool = False) -> tuple:
        """The suffixes of `kinds` that are read (write=False) or written, each once."""
        rows = self.rows(kinds, writes=True) if write else self.rows(kinds, reads=True)
        return tuple(dict.fromkeys(s for r in rows for s in r.suffixes))

    def patterns(self, kinds=None, write: bool = False) -> tuple:
        """Glob patterns for a file dialog: *.suffix of each row, then its patterns."""
        rows = self.rows(kinds, writes=True) if write else self.rows(kinds, reads=True)
        return tuple(dict.fromkeys([f"*{s}" for r in rows for s in r.suffixes]
                                   + [q for r in rows for q in r.patterns]))


def _words(items) -> str:
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " or " + items[-1]


TABLE = FormatTable()
register = TABLE.register
