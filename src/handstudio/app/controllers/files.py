"""Files: open (by the format table, app.session.read_file; folders as recordings, datasets
or evaluation reports), projects (save, save as, autosave, recovery; the conversion is
app.session's), recent files (QSettings), export (engine.files.export) and the
unsaved-changes question. Every failure shows a message naming the file and changes
nothing."""
from __future__ import annotations

from pathlib import Path

from PySide6 import QtCore, QtWidgets

from handstudio.app import session as sess
from handstudio.app.settings import settings
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.files.project import SUFFIX as PROJECT_SUFFIX

MAX_RECENT = 10
AUTOSAVE_MS = 60_000       # a saved project with unsaved changes is autosaved this often


def _filter(title: str, patterns) -> str:
    return f"{title} ({' '.join(patterns)})"


def open_filter() -> str:
    """The open dialog's filters, from the format table (what app.session.read_file opens,
    RealSense files and the public datasets' annotation files)."""
    t = sess.format_table()
    recordings = tuple(f"*{x}" for x in t.suffixes("recording"))      # .bag, .db3
    datasets = tuple(q for r in t.rows("dataset") for q in r.patterns)
    return ";;".join([
        _filter("HandStudio files", dict.fromkeys(t.patterns(sess.OPENED_KINDS) + recordings)),
        _filter("RealSense recordings", recordings),
        _filter("Dataset annotations", datasets),
        _filter("HandStudio project", t.patterns("project")),
        _filter("HandStudio model or fit result", t.patterns(("model", "result"))),
        _filter("Point clouds", t.patterns("cloud")),
        _filter("Depth images", t.patterns("depth"))])


def export_formats() -> dict:
    """{suffix: export format name} of the format table's exports (engine.files.export)."""
    return {s: r.name for r in sess.format_table().rows("export") for s in r.suffixes}


def export_filter() -> str:
    """The export dialog's filters: one per export of the format table."""
    return ";;".join(_filter(r.title, [f"*{x}" for x in r.suffixes])
                     for r in sess.format_table().rows("export"))


