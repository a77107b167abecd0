"""Files: open (by suffix, app.session.read_file; folders as recordings, datasets or
evaluation reports), projects (save, save as, autosave, recovery; the conversion is
app.session's), recent files (QSettings), export (engine.files.export) and the
unsaved-changes question. Every failure shows a message naming the file and changes
nothing."""
from __future__ import annotations

from pathlib import Path

from PySide6 import QtCore, QtWidgets

from handstudio.app import session as sess
from handstudio.app.settings import settings
from handstudio.engine.core.errors import HandStudioError

MAX_RECENT = 10
AUTOSAVE_MS = 60_000       # a saved project with unsaved changes is autosaved this often
OPEN_FILTER = ("HandStudio files (*.hsproj *.npz *.png *.bag *.db3 "
               + " ".join(f"*{s}" for s in sess.CLOUD_SUFFIXES) + ");;"
               "RealSense recordings (*.bag *.db3);;"
               "Dataset annotations (joint_data.mat joint.txt labels.txt test_seq_*.txt "
               "*Annotation*.txt);;"
               "HandStudio project (*.hsproj);;"
               "HandStudio model or fit result (*.npz);;"
               "Point clouds (" + " ".join(f"*{s}" for s in sess.CLOUD_SUFFIXES + (".npz",))
               + ");;Depth images (*.png *.npy)")
EXPORT_FILTER = ("Rigged hand glTF (*.glb);;Posed mesh OBJ (*.obj);;Posed mesh PLY (*.ply);;"
                 "Parameters JSON (*.json);;Parameters CSV (*.csv);;Model file (*.npz)")
EXPORT_FORMATS = {".glb": "glb", ".obj": "obj", ".ply": "ply", ".json": "json", ".csv": "csv",
                  ".npz": "model"}