class FilesController(QtCore.QObject):
    """The File menu's work on `state` (app.state.AppState; `state.project_path` is the
    project file the session is saved in). It uses the dataset controller (what is
    shown), the pose edits (unsaved pose edits, the pose restored), the pose and fit
    panels (a project's pose and choices) and `parent` for its dialogs. `title_changed`
    (str) is the window's title: the project's name, and [*] for unsaved changes."""

    title_changed = QtCore.Signal(str)
    report_opened = QtCore.Signal(str, object)      # (folder, report): show it

    def __init__(self, state, *, dataset, edits, pose, fit_panel, scene, warn,
                 recent_menu: QtWidgets.QMenu, parent=None):
        super().__init__(parent)
        self.state, self.dataset, self.edits = state, dataset, edits
        self.pose, self.fit_panel, self.scene, self.warn = pose, fit_panel, scene, warn
        self.parent_widget = parent
        self.recent_menu = recent_menu
        recent_menu.aboutToShow.connect(self.fill_recent_menu)
        self.fill_recent_menu()
        self.autosave_timer = QtCore.QTimer(self, interval=AUTOSAVE_MS, timeout=self.autosave)
        self.autosave_timer.start()
        self.busy = lambda: False            # a fit runs (no autosave): set by the window
        state.project_changed.connect(self._title)
        state.modified_changed.connect(self._title)
        state.subjects_changed.connect(self._title)
        edits.undo_stack.cleanChanged.connect(self._title)

    @property
    def project_path(self):
        return self.state.project_path

    @project_path.setter
    def project_path(self, path) -> None:
        self.state.set_project_path(path)

    def window_title(self) -> str:
        """"NAME.hsproj[*] - HandStudio" ([*]: Qt's place for the unsaved mark), "Untitled[*]
        - HandStudio" for subjects not saved yet, else "HandStudio[*]"."""
        if self.project_path is not None:
            return f"{self.project_path.name}[*] - HandStudio"
        return "Untitled[*] - HandStudio" if self.state.subjects else "HandStudio[*]"

    def _title(self, *_a) -> None:
        self.title_changed.emit(self.window_title())

    # ---- where the dialogs start -----------------------------------------------------
    def last_dir(self) -> str:
        """The folder the last file dialog opened or saved in (else the working one)."""
        d = str(settings().value("files/last_dir", "") or "")
        return d if d and Path(d).is_dir() else str(Path.cwd())

    def _remember_dir(self, path) -> None:
        p = Path(path)
        s = settings()
        s.setValue("files/last_dir", str(p.parent))
        s.sync()

    # ---- opening ---------------------------------------------------------------------
    def open_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self.parent_widget, "Open",
                                                        self.last_dir(), open_filter())
        if path:
            self.open_path(path)

    def open_folder_dialog(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(
            self.parent_widget, "Open recording or dataset folder", self.last_dir())
        if path:
            self.open_folder(path)

    def open_report_dialog(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(
            self.parent_widget, "Open evaluation report folder (handstudio eval --out)",
            self.last_dir())
        if path:
            self.open_report(path)

    def open_path(self, path) -> bool:
        """Open a file by its suffix (a folder as a recording/dataset or a report); on
        failure show a message naming it and keep the state."""
        path = Path(path)
        if path.is_dir():
            from handstudio.app.panels.report_panel import is_report_folder

            return self.open_report(path) if is_report_folder(path) else self.open_folder(path)
        if sess.opens_as_subjects(path):          # a .bag/.db3, a dataset's annotations
            return self.open_folder(path)
        try:
            kind, what = sess.read_file(path)
            if kind == "project":
                if not self.may_close():
                    return False
                self._open_project(what, path)
            elif kind == "model":
                self.state.set_model(what, source=str(path))
            elif kind == "result":
                if not self._add_or_replace(what.name):
                    return False
                self.dataset.add_result_entry(what)
            else:
                self.dataset.add_file_frame(what)
        except HandStudioError as exc:
            if not (path.suffix.lower() == PROJECT_SUFFIX and self._recover(path, exc)):
                self.warn("Could not open file", str(exc))
                return False
        self.add_recent(path)
        return True

    def _add_or_replace(self, what: str) -> bool:
        """Subjects are open: add `what` to them or replace them (asking to save unsaved
        changes first)? False: cancelled."""
        if not self.state.subjects:
            return True
        from handstudio.app.panels.job_dialogs import ADD, REPLACE, choose

        n = len(self.state.subjects)
        answer = choose(self.parent_widget, "Add or replace?",
                        f"{n} subject{'s are' if n != 1 else ' is'} open. Add {what} to "
                        f"{'them' if n != 1 else 'it'}, or replace the session by it?",
                        [ADD, REPLACE], ADD)
        if answer == REPLACE:
            if not self.may_close():
                return False
            self.start_over(ask=False)
            return True
        return answer == ADD

    def _recover(self, path: Path, exc: HandStudioError) -> bool:
        """The project's main file did not load: offer its newer autosave (if there is one
        and it loads). True if the autosave was opened."""
        from handstudio.engine.files.project import find_autosave, load_project

        auto = find_autosave(path)
        if auto is None:
            return False
        try:
            project = load_project(auto)
        except HandStudioError:
            return False
        B = QtWidgets.QMessageBox
        answer = B.question(
            self.parent_widget, "Open the autosave?",
            f"{exc}\n\nIts autosave ({auto.name}, newer than the file) loads. Open it? "
            "(Saving then writes the project file again.)", B.Yes | B.No, B.Yes)
        if answer != B.Yes:
            return False
        self.set_project(project, path)
        self.state.set_modified(True)          # the file on disk is still the broken one
        return True

    def open_folder(self, path) -> bool:
        """Open a recording (a folder or a .bag/.db3: one subject), a dataset folder (its
        subjects) or a public dataset (its subjects); with subjects open, asks whether to
        add them or replace the session."""
        path = Path(path)
        try:
            entries = sess.entries_for_folder(path)
        except HandStudioError as exc:
            self.warn("Could not open folder", str(exc))
            return False
        if not self._add_or_replace(path.name):
            return False
        self.dataset.added(self.state.add_subjects(entries))
        self.add_recent(path)
        return True

    def open_report(self, path) -> bool:
        """Show an evaluation report folder (`handstudio eval --out`) in its dock; a bad
        folder shows a message naming it."""
        from handstudio.app.panels.report_panel import load_report

        path = Path(path)
        try:
            rep = load_report(path)
        except HandStudioError as exc:
            self.warn("Could not open evaluation report", str(exc))
            return False
        self.report_opened.emit(str(path), rep)
        self.add_recent(path)
        return True

    def _open_project(self, project, path: Path) -> None:
        """A project; if a newer autosave exists (a crash), offer to recover it."""
        from handstudio.engine.files.project import discard_autosave, find_autosave, load_project

        auto = find_autosave(path)
        recovered = False
        if auto is not None:
            B = QtWidgets.QMessageBox
            answer = B.question(
                self.parent_widget, "Recover unsaved changes?",
                f"{path} has an autosave newer than the file ({auto.name}), left by a session "
                "that did not save. Recover it?", B.Yes | B.No, B.Yes)
            if answer == B.Yes:
                project, recovered = load_project(auto), True
            else:
                discard_autosave(path)
        self.set_project(project, path)
        self.state.set_modified(recovered)     # recovered changes are not in the file

    # ---- starting over ---------------------------------------------------------------
    def new(self) -> bool:
        """File > New: an empty session (asks to save unsaved changes first)."""
        if not self.may_close():
            return False
        self.start_over(ask=False)
        self.state.status.say("New session")
        return True

    def start_over(self, ask: bool = True) -> bool:
        """No subjects, no project, nothing selected (the model stays)."""
        if ask and not self.may_close():
            return False
        self.dataset.replace([])
        self.state.clear()
        self.mark_saved()
        self.scene.update_now()
        return True

    # ---- projects --------------------------------------------------------------------
    def view_choices(self) -> dict:
        """The views' choices saved in a project: the shape-space axes and the selection."""
        st = self.state
        out = {"scatter": st.scatter.to_dict()}
        si = st.selected_subject()
        if si is not None:
            out["selection"] = {"subject": st.subjects[si].name,
                                "frame": int(st.selection[1])}
        return out

    def to_project(self):
        """The session as an engine.files.project.Project (model embedded)."""
        st = self.state
        return sess.session_to_project(st.session, st.model, self.pose.theta(),
                                       self.pose.beta(), self.fit_panel.choices(),
                                       view=self.view_choices())

    def set_project(self, project, path=None) -> None:
        """Replace the session by a loaded project (its model, subjects, pose, choices,
        shape-space axes and selection)."""
        from handstudio.app.state import ScatterAxes

        st = self.state
        state = sess.session_from_project(project, st.model)
        self.dataset.replace(state.subjects)
        st.set_model(state.model, source=f"project {Path(path).name}" if path else "project")
        if state.theta is not None:
            self.edits.apply(state.theta, state.beta)
        self.fit_panel.restore_choices(state.choices)
        st.set_scatter(ScatterAxes.from_dict(state.view.get("scatter")))
        self.project_path = Path(path) if path else None
        self.mark_saved()
        sel = state.view.get("selection") if isinstance(state.view.get("selection"),
                                                        dict) else {}
        si = st.session.find(sel.get("subject")) if isinstance(sel.get("subject"),
                                                               str) else None
        fi = sel.get("frame") if isinstance(sel.get("frame"), int) else 0
        if si is None and state.subjects:
            si, fi = 0, 0
        if si is not None and st.subjects[si].frames and 0 <= fi < len(st.subjects[si].frames):
            self.dataset.select_frame(si, fi)
        elif si is not None:
            self.dataset.select_subject(si)
        else:
            self.scene.update_now()

    def is_modified(self) -> bool:
        """Unsaved changes: edits since the last save/open, or new subjects/frames/results."""
        return self.state.modified or not self.edits.undo_stack.isClean()

    def mark_saved(self) -> None:
        self.edits.undo_stack.setClean()
        self.state.set_modified(False)
        self._title()

    def save(self) -> bool:
        if self.project_path is None:
            return self.save_as()
        return self.save_to(self.project_path)

    def save_as(self) -> bool:
        start = str(self.project_path or Path(self.last_dir()) / "hand.hsproj")
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self.parent_widget, "Save project", start, "HandStudio project (*.hsproj)")
        if not path:
            return False
        if not path.endswith(PROJECT_SUFFIX):
            path += PROJECT_SUFFIX
        return self.save_to(path)

    def save_to(self, path) -> bool:
        from handstudio.engine.files.project import discard_autosave, save_project

        try:
            save_project(path, self.to_project())
        except (HandStudioError, OSError) as exc:
            self.warn("Could not save project", f"{path}: {exc}")
            return False
        self.project_path = Path(path)
        discard_autosave(path)
        self.mark_saved()
        self.add_recent(path)
        self.state.status.say(f"Saved {path}")
        return True

    def autosave(self) -> bool:
        """Write the project's autosave (engine.files.project.save_autosave) if it has a file and
        unsaved changes; a crash then leaves them for recovery on the next open."""
        from handstudio.engine.files.project import save_autosave

        if self.project_path is None or not self.is_modified() or self.busy():
            return False
        try:
            save_autosave(self.to_project(), self.project_path)
        except (HandStudioError, OSError) as exc:
            self.state.status.say(f"Autosave failed: {exc}")
            return False
        return True

    def may_close(self) -> bool:
        """Ask to save unsaved changes; False when the user cancels (or saving failed).
        Discard also removes the project's autosave: the changes are not wanted."""
        if not self.is_modified() or not (self.state.subjects or self.project_path):
            return True
        B = QtWidgets.QMessageBox
        answer = B.question(
            self.parent_widget, "Unsaved changes",
            "Save the project before closing?" if self.project_path is None else
            f"Save the changes to {self.project_path.name} before closing?",
            B.Save | B.Discard | B.Cancel, B.Save)
        if answer == B.Discard and self.project_path is not None:
            from handstudio.engine.files.project import discard_autosave

            discard_autosave(self.project_path)
        return not (answer == B.Cancel or (answer == B.Save and not self.save()))

    # ---- export ----------------------------------------------------------------------
    def export_source(self):
        """engine.files.export_source.ExportSource of the current subject's fit, else the shown hand."""
        from handstudio.engine.files.export_source import ExportSource, source_from_result

        st = self.state
        si = self.dataset.current_subject()
        if si is not None and st.subjects[si].result is not None:
            s = st.subjects[si]
            return source_from_result(s.result, name=s.name)
        return ExportSource(model=st.model, beta=self.pose.beta(),
                            thetas=self.pose.theta()[None], name="shown hand")

    def export_to(self, path, fmt=None, frame: int | None = None) -> bool:
        from handstudio.engine.files.export import export

        path = Path(path)
        fmt = fmt or export_formats().get(path.suffix.lower())
        sel = self.state.selection
        if frame is None:
            frame = sel[1] if sel is not None and sel[1] >= 0 else 0
        try:
            src = self.export_source()
            export(src, fmt or "glb", path, frame=min(frame, max(src.n_frames - 1, 0)))
        except (HandStudioError, OSError) as exc:
            self.warn("Could not export", f"{path}: {exc}")
            return False
        self._remember_dir(path)
        self.state.status.say(f"Exported {path}")
        return True

    def export_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self.parent_widget, "Export", str(Path(self.last_dir()) / "hand.glb"),
            export_filter())
        if path:
            self.export_to(path)

    # ---- recent files (QSettings) ----------------------------------------------------
    def recent_files(self) -> list:
        value = settings().value("files/recent", [])
        if isinstance(value, str):          # QSettings gives a str for one-element lists
            value = [value]
        return [str(v) for v in (value or [])]

    def add_recent(self, path) -> None:
        p = str(Path(path).resolve())
        self._set_recent([p] + [f for f in self.recent_files() if f != p])
        self._remember_dir(p)

    def clear_recent(self) -> None:
        self._set_recent([])

    def _set_recent(self, files: list) -> None:
        s = settings()
        s.setValue("files/recent", files[:MAX_RECENT])
        s.sync()
        self.fill_recent_menu()

    def fill_recent_menu(self) -> None:
        """Full paths, only those that still exist (the others stay in the list: a
        disconnected drive may come back)."""
        menu = self.recent_menu
        menu.clear()
        files = [f for f in self.recent_files() if Path(f).exists()]
        for i, f in enumerate(files):
            act = menu.addAction(f"&{i + 1} {f}" if i < 9 else f)
            act.setToolTip(f)
            act.setData(f)
            act.triggered.connect(lambda _c=False, f=f: self.open_path(f))
        if files:
            menu.addSeparator()
        menu.addAction("Clear list", self.clear_recent).setEnabled(bool(self.recent_files()))