class FilesController(QtCore.QObject):
    """The File menu's work. `project_path`: the project file the session is saved in."""

    def __init__(self, window, recent_menu: QtWidgets.QMenu):
        super().__init__(window)
        self.window = window
        self.project_path: Path | None = None
        self.recent_menu = recent_menu
        recent_menu.aboutToShow.connect(self.fill_recent_menu)
        self.fill_recent_menu()
        self.autosave_timer = QtCore.QTimer(self, interval=AUTOSAVE_MS, timeout=self.autosave)
        self.autosave_timer.start()

    # ---- opening ---------------------------------------------------------------------
    def open_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self.window, "Open", "", OPEN_FILTER)
        if path:
            self.open_path(path)

    def open_folder_dialog(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(self.window,
                                                          "Open recording or dataset folder")
        if path:
            self.open_folder(path)

    def open_report_dialog(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(
            self.window, "Open evaluation report folder (handstudio eval --out)")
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
        w = self.window
        try:
            kind, what = sess.read_file(path)
            if kind == "project":
                self._open_project(what, path)
            elif kind == "model":
                w.set_model(what, source=str(path))
            elif kind == "result":
                w.dataset.add_result_entry(what)
            else:
                w.dataset.add_file_frame(what)
        except HandStudioError as exc:
            if not (path.suffix.lower() == sess.PROJECT_SUFFIX and self._recover(path, exc)):
                w.warn("Could not open file", str(exc))
                return False
        self.add_recent(path)
        return True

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
            self.window, "Open the autosave?",
            f"{exc}\n\nIts autosave ({auto.name}, newer than the file) loads. Open it? "
            "(Saving then writes the project file again.)", B.Yes | B.No, B.Yes)
        if answer != B.Yes:
            return False
        self.set_project(project, path)
        self.window.session.modified = True          # the file on disk is still the broken one
        return True

    def open_folder(self, path) -> bool:
        """Open a recording (a folder or a .bag/.db3: one subject), a dataset folder (its
        subjects) or a public dataset (its subjects)."""
        path = Path(path)
        try:
            entries = sess.entries_for_folder(path)
        except HandStudioError as exc:
            self.window.warn("Could not open folder", str(exc))
            return False
        self.window.dataset.added(self.window.session.add(entries))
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
            self.window.warn("Could not open evaluation report", str(exc))
            return False
        self.window.show_report(path, rep)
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
                self.window, "Recover unsaved changes?",
                f"{path} has an autosave newer than the file ({auto.name}), left by a session "
                "that did not save. Recover it?", B.Yes | B.No, B.Yes)
            if answer == B.Yes:
                project, recovered = load_project(auto), True
            else:
                discard_autosave(path)
        self.set_project(project, path)
        self.window.session.modified = recovered     # recovered changes are not in the file

    # ---- projects --------------------------------------------------------------------
    def to_project(self):
        """The session as an engine.files.project.Project (model embedded)."""
        w = self.window
        return sess.session_to_project(w.session, w.model, w.panel.theta(), w.panel.beta(),
                                       w.fit_panel.choices())

    def set_project(self, project, path=None) -> None:
        """Replace the session by a loaded project (its model, subjects, pose, choices)."""
        w = self.window
        state = sess.session_from_project(project, w.model)
        w.dataset.replace(state.subjects)
        w.set_model(state.model, source=f"project {Path(path).name}" if path else "project")
        if state.theta is not None:
            w.edits.apply(state.theta, state.beta)
        w.fit_panel.restore_choices(state.choices)
        self.project_path = Path(path) if path else None
        self.mark_saved()
        w.dataset.refresh()
        if state.subjects and state.subjects[0].frames:
            w.dataset.select_frame(0, 0)
        else:
            w.dataset.show_fit_report(0 if state.subjects else None)
        w.scene.update_now()

    def is_modified(self) -> bool:
        """Unsaved changes: edits since the last save/open, or new subjects/frames/results."""
        return self.window.session.modified or not self.window.edits.undo_stack.isClean()

    def mark_saved(self) -> None:
        self.window.edits.undo_stack.setClean()
        self.window.session.modified = False

    def save(self) -> bool:
        if self.project_path is None:
            return self.save_as()
        return self.save_to(self.project_path)

    def save_as(self) -> bool:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self.window, "Save project", str(self.project_path or "hand.hsproj"),
            "HandStudio project (*.hsproj)")
        if not path:
            return False
        if not path.endswith(sess.PROJECT_SUFFIX):
            path += sess.PROJECT_SUFFIX
        return self.save_to(path)

    def save_to(self, path) -> bool:
        from handstudio.engine.files.project import discard_autosave, save_project

        try:
            save_project(path, self.to_project())
        except (HandStudioError, OSError) as exc:
            self.window.warn("Could not save project", f"{path}: {exc}")
            return False
        self.project_path = Path(path)
        discard_autosave(path)
        self.mark_saved()
        self.add_recent(path)
        self.window.statusBar().showMessage(f"Saved {path}", 5000)
        return True

    def autosave(self) -> bool:
        """Write the project's autosave (engine.files.project.save_autosave) if it has a file and
        unsaved changes; a crash then leaves them for recovery on the next open."""
        from handstudio.engine.files.project import save_autosave

        if self.project_path is None or not self.is_modified() or self.window.fit.running:
            return False
        try:
            save_autosave(self.to_project(), self.project_path)
        except (HandStudioError, OSError) as exc:
            self.window.statusBar().showMessage(f"Autosave failed: {exc}", 10000)
            return False
        return True

    def may_close(self) -> bool:
        """Ask to save unsaved changes; False when the user cancels (or saving failed)."""
        if not self.is_modified() or not (self.window.session.subjects or self.project_path):
            return True
        B = QtWidgets.QMessageBox
        answer = B.question(
            self.window, "Unsaved changes",
            "Save the project before closing?" if self.project_path is None else
            f"Save the changes to {self.project_path.name} before closing?",
            B.Save | B.Discard | B.Cancel, B.Save)
        return not (answer == B.Cancel or (answer == B.Save and not self.save()))

    # ---- export ----------------------------------------------------------------------
    def export_source(self):
        """engine.files.source.ExportSource of the current subject's fit, else the shown hand."""
        from handstudio.engine.files.source import ExportSource, source_from_result

        w = self.window
        si = w.dataset.current_subject()
        if si is not None and w.session.subjects[si].result is not None:
            s = w.session.subjects[si]
            return source_from_result(s.result, name=s.name)
        return ExportSource(model=w.model, beta=w.panel.beta(), thetas=w.panel.theta()[None],
                            name="shown hand")

    def export_to(self, path, fmt=None, frame: int | None = None) -> bool:
        from handstudio.engine.files.export import export

        w, path = self.window, Path(path)
        fmt = fmt or EXPORT_FORMATS.get(path.suffix.lower())
        if frame is None:
            frame = w.current[1] if w.current is not None and w.current[1] >= 0 else 0
        try:
            src = self.export_source()
            export(src, fmt or "glb", path, frame=min(frame, max(src.n_frames - 1, 0)))
        except (HandStudioError, OSError) as exc:
            w.warn("Could not export", f"{path}: {exc}")
            return False
        w.statusBar().showMessage(f"Exported {path}", 5000)
        return True

    def export_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self.window, "Export", "hand.glb",
                                                        EXPORT_FILTER)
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

    def clear_recent(self) -> None:
        self._set_recent([])

    def _set_recent(self, files: list) -> None:
        s = settings()
        s.setValue("files/recent", files[:MAX_RECENT])
        s.sync()
        self.fill_recent_menu()

    def fill_recent_menu(self) -> None:
        menu = self.recent_menu
        menu.clear()
        files = self.recent_files()
        for i, f in enumerate(files):
            act = menu.addAction(f"&{i + 1} {Path(f).name}" if i < 9 else Path(f).name)
            act.setToolTip(f)
            act.setData(f)
            act.triggered.connect(lambda _c=False, f=f: self.open_path(f))
        if files:
            menu.addSeparator()
        menu.addAction("Clear list", self.clear_recent).setEnabled(bool(files))
